"""Trials of given genomes on given seeds, evaluated on this machine: `export --select` and `progress`.

A TrialCase is a genome to try on one deme's test; seed_jobs makes the jobs that try every case on
every seed, and LocalEvaluator gives each case's trials back in the cases' order. The jobs are
evaluated by worker/simulate.py's JobPool (local worker processes, each with one TrialRunner, or
this process), the one pool of local processes.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

from demewalk.common.config import RunConfig
from demewalk.common.messages import MAX_TRIAL_SEEDS, EvalJob, EvalResult, TrialResult
from demewalk.worker import simulate


@dataclass(frozen=True, slots=True)
class TrialCase:
    """A genome to try on one deme's test: an EvalJob without its ids, seeds and config."""

    generation: int  # the generation it comes from (the job's generation; no trial depends on it)
    deme: int  # whose test it is tried on
    genome: bytes  # raw little-endian float32, as stored


def seed_jobs(
    run_id: str, cfg: RunConfig, cases: Sequence[TrialCase], seeds: Sequence[int], per_job: int = MAX_TRIAL_SEEDS
) -> list[EvalJob]:
    """The jobs that try every case once on each seed: case i's job "i.k" takes the k-th run of at
    most per_job consecutive seeds, so that any number of seeds fits the messages."""
    if not seeds:
        raise ValueError("no trial seeds to try the cases on")
    if not 1 <= per_job <= MAX_TRIAL_SEEDS:
        raise ValueError(f"a job carries 1 to {MAX_TRIAL_SEEDS} trial seeds, not {per_job}")
    chunks = [tuple(seeds[k:k + per_job]) for k in range(0, len(seeds), per_job)]
    digest = cfg.digest()
    return [EvalJob(run_id=run_id, job_id=f"{i}.{k}", generation=c.generation, deme=c.deme, genome=c.genome,
                    trial_seeds=chunk, config_digest=digest)
            for i, c in enumerate(cases) for k, chunk in enumerate(chunks)]


class LocalEvaluator(simulate.JobPool):
    """Evaluates jobs of config `cfg` in `processes` local worker processes (0: one per core), or
    here with in_process (worker/simulate.py JobPool), and a case's trials on given seeds."""

    def trials(
        self, run_id: str, cases: Sequence[TrialCase], seeds: Sequence[int], per_job: int = MAX_TRIAL_SEEDS
    ) -> Iterator[tuple[TrialResult, ...]]:
        """Each case's trials on its deme's test, one per seed in the seeds' order; case by case in
        the cases' order, each as soon as it and those before it are done. Each case's seeds go in
        jobs of at most per_job; the trials are the same however they are split."""
        jobs = seed_jobs(run_id, self.cfg, cases, seeds, per_job)
        per_case = math.ceil(len(seeds) / per_job)
        done: dict[str, EvalResult] = {}
        next_case = 0
        for res in self(jobs):
            done[res.job_id] = res
            while next_case < len(cases) and all(f"{next_case}.{k}" in done for k in range(per_case)):
                yield tuple(t for k in range(per_case) for t in done.pop(f"{next_case}.{k}").trials)
                next_case += 1

    def __enter__(self) -> LocalEvaluator:
        return self
