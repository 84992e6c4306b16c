"""The worker service: evaluating processes that pull jobs from masters over Zenoh.

One Zenoh session per evaluating process, not one session in front of a local pool. Each process
is then an independent worker with its own liveliness token (demewalk/workers/<id>): a killed
process costs only its own job, re-issued the moment its token goes, and a hung one only its own
lease. Behind a shared session a dead child would leave the token standing (only leases would
catch it) and a dead parent would take every child's job at once; the pool's local queue would
also hold jobs no other worker can take. With `processes > 1` a supervisor (no session of its
own) starts the processes, restarts any that die, and stops them on SIGTERM/Ctrl-C; they also get
SIGTERM from the kernel if the supervisor is killed. Started by a master as its local workers
(--parent), the service itself gets SIGTERM from the kernel when the master dies; a standalone
`demewalk worker` outlives any master.

Each process runs worker/job_loop.WorkerLoop (pull, evaluate, deliver) with an evaluator factory
named "module:function" (this module's trial_runner_factory by default, noop_factory for
measuring dispatch). SIGTERM/SIGINT unwind the main thread to the session's `with` block, which
closes it, so no process hangs.
"""

from __future__ import annotations

import argparse
import ctypes
import logging
import multiprocessing
import multiprocessing.connection
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import zenoh

from demewalk.common import keys
from demewalk.common.config import RunConfig
from demewalk.common.messages import EvalJob, EvalResult, TrialResult
from demewalk.common.zconf import DEFAULT_CONNECT, open_session
from demewalk.worker.evaluators import EvaluatorFactory
from demewalk.worker.job_loop import DEFAULT_FACTORY, WorkerLoop, WorkerOptions
from demewalk.worker.prefetch import MAX_PREFETCH

log = logging.getLogger(__name__)


# -- evaluators ---------------------------------------------------------------------------------
def trial_runner_factory(cfg: RunConfig) -> Any:
    """The real evaluator: worker.trial.TrialRunner (imported here: it loads PyBullet)."""
    from demewalk.worker.trial import TrialRunner

    return TrialRunner(cfg)


class NoopEvaluator:
    """Scores every job 0 at once: for measuring dispatch capacity."""

    def evaluate(self, job: EvalJob, worker: str = "") -> EvalResult:
        trials = tuple(
            TrialResult(seed=s, time_survived_s=0.0, test_length_s=0.0, fell=False, diverged=False,
                        terms={}, total=0.0)
            for s in job.trial_seeds
        )
        return EvalResult(run_id=job.run_id, job_id=job.job_id, score=0.0, trials=trials, worker=worker)


def noop_factory(cfg: RunConfig) -> NoopEvaluator:
    return NoopEvaluator()


# -- processes -----------------------------------------------------------------------------------
class _Stop(BaseException):
    """Raised in the main thread by SIGTERM/SIGINT: unwinds to close the session."""


def _install_stop_handlers(stop: threading.Event) -> None:
    def handler(signum: int, frame: object) -> None:
        if not stop.is_set():  # only the first signal unwinds; a second must not break the cleanup
            stop.set()
            raise _Stop

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, handler)


def serve_process(opts: WorkerOptions, worker_id: str | None = None) -> int:
    """One evaluating process: open the session (retrying while the router is down), serve, close."""
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        _install_stop_handlers(stop)
    try:
        with open_session(opts.zenoh_config(), retry_s=None, stop=stop) as session:
            loop = WorkerLoop(session, opts, stop, worker_id or keys.make_worker_id())
            loop.run()
    except (_Stop, InterruptedError):
        pass
    log.info("worker process %d stopped", os.getpid())
    return 0


_PR_SET_PDEATHSIG = 1  # prctl(2) option: the signal this process gets when its parent dies


def _die_with_parent(parent: int) -> bool:
    """Have the kernel send this process SIGTERM when its parent (the thread that started it) dies;
    False if the parent, process id `parent`, is already gone.

    A SIGKILLed parent cannot stop its children; this process then stops as on any SIGTERM (a
    supervisor stops its evaluating processes first). Linux's PR_SET_PDEATHSIG; elsewhere nothing is
    asked, only the parent checked. The check comes after the request: a parent that died before it
    would otherwise go unnoticed.
    """
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except Exception:
        pass  # no prctl (not Linux): the check below is all there is
    return os.getppid() == parent


def _watch_parent(parent: int, period_s: float = 1.0) -> None:
    """Send this process SIGTERM once process `parent` is no longer its parent, checked every period_s.

    The kernel's death signal should do this at once; the watch is there for when it does not
    arrive (a CI run once left a service alive 60 s after its master's SIGKILL, cause unknown), so a
    dead master's workers stop within about a second either way.
    """
    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(period_s)
        log.warning("parent process %d is gone; stopping", parent)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _child_main(opts: WorkerOptions, parent: int, level: int) -> None:
    logging.basicConfig(level=level, format=f"%(asctime)s worker[{os.getpid()}] %(levelname)s %(message)s")
    if not _die_with_parent(parent):
        return
    _watch_parent(parent)
    sys.exit(serve_process(opts))


