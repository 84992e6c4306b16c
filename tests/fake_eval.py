"""A fake deterministic evaluator for the transport tests, and helpers to run workers as processes.

The score is a hash of (genome, deme, trial seeds); the evaluation sleeps DEMEWALK_FAKE_DELAY_S
(the stand-in for its CPU time) and fails for a genome starting with b"FAIL".
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

from demewalk.common.config import RunConfig
from demewalk.common.messages import EvalJob, EvalResult, TrialResult
from demewalk.master.dispatch import Dispatcher, DispatchEvent

ROOT = Path(__file__).resolve().parents[1]
DELAY_ENV = "DEMEWALK_FAKE_DELAY_S"
FACTORY = "fake_eval:make"
CFG = RunConfig()


def _unit(*parts: bytes) -> float:
    return int.from_bytes(hashlib.sha256(b"|".join(parts)).digest()[:8], "little") / 2**64


def fake_trials(job: EvalJob) -> tuple[TrialResult, ...]:
    """The trials the fake gives a job: a pure function of genome, deme and seed."""
    out = []
    for s in job.trial_seeds:
        x = _unit(job.genome, struct.pack("<qq", job.deme, s))
        out.append(TrialResult(seed=s, time_survived_s=x, test_length_s=1.0, fell=x < 0.5, diverged=False,
                               terms={"time": x}, total=10.0 * x))
    return tuple(out)


def fake_score(job: EvalJob) -> float:
    trials = fake_trials(job)
    return sum(t.total for t in trials) / len(trials)


class FakeEvaluator:
    """Deterministic stand-in for TrialRunner."""

    def __init__(self, cfg: RunConfig, delay_s: float) -> None:
        self.cfg, self.delay_s = cfg, delay_s

    def evaluate(self, job: EvalJob, worker: str = "") -> EvalResult:
        if job.genome.startswith(b"FAIL"):
            raise ValueError(f"fake failure of job {job.job_id}")
        if self.delay_s > 0:
            time.sleep(self.delay_s)  # the evaluation's CPU time
        return EvalResult(run_id=job.run_id, job_id=job.job_id, score=fake_score(job), trials=fake_trials(job),
                          worker=worker)


def make(cfg: RunConfig) -> FakeEvaluator:
    """The factory workers import ("fake_eval:make")."""
    return FakeEvaluator(cfg, float(os.environ.get(DELAY_ENV, "0")))


class AlteringEvaluator(FakeEvaluator):
    """A worker that computes other numbers (another CPU, a broken build, a liar): the fake's result
    with 1e-9 added to the first trial's total."""

    def evaluate(self, job: EvalJob, worker: str = "") -> EvalResult:
        res = super().evaluate(job, worker)
        first = res.trials[0].model_copy(update={"total": res.trials[0].total + 1e-9})
        return res.model_copy(update={"trials": (first, *res.trials[1:])})


def make_altered(cfg: RunConfig) -> AlteringEvaluator:
    """The factory of a worker that alters its results ("fake_eval:make_altered")."""
    return AlteringEvaluator(cfg, float(os.environ.get(DELAY_ENV, "0")))


def make_jobs(run_id: str, n: int, generation: int = 0, cfg: RunConfig = CFG, tag: str = "") -> list[EvalJob]:
    """n distinct jobs of a run (genomes of 88 float32 bytes derived from the index)."""
    return [
        EvalJob(run_id=run_id, job_id=f"{run_id}:{generation}:{tag}{i}", generation=generation, deme=i % 3,
                genome=hashlib.sha256(f"{tag}{i}".encode()).digest() * 11, trial_seeds=(i, i + 1, i + 2),
                config_digest=cfg.digest())
        for i in range(n)
    ]


def check_results(jobs: Sequence[EvalJob], results: Sequence[EvalResult]) -> None:
    """Every job's result exactly once, and each the fake's deterministic outcome."""
    ids = [r.job_id for r in results]
    assert sorted(ids) == sorted(j.job_id for j in jobs), "not every job exactly once"
    by_id = {j.job_id: j for j in jobs}
    for r in results:
        job = by_id[r.job_id]
        assert r.score == fake_score(job)
        assert r.trials == fake_trials(job)


