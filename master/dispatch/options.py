"""How a master hands out its work: the options of `demewalk run` and `demewalk master` that change
where and in what pieces jobs are evaluated, never what comes out of them."""

from __future__ import annotations

from dataclasses import dataclass

from demewalk.master.dispatch.prewalks import DEFAULT_CLAIM_S
from demewalk.master.dispatch.split import TRIAL_JOB_MODES, TrialJobs
from demewalk.master.dispatch.spot import POLICIES, MismatchPolicy, check_fraction


@dataclass(frozen=True, slots=True)
class DispatchOptions:
    """spot_fraction and on_mismatch: the share of jobs evaluated twice and compared, and what a
    difference does; spot_beside: the second evaluation issued with the first (book.py);
    share_prewalks: each trial condition's pre-walk simulated once and served (prewalks.py), claim_s
    how long a claim on one holds (s); trial_jobs: one job per trial (split.py). ValueError for a
    value out of range."""

    spot_fraction: float = 0.0
    on_mismatch: MismatchPolicy = "warn"
    spot_beside: bool = True
    share_prewalks: bool = True
    claim_s: float = DEFAULT_CLAIM_S
    trial_jobs: TrialJobs = "auto"

    def __post_init__(self) -> None:
        check_fraction(self.spot_fraction)
        if self.on_mismatch not in POLICIES:
            raise ValueError(f"on_mismatch {self.on_mismatch!r} is not one of {', '.join(POLICIES)}")
        if self.trial_jobs not in TRIAL_JOB_MODES:
            raise ValueError(f"trial_jobs {self.trial_jobs!r} is not one of {', '.join(TRIAL_JOB_MODES)}")
        if not self.claim_s > 0:
            raise ValueError(f"claim_s {self.claim_s!r} must be positive")

    def dispatcher_kwargs(self) -> dict[str, object]:
        """The Dispatcher's keyword arguments for these options."""
        return {"spot_fraction": self.spot_fraction, "on_mismatch": self.on_mismatch,
                "spot_beside": self.spot_beside,
                "share_prewalks": self.share_prewalks, "claim_s": self.claim_s, "trial_jobs": self.trial_jobs}
