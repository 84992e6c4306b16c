"""Trial-size jobs: an individual's job split into one job per trial seed, and put back together.

A generation has about 120 individuals, so with five-trial jobs no more than 120 workers can be
busy, and from a few dozen on the tail of unequal jobs leaves many idle. One job per trial gives
five times the work units, each a fifth of the size. A trial's result does not depend on the trials
run before it in the same world (tests/test_trial_jobs.py holds this on every deme), so the merged
result is the one a five-trial job returns: the same trials in the same order, the same mean.

Trial k of job J has the id "J#k". The Merger is pure: results go in, in any order, and an
individual's EvalResult comes out when its last trial is in.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

from demewalk.common.messages import EvalJob, EvalResult, mean_score

#: "on": always split; "off": never; "auto": split a batch when at least AUTO_MIN_WORKERS workers
#: are alive and it would give them fewer than AUTO_JOBS_PER_WORKER jobs each (a few workers are
#: kept busy by whole jobs, and five times the messages would only cost them).
TrialJobs = Literal["auto", "on", "off"]
TRIAL_JOB_MODES: tuple[TrialJobs, ...] = ("auto", "on", "off")
AUTO_JOBS_PER_WORKER = 4
AUTO_MIN_WORKERS = 16
SEP = "#"


def should_split(mode: TrialJobs, n_jobs: int, n_workers: int) -> bool:
    """Whether a batch of n_jobs is split, with n_workers alive."""
    if mode == "auto":
        return n_workers >= AUTO_MIN_WORKERS and n_workers * AUTO_JOBS_PER_WORKER > n_jobs
    return mode == "on"


def split(jobs: Sequence[EvalJob]) -> list[EvalJob]:
    """One job per trial seed of every job, trial by trial within each job, in the jobs' order."""
    return [job.model_copy(update={"job_id": f"{job.job_id}{SEP}{k}", "trial_seeds": (seed,)})
            for job in jobs for k, seed in enumerate(job.trial_seeds)]


@dataclass
class Merger:
    """Collects trial results and hands back each individual's result once its trials are all in."""

    jobs: dict[str, EvalJob]  # the unsplit jobs, by id
    _parts: dict[str, dict[int, EvalResult]] = field(default_factory=dict)

    @classmethod
    def of(cls, jobs: Sequence[EvalJob]) -> Merger:
        return cls({j.job_id: j for j in jobs})

    def add(self, res: EvalResult) -> EvalResult | None:
        """The merged result of res's job if res was its last trial, else None; ValueError for a
        result that is not one trial of a job of this batch."""
        parent, sep, k = res.job_id.rpartition(SEP)
        job = self.jobs.get(parent)
        if not sep or job is None or not k.isascii() or not k.isdigit() or int(k) >= len(job.trial_seeds):
            raise ValueError(f"result {res.job_id} is not a trial of a job of this batch")
        parts = self._parts.setdefault(parent, {})
        parts[int(k)] = res
        if len(parts) < len(job.trial_seeds):
            return None
        del self._parts[parent]
        ordered = [parts[i] for i in range(len(job.trial_seeds))]
        trials = tuple(t for r in ordered for t in r.trials)
        workers = sorted({r.worker for r in ordered if r.worker})
        return EvalResult(run_id=res.run_id, job_id=parent, score=mean_score(trials), trials=trials,
                          worker=(workers[0] if len(workers) == 1 else "+".join(workers))[:200],
                          wall_time_s=sum(r.wall_time_s for r in ordered))