def _supervise(opts: WorkerOptions, processes: int, parent: int | None = None) -> int:
    """Start `processes` evaluating processes, restart those that die, stop all on a signal or, given
    `parent`, once that process is no longer this one's parent (checked each second, as a second
    line behind the kernel's death signal)."""
    from demewalk.worker import service as this  # picklable by module name even when run as __main__

    ctx = multiprocessing.get_context("spawn")  # no fork after zenoh's threads exist
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, frame: stop.set())
    level = logging.getLogger().getEffectiveLevel()

    def start() -> multiprocessing.process.BaseProcess:
        p = ctx.Process(target=this._child_main, args=(opts, os.getpid(), level), daemon=False)
        p.start()
        return p

    children = [start() for _ in range(processes)]
    started = [time.monotonic()] * processes
    delay = [1.0] * processes
    while not stop.is_set():
        multiprocessing.connection.wait([c.sentinel for c in children], timeout=1.0)
        if parent is not None and os.getppid() != parent:
            log.warning("parent process %d is gone; stopping the evaluating processes", parent)
            break
        for i, c in enumerate(children):
            if c.is_alive() or stop.is_set():
                continue
            # A process that dies young is restarted with a growing delay, up to a minute.
            delay[i] = min(60.0, delay[i] * 2) if time.monotonic() - started[i] < 30 else 1.0
            log.warning("evaluating process %d exited with %s; restarting in %.0f s", c.pid, c.exitcode,
                        delay[i])
            if stop.wait(delay[i]):
                break
            children[i], started[i] = start(), time.monotonic()
    log.info("stopping %d evaluating process(es)", len(children))
    for c in children:
        if c.is_alive() and c.pid is not None:
            os.kill(c.pid, signal.SIGTERM)
    for c in children:
        c.join(timeout=15)
        if c.is_alive():
            log.warning("evaluating process %d did not stop; killing it", c.pid)
            c.kill()
            c.join()
    return 0


def run_worker(
    connect: Sequence[str],
    processes: int = 1,
    evaluate_factory: str | EvaluatorFactory = DEFAULT_FACTORY,
    parent: int | None = None,
    **options: Any,
) -> int:
    """`demewalk worker`: N evaluating processes, each with its own session; returns the exit code.

    options are WorkerOptions fields (mode, listen, runs, prefetch, wait_s, lease_s, ...). With
    processes > 1 the factory must be importable by a fresh process ("module:function" is safest).
    Given `parent` (a process id), the workers stop once that process is no longer this one's parent.
    """
    if processes < 1:
        raise ValueError(f"processes={processes} must be at least 1")
    if not connect and not options.get("config_file") and options.get("mode", "client") == "client":
        connect = DEFAULT_CONNECT  # a client needs somewhere to connect: a router on this host
    opts = WorkerOptions(connect=tuple(connect), factory=evaluate_factory, **options)
    opts = replace(opts, listen=tuple(opts.listen), runs=tuple(opts.runs))
    if processes == 1:
        if parent is not None:
            _watch_parent(parent)
        return serve_process(opts)
    return _supervise(opts, processes, parent)


# -- local runs (run's local worker processes are started by worker/simulate.py local_workers) ----
class InProcessWorker:
    """A worker loop on a thread over an existing session (the single-process mode's embedded one)."""

    def __init__(self, session: zenoh.Session, evaluate_factory: str | EvaluatorFactory, **options: Any):
        options.setdefault("wait_s", 1.0)  # bounds how long stop() waits on a parked pull
        self.loop = WorkerLoop(session, WorkerOptions(factory=evaluate_factory, **options))
        self.thread = threading.Thread(target=self._run, name="in-process-worker", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            self.loop.run()
        except Exception:
            log.exception("in-process worker failed")

    def stop(self, timeout_s: float = 15.0) -> None:
        self.loop.stop.set()
        self.thread.join(timeout=timeout_s)

    def __enter__(self) -> InProcessWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


# -- main -----------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="demewalk worker", description=__doc__.splitlines()[0])
    p.add_argument("--connect", metavar="EP", action="append", default=[], help="endpoint (repeatable)")
    p.add_argument("--listen", metavar="EP", action="append", default=[], help="endpoint (peer mode)")
    p.add_argument("--mode", choices=["client", "peer"], default="client")
    p.add_argument("--processes", type=int, default=1, help="evaluating processes")
    p.add_argument("--factory", default=DEFAULT_FACTORY, help="evaluator factory 'module:function'")
    p.add_argument("--prefetch", type=int, default=None,
                   help="jobs held beyond the one being evaluated (default: sized to the measured speed, at least 1)")
    p.add_argument("--run", dest="runs", action="append", default=[], help="serve only this run")
    p.add_argument("--wait", type=float, default=5.0, help="long-poll wait at the master (s)")
    p.add_argument("--lease", type=float, default=None, help="zenoh link lease to announce (s)")
    p.add_argument("--zenoh-config", default=None, help="zenoh config file (json5)")
    p.add_argument("-v", "--verbose", action="store_true")
    p.add_argument("--parent", type=int, default=None, metavar="PID",
                   help="stop when the parent process PID (the one starting this) dies: a master's local workers")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.prefetch is not None and not 0 <= args.prefetch <= MAX_PREFETCH:
        parser.error(f"--prefetch {args.prefetch}: give 0 to {MAX_PREFETCH}")
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s worker %(levelname)s %(message)s")
    if args.parent is not None and not _die_with_parent(args.parent):
        log.warning("parent process %d is gone (this process's parent is %d now); not starting the workers",
                    args.parent, os.getppid())
        return 0
    return run_worker(
        args.connect, args.processes, args.factory, parent=args.parent, mode=args.mode, listen=args.listen,
        runs=args.runs, prefetch=args.prefetch, wait_s=args.wait, lease_s=args.lease, config_file=args.zenoh_config,
    )


if __name__ == "__main__":
    sys.exit(main())