# -- observing a dispatcher ------------------------------------------------------------------------
class Events:
    """Collects a dispatcher's events; wait() blocks until one matches."""

    def __init__(self) -> None:
        self.events: list[DispatchEvent] = []
        self._cond = threading.Condition()

    def __call__(self, ev: DispatchEvent) -> None:
        with self._cond:
            self.events.append(ev)
            self._cond.notify_all()

    def wait(
        self, pred: Callable[[DispatchEvent], bool], timeout_s: float = 30.0, count: int = 1
    ) -> list[DispatchEvent]:
        with self._cond:
            ok = self._cond.wait_for(lambda: len(self.matching(pred)) >= count, timeout=timeout_s)
            got = self.matching(pred)
        assert ok, f"timed out waiting for {count} events, saw {len(got)}: {self.events[-10:]}"
        return got

    def matching(self, pred: Callable[[DispatchEvent], bool]) -> list[DispatchEvent]:
        return [e for e in list(self.events) if pred(e)]


def kind(k: str, worker: str | None = None, job_id: str | None = None, detail: str | None = None):
    """A predicate on events."""

    def pred(e: DispatchEvent) -> bool:
        return (e.kind == k and (worker is None or worker in e.worker)
                and (job_id is None or e.job_id == job_id) and (detail is None or e.detail == detail))

    return pred


class Collector:
    """Runs evaluate_batch on a thread (the engine's side), so a test can wait with a timeout."""

    def __init__(self, d: Dispatcher, jobs: Iterable[EvalJob]) -> None:
        self.results: list[EvalResult] = []
        self.error: BaseException | None = None
        self._it = d.evaluate_batch(list(jobs))
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            for r in self._it:
                self.results.append(r)
        except BaseException as err:
            self.error = err

    def join(self, timeout_s: float = 60.0) -> list[EvalResult]:
        self.thread.join(timeout_s)
        assert not self.thread.is_alive(), f"batch not done: {len(self.results)} results"
        if self.error is not None:
            raise self.error
        return self.results


# -- worker processes --------------------------------------------------------------------------------
def worker_env(delay_s: float = 0.0) -> dict[str, str]:
    path = os.pathsep.join([str(ROOT / "tests"), str(ROOT), os.environ.get("PYTHONPATH", "")])
    return dict(os.environ, PYTHONPATH=path, **{DELAY_ENV: str(delay_s)})


class WorkerProcs:
    """Starts `python -m demewalk.worker.service` processes with the fake evaluator; kills leftovers on exit."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen[bytes]] = []

    def start(self, endpoint: str, delay_s: float = 0.0, processes: int = 1, *args: str,
              stderr: Path | None = None, factory: str = FACTORY) -> subprocess.Popen[bytes]:
        """A worker on endpoint evaluating with `factory`; its stderr (the log) goes to the file `stderr` when given."""
        cmd = [sys.executable, "-m", "demewalk.worker.service", "--connect", endpoint, "--processes", str(processes),
               "--factory", factory, *args]
        if stderr is None:
            p = subprocess.Popen(cmd, cwd=ROOT, env=worker_env(delay_s))
        else:
            with open(stderr, "wb") as fh:
                p = subprocess.Popen(cmd, cwd=ROOT, env=worker_env(delay_s), stderr=fh)
        self.procs.append(p)
        return p

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):  # a stopped process must run to die
                    os.kill(p.pid, signal.SIGCONT)
                p.kill()
        for p in self.procs:
            p.wait(timeout=30)

    def __enter__(self) -> WorkerProcs:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def pid_tag(p: subprocess.Popen[bytes]) -> str:
    """The part of a worker id that names its process (ids are host-pid-random)."""
    return f"-{p.pid}-"
