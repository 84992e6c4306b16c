"""Evaluating a run's jobs on this machine: in worker processes, or in the master's own process.

This is the plain-process transport: `evaluate_batch` for the engine, backed by a process pool whose
workers each hold one TrialRunner (one PyBullet world and its pre-walk cache).
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Iterator

from demewalk.common.config import RunConfig
from demewalk.common.messages import EvalJob, EvalResult

_RUNNER = None  # the TrialRunner of a pool worker process
_WORKER_NAME = ""


def _init_worker(cfg_json: str) -> None:
    global _RUNNER, _WORKER_NAME
    from demewalk.worker.trial import TrialRunner

    _RUNNER = TrialRunner(RunConfig.from_stored(cfg_json))
    _WORKER_NAME = f"local-{os.getpid()}"


def _evaluate(job: EvalJob) -> EvalResult:
    assert _RUNNER is not None, "pool worker used before its initialiser ran"
    return _RUNNER.evaluate(job, worker=_WORKER_NAME)


class LocalEvaluator:
    """Evaluates jobs in `processes` local worker processes (0 or 1 with in_process: here)."""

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

    def close(self) -> None:
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None
        if self._runner is not None:
            self._runner.close()
            self._runner = None

    def __enter__(self) -> LocalEvaluator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
