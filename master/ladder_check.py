"""How a genome's scores sit against the ladder's thresholds: a check of the task, not of a run.

For each deme test, one genome (the zero genome: the suggested walk and the balancer alone) is
tried under many held-out trial conditions. The table says how often it survives the whole test,
what share of its time score the errors take, and how likely the mean of one individual's trials
(n_trials conditions drawn without replacement) reaches the deme's threshold. A threshold the
suggested walk always meets gates nothing; one it can never meet although it stays up gates on
style rather than on walking (see the score weights in common/config/evaluation.py).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from demewalk.common.config import RunConfig
from demewalk.common.seeding import held_out_seeds
from demewalk.master.demes import thresholds
from demewalk.worker import simulate

#: Draws of n_trials conditions used to estimate the chance of reaching a threshold.
RESAMPLES: Final = 4000


@dataclass(frozen=True, slots=True)
class DemeCheck:
    """One deme test against its threshold, over the checked conditions."""

    deme: int
    test_length_s: float
    survived_whole: float  # share of conditions in which the whole test was survived
    mean_time_s: float  # mean time survived, s
    error_share: float  # errors as a share of the time score earned
    mean_total: float  # mean trial total, score units
    threshold: float | None  # None: the deme has none
    p_reach: float  # chance that the mean of n_trials conditions reaches the threshold
    # How far the stance feet slid (worker/foot_slip.py), m: per stance phase over all conditions'
    # walks pooled, the largest of one stance phase, and per trial's walk (both feet). None: not measured.
    stance_slip_m: float | None = None
    stance_slip_median_m: float | None = None  # the typical stance phase, which the mean's few large ones hide
    stance_slip_max_m: float | None = None
    walk_slip_m: float | None = None


def reach_probability(totals: npt.ArrayLike, threshold: float | None, k: int, seed: int) -> float:
    """Chance that the mean of k of these totals, drawn without replacement, reaches threshold."""
    t = np.asarray(totals, dtype=np.float64)
    if threshold is None:
        return 1.0
    if not 1 <= k <= t.size:
        raise ValueError(f"cannot draw {k} of {t.size} trial totals")
    rng = np.random.default_rng(seed)
    picks = np.argsort(rng.random((RESAMPLES, t.size)), axis=1)[:, :k]
    return float(np.mean(t[picks].mean(axis=1) >= threshold))


def check_ladder(
    cfg: RunConfig,
    genome: npt.NDArray[np.float32] | None = None,
    demes: Sequence[int] | None = None,
    n_conditions: int = 60,
    seed: int = 0,
    on_deme: Callable[[DemeCheck], None] | None = None,
) -> list[DemeCheck]:
    """The check of each deme test for genome (default zero) over n_conditions held-out conditions,
    with the stance feet's slip measured in each trial (the same trials as without)."""
    if n_conditions < cfg.trial.n_trials:
        raise ValueError(f"--conditions must be at least trial.n_trials={cfg.trial.n_trials}, got {n_conditions}")
    seeds = held_out_seeds(seed, n_conditions)
    out: list[DemeCheck] = []
    with simulate.trial_runner(cfg) as runner:
        tests = runner.tests
        chosen = list(range(len(tests))) if demes is None else list(demes)
        bad = [d for d in chosen if not 0 <= d < len(tests)]
        if bad:
            raise ValueError(f"deme(s) {bad} outside the ladder 0..{len(tests) - 1}")
        limits = thresholds(cfg.evolution, [t.end_s for t in tests], cfg.score.time_weight_per_s)
        g = runner.layout.zeros() if genome is None else runner.layout.check(genome)
        w = cfg.score.time_weight_per_s
        for d in chosen:
            measured = [simulate.measure_trial(runner, g, tests[d], s) for s in seeds]
            trials = [tr for tr, _ in measured]
            stances = [st.slip_m for _, slip in measured for st in slip.stances]
            times = np.array([tr.time_survived_s for tr in trials])
            totals = np.array([tr.total for tr in trials])
            earned = w * float(times.sum())
            limit = limits[d] if np.isfinite(limits[d]) else None
            row = DemeCheck(
                deme=d,
                test_length_s=float(tests[d].end_s),
                survived_whole=float(np.mean(times >= tests[d].end_s - 1e-9)),
                mean_time_s=float(times.mean()),
                error_share=(1.0 - float(totals.sum()) / earned) if earned > 0 else 0.0,
                mean_total=float(totals.mean()),
                threshold=limit,
                p_reach=reach_probability(totals, limit, cfg.trial.n_trials, seed),
                stance_slip_m=float(np.mean(stances)) if stances else 0.0,
                stance_slip_median_m=float(np.median(stances)) if stances else 0.0,
                stance_slip_max_m=max(stances, default=0.0),
                walk_slip_m=float(np.mean([slip.total_m for _, slip in measured])),
            )
            out.append(row)
            if on_deme is not None:
                on_deme(row)
    return out
