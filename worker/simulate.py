"""The master's one door into simulation: evaluate jobs in local processes, run a trial with a hook, draw a walk.

Every command of master/ that simulates on this machine goes through this module, and master/
imports worker/ only here, at the top of its files (tests/test_layers.py holds that). What it offers:

- **Local processes.** `LocalPool`: a pool of spawned processes on this machine, each holding a
  state made once (a TrialRunner, a World) and running tasks on it; or that state in this process.
  `JobPool` evaluates EvalJobs on it: `verify`, `export --select` and `progress` (master/local.py
  adds the trials on given seeds), the cluster benchmark's plain side and the balancer's evolution
  (worker/balancer.py) all use it.
- **`run`'s local workers.** `local_workers` starts them (the worker service, `python -m
  demewalk.worker.service`, as a child) and `in_process_worker` runs one on a thread. They are
  Zenoh workers, not pool processes: `run` hands out its jobs through the Zenoh protocol either way,
  so that spot checks, shared pre-walks and `demewalk status` work on one machine as on a cluster,
  and a killed process costs only its own job (worker/service.py says why there is one session
  per process).
- **One trial with a hook.** `trial_runner(cfg)` (a TrialRunner: `run_trial(..., on_tick=hook)`),
  `measure_trial` (the trial with its stance feet's slip measured, worker/foot_slip.py) and
  `record_walk` (the trial with its poses recorded for pictures, worker/walk_record.py).
- **Pictures.** `Camera`, `FilmRow`, `RenderError`, `check_animation_path` and `write_animation`
  (worker/picture.py), `filmstrip`, `animation_frames`, `replay_gui` and `require_display`
  (worker/render.py); `score_terms` and `score_weights` name the score's terms for the report, and
  `load_balancer` gives the balance network a controller file is exported with.

Nothing here loads PyBullet, numba's kernels or Zenoh at import: the names of worker/trial.py,
foot_slip.py, walk_record.py, render.py and scoring.py are looked up when first used (`__getattr__`
below), so a command that parses its arguments, reads a store or refuses a bad option pays for no
physics. Type checkers see them as the real functions (the TYPE_CHECKING imports).

What does not come through here, and why: master/cli.py mounts the worker's own commands
(worker/cli.py: `worker`, `balance`, `bench`), which are the worker's command line, not a
simulation the master runs; master/bench_scale.py replays a run with stand-in workers
(worker/stand_in.py), which simulate nothing.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import subprocess
import sys
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import TYPE_CHECKING, Any, Generic, TypeVar

from demewalk.common.config import RunConfig
from demewalk.common.messages import EvalJob, EvalResult
from demewalk.worker.picture import Camera, FilmRow, RenderError, check_animation_path, write_animation

if TYPE_CHECKING:
    import multiprocessing.pool

    import zenoh

    from demewalk.worker.controller import load_balancer as load_balancer
    from demewalk.worker.foot_slip import FootSlip as FootSlip
    from demewalk.worker.foot_slip import measure_trial as measure_trial
    from demewalk.worker.render import animation_frames as animation_frames
    from demewalk.worker.render import filmstrip as filmstrip
    from demewalk.worker.render import replay_gui as replay_gui
    from demewalk.worker.render import require_display as require_display
    from demewalk.worker.trial import TrialRunner as TrialRunner
    from demewalk.worker.walk_record import WalkRecord as WalkRecord
    from demewalk.worker.walk_record import record_walk as record_walk

__all__ = [
    "Camera", "FilmRow", "FootSlip", "JobPool", "LocalPool", "RenderError", "TrialRunner", "WalkRecord",
    "animation_frames", "check_animation_path", "filmstrip", "in_process_worker", "load_balancer", "local_workers",
    "measure_trial", "record_walk", "replay_gui", "require_display", "score_terms", "score_weights", "trial_runner",
    "write_animation",
]

#: The names looked up when first used, and the module each comes from (each loads PyBullet or numba).
_LATER = {
    "load_balancer": "demewalk.worker.controller",
    "FootSlip": "demewalk.worker.foot_slip",
    "measure_trial": "demewalk.worker.foot_slip",
    "animation_frames": "demewalk.worker.render",
    "filmstrip": "demewalk.worker.render",
    "replay_gui": "demewalk.worker.render",
    "require_display": "demewalk.worker.render",
    "TrialRunner": "demewalk.worker.trial",
    "WalkRecord": "demewalk.worker.walk_record",
    "record_walk": "demewalk.worker.walk_record",
}


def __getattr__(name: str) -> Any:
    if name in _LATER:
        value = getattr(importlib.import_module(_LATER[name]), name)
        globals()[name] = value  # looked up once
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# -- one trial ----------------------------------------------------------------------------------
def trial_runner(cfg: RunConfig) -> TrialRunner:
    """A TrialRunner for cfg (one PyBullet world and its pre-walk cache); close it, or use it in a `with`."""
    from demewalk.worker.trial import TrialRunner

    return TrialRunner(cfg)


def score_terms() -> tuple[str, ...]:
    """The names of a trial's score terms, in the order the store and the tables list them."""
    from demewalk.worker.scoring import TERMS

    return tuple(TERMS)


