"""Evaluating jobs of one config on this machine: in worker processes, or in this process.

This is the plain-process transport: an `evaluate_batch` (the cluster benchmark's plain side), and
the trials on given seeds that `export --select` and `progress` run after the fact. It is backed
by a process pool whose workers each hold one TrialRunner (one PyBullet world and its pre-walk
cache, whose snapshots live in a temporary folder until the runner is closed).
"""

from __future__ import annotations

import math
import multiprocessing as mp
import multiprocessing.util
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

from demewalk.common.config import RunConfig
from demewalk.common.messages import MAX_TRIAL_SEEDS, EvalJob, EvalResult, TrialResult

_RUNNER = None  # the TrialRunner of a pool worker process
_WORKER_NAME = ""


def _init_worker(cfg_json: str) -> None:
    global _RUNNER, _WORKER_NAME
    from demewalk.worker.trial import TrialRunner

    _RUNNER = TrialRunner(RunConfig.from_stored(cfg_json))
    _WORKER_NAME = f"local-{os.getpid()}"
    # A worker that ends normally (the pool closed) closes its runner, world and snapshot folder
    # here, before the interpreter exits; a terminated one (SIGTERM) leaves the folder behind.
    multiprocessing.util.Finalize(None, _RUNNER.close, exitpriority=10)


def _evaluate(job: EvalJob) -> EvalResult:
    assert _RUNNER is not None, "pool worker used before its initialiser ran"
    return _RUNNER.evaluate(job, worker=_WORKER_NAME)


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


class LocalEvaluator:
    """Evaluates jobs of config `cfg` in `processes` local worker processes (0: one per core), or
    here with in_process.

    As a context manager it closes on a normal exit (each worker ends after its jobs and deletes its
    snapshot folder) and terminates on an exception (the workers stop at once, mid-job).
    """

    def __init__(self, cfg: RunConfig, processes: int = 0, in_process: bool = False) -> None:
        self.cfg = cfg
        self.processes = 1 if in_process else (processes or os.cpu_count() or 1)
        self._pool = None
        self._runner = None
        if in_process:
            from demewalk.worker.trial import TrialRunner

            self._runner = TrialRunner(cfg)
        else:
            ctx = mp.get_context("spawn")  # a fresh interpreter per worker: no inherited client state
            self._pool = ctx.Pool(self.processes, initializer=_init_worker, initargs=(cfg.model_dump_json(),))

    def __call__(self, jobs: list[EvalJob]) -> Iterator[EvalResult]:
        """Results of the jobs, in the order they finish."""
        if self._runner is not None:
            for job in jobs:
                yield self._runner.evaluate(job, worker="master")
            return
        assert self._pool is not None
        yield from self._pool.imap_unordered(_evaluate, jobs, chunksize=1)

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

    def close(self) -> None:
        """Let the workers finish their jobs and end normally (each deletes its snapshot folder); wait for them."""
        self._stop(at_once=False)

    def terminate(self) -> None:
        """Stop the workers at once, their jobs unfinished (after an error or an interrupt)."""
        self._stop(at_once=True)

    def _stop(self, at_once: bool) -> None:
        if self._pool is not None:
            if at_once:
                self._pool.terminate()
            else:
                self._pool.close()
            self._pool.join()
            self._pool = None
        if self._runner is not None:
            self._runner.close()
            self._runner = None

    def __enter__(self) -> LocalEvaluator:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.terminate()