def score_weights(cfg: RunConfig) -> dict[str, float]:
    """Each score term's signed weight under cfg: positive for time (per s), negative for the errors."""
    from demewalk.worker.scoring import ScoreAccumulator

    return ScoreAccumulator(cfg.score).weights()


# -- local processes ----------------------------------------------------------------------------
S = TypeVar("S")  # a pool process's state
T = TypeVar("T")  # a task
R = TypeVar("R")  # its result

_STATE: Any = None  # this pool process's state, made once by _start_process
_IN_POOL = False  # whether this process is a pool process


def _start_process(make: Callable[[RunConfig], Any], cfg_json: str) -> None:
    global _STATE, _IN_POOL
    _STATE = make(RunConfig.from_stored(cfg_json))
    _IN_POOL = True
    close = getattr(_STATE, "close", None)
    if callable(close):
        import multiprocessing.util

        # A process that ends normally (the pool closed) closes its state (world, snapshot folder)
        # here, before the interpreter exits; a terminated one (SIGTERM) leaves the folder behind.
        multiprocessing.util.Finalize(None, close, exitpriority=10)


def _run_task(task: tuple[Callable[[Any, Any], Any], Any]) -> Any:
    fn, item = task
    assert _IN_POOL, "pool process used before its initialiser ran"
    return fn(_STATE, item)


class LocalPool(Generic[S]):
    """`processes` local worker processes (0: one per core), each with its own state make(cfg); or,
    with in_process, one such state in this process.

    make and the task functions must be importable by name (module-level functions): the
    processes are spawned, fresh interpreters with no inherited PyBullet client. As a context
    manager the pool closes on a normal exit (each process ends after its tasks and closes its
    state) and terminates on an exception (the processes stop at once, mid-task).
    """

    def __init__(self, make: Callable[[RunConfig], S], cfg: RunConfig, processes: int = 0,
                 in_process: bool = False) -> None:
        self.cfg = cfg
        self.processes = 1 if in_process else (processes or os.cpu_count() or 1)
        self._pool: multiprocessing.pool.Pool | None = None
        self._state: S | None = None
        if in_process:
            self._state = make(cfg)
        else:
            import multiprocessing  # here: a command that evaluates nothing in processes does not load it

            ctx = multiprocessing.get_context("spawn")
            self._pool = ctx.Pool(self.processes, initializer=_start_process, initargs=(make, cfg.model_dump_json()))

    def imap(self, fn: Callable[[S, T], R], items: Iterable[T], ordered: bool = True) -> Iterator[R]:
        """fn(state, item) of each item, as each is done: in the items' order, or (not ordered) in
        the order they finish. Here, in this process, both are the items' order."""
        if self._pool is None:
            state = self._state
            for item in items:
                yield fn(state, item)  # type: ignore[arg-type]
            return
        tasks = ((fn, item) for item in items)
        if ordered:
            yield from self._pool.imap(_run_task, tasks, chunksize=1)
        else:
            yield from self._pool.imap_unordered(_run_task, tasks, chunksize=1)

    def map(self, fn: Callable[[S, T], R], items: Iterable[T]) -> list[R]:
        """fn(state, item) of each item, in the items' order."""
        return list(self.imap(fn, items))

    def close(self) -> None:
        """Let the processes finish their tasks and end normally (each closes its state); wait for them."""
        self._stop(at_once=False)

    def terminate(self) -> None:
        """Stop the processes at once, their tasks unfinished (after an error or an interrupt)."""
        self._stop(at_once=True)

    def _stop(self, at_once: bool) -> None:
        if self._pool is not None:
            if at_once:
                self._pool.terminate()
            else:
                self._pool.close()
            self._pool.join()
            self._pool = None
        close = getattr(self._state, "close", None)
        if callable(close):
            close()
        self._state = None

    def __enter__(self) -> LocalPool[S]:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.terminate()


def _evaluate(runner: TrialRunner, item: tuple[EvalJob, str | None]) -> EvalResult:
    job, worker = item
    if worker is None:
        worker = f"local-{os.getpid()}" if _IN_POOL else "master"
    return runner.evaluate(job, worker=worker)


class JobPool(LocalPool["TrialRunner"]):
    """Evaluates jobs of config `cfg` in `processes` local processes (0: one per core), each with one
    TrialRunner, or here with in_process. A job's result is the same wherever it is evaluated."""

    def __init__(self, cfg: RunConfig, processes: int = 0, in_process: bool = False) -> None:
        super().__init__(trial_runner, cfg, processes, in_process)

    def __call__(self, jobs: Sequence[EvalJob]) -> Iterator[EvalResult]:
        """Results of the jobs, in the order they finish (an EvaluateBatch)."""
        return self.evaluate(jobs)

    def evaluate(self, jobs: Iterable[EvalJob], worker: str | None = None, ordered: bool = False
                 ) -> Iterator[EvalResult]:
        """Results of the jobs, as they finish or (ordered) in the jobs' order; each names `worker`
        (default: "local-<pid>" of the process, "master" here)."""
        return self.imap(_evaluate, [(job, worker) for job in jobs], ordered)

    def __enter__(self) -> JobPool:
        return self


# -- run's local workers ------------------------------------------------------------------------
@contextlib.contextmanager
def local_workers(
    connect: Sequence[str], processes: int, evaluate_factory: str | None = None, *extra_args: str
) -> Iterator[subprocess.Popen[bytes]]:
    """`demewalk run`'s local workers: a `python -m demewalk.worker.service` child with `processes`
    evaluating processes (evaluate_factory: "module:function", default the TrialRunner), stopped
    (SIGTERM) on exit, and by the kernel if this process dies first (--parent: a SIGKILLed master
    runs no `finally`).

    The kernel's signal follows the thread that started the child, which the block keeps alive.
    The child finds demewalk as this interpreter does (installed, or editable): it needs no
    PYTHONPATH, and runs in this process's working folder.
    """
    cmd = [sys.executable, "-m", "demewalk.worker.service", "--processes", str(processes), "--parent",
           str(os.getpid()), *extra_args]
    if evaluate_factory is not None:
        cmd += ["--factory", evaluate_factory]
    for ep in connect:
        cmd += ["--connect", ep]
    # The workers report on stderr; their stdout only carries PyBullet's connect chatter, which
    # would break into the master's progress lines.
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL)
    try:
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def in_process_worker(session: zenoh.Session, **options: Any) -> contextlib.AbstractContextManager[object]:
    """A worker loop with a TrialRunner on a thread over `session` (`run --single-process`); options
    are WorkerOptions fields. Stopped when its block ends."""
    from demewalk.worker.service import InProcessWorker, trial_runner_factory

    return InProcessWorker(session, trial_runner_factory, **options)
