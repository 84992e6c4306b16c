"""The worker service: evaluating processes that pull jobs from masters over Zenoh.

One Zenoh session per evaluating process, not one session in front of a local pool. Each process
is then an independent worker with its own liveliness token (demewalk/workers/<id>): a killed
process costs only its own job, re-issued the moment its token goes, and a hung one only its own
lease. Behind a shared session a dead child would leave the token standing (only leases would
catch it) and a dead parent would take every child's job at once; the pool's local queue would
also hold jobs no other worker can take. A process holds its next job while it evaluates one (a
prefetch sized to its measured speed, at least one; see prefetch_for), so it never waits for work
while the master has some, and it takes no more than that, so work spreads over processes and
machines by itself. With `processes > 1` a
supervisor (no session of its own) starts the processes, restarts any that die, and stops them
on SIGTERM/Ctrl-C; they also get SIGTERM from the kernel if the supervisor is killed.

Per process: discover runs (get demewalk/runs/*, or the runs given), long-poll a run's jobs
queryable, fetch each config once by its digest (kept in a small cache with the evaluator built
from it), evaluate, deliver results keyed by job id and retry until the master acks them. The
worker keeps nothing the master cannot lose: a job it dies with, held or under evaluation, is
leased to it and issued again; a held job past its lease is issued again like any other, and the
copy this worker may still deliver is acked as a duplicate and dropped. SIGTERM/SIGINT
unwind the main thread to the session's `with` block, which closes it, so no process hangs.
"""

from __future__ import annotations

import argparse
import collections
import ctypes
import importlib
import logging
import math
import multiprocessing
import multiprocessing.connection
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import zenoh

from common import keys, wire
from common.config import RunConfig
from common.messages import EvalJob, EvalResult, TrialResult
from common.protocol import ConfigReply, JobBatch, JobFailure, JobRequest, ResultAck, ResultBatch, RunInfo
from common.wire import WireError
from common.zconf import DEFAULT_CONNECT, Mode, make_config, open_session

log = logging.getLogger(__name__)

EvaluateFn = Callable[[EvalJob, str], EvalResult]
#: cfg -> an object with evaluate(job, worker) (and maybe close()), or a callable (job, worker).
EvaluatorFactory = Callable[[RunConfig], Any]

DEFAULT_FACTORY = "worker.service:trial_runner_factory"

#: A job pull waits wait_s at the master; the get allows this much more (s) for the reply to travel.
REPLY_MARGIN_S = 5.0
#: How long (s) a result delivery waits for its ack before sending again.
ACK_TIMEOUT_S = 5.0
#: Config fetch: attempts and per-attempt timeout (s).
CONFIG_ATTEMPTS = 4
CONFIG_TIMEOUT_S = 5.0


# -- evaluators ---------------------------------------------------------------------------------
def trial_runner_factory(cfg: RunConfig) -> Any:
    """The real evaluator: worker.trial.TrialRunner (imported here: it loads PyBullet)."""
    from worker.trial import TrialRunner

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


def resolve_factory(spec: str | EvaluatorFactory) -> EvaluatorFactory:
    """A factory from "package.module:function" (importable by a fresh process), or itself."""
    if not isinstance(spec, str):
        return spec
    mod, sep, attr = spec.partition(":")
    if not sep or not mod or not attr:
        raise ValueError(f"evaluator factory {spec!r} is not of the form 'package.module:function'")
    fn = getattr(importlib.import_module(mod), attr)
    if not callable(fn):
        raise ValueError(f"evaluator factory {spec!r} is not callable")
    return fn


class _BadConfig(Exception):
    """A config (or evaluator) this worker cannot build: the jobs that need it fail."""


class _Unavailable(Exception):
    """The config could not be fetched (no master answered)."""


class _Evaluators:
    """digest -> evaluator built from that run's config, fetched once; least recently used evicted."""

    def __init__(self, session: zenoh.Session, factory: EvaluatorFactory, size: int, stop: threading.Event):
        self.session, self.factory, self.size, self.stop = session, factory, max(1, size), stop
        self._cache: collections.OrderedDict[str, tuple[EvaluateFn, Callable[[], Any] | None]] = (
            collections.OrderedDict()
        )
        self._bad: dict[str, tuple[float, str]] = {}  # digest -> (retry after, error)

    def get(self, run_id: str, digest: str) -> EvaluateFn:
        hit = self._cache.get(digest)
        if hit is not None:
            self._cache.move_to_end(digest)
            return hit[0]
        bad = self._bad.get(digest)
        if bad is not None and time.monotonic() < bad[0]:
            raise _BadConfig(bad[1])
        try:
            cfg = self._fetch(run_id, digest)
            obj = self.factory(cfg)
        except _BadConfig as err:
            self._bad[digest] = (time.monotonic() + 60.0, str(err))
            raise
        except _Unavailable:
            raise
        except Exception as err:
            msg = f"evaluator for config {digest[:12]} failed to build: {type(err).__name__}: {err}"
            self._bad[digest] = (time.monotonic() + 60.0, msg)
            raise _BadConfig(msg) from err
        fn = obj.evaluate if hasattr(obj, "evaluate") else obj
        closer = getattr(obj, "close", None)
        self._cache[digest] = (fn, closer if callable(closer) else None)
        while len(self._cache) > self.size:
            _, (_, old_close) = self._cache.popitem(last=False)
            if old_close is not None:
                old_close()
        log.info("built an evaluator for config %s of run %s", digest[:12], run_id)
        return fn

    def _fetch(self, run_id: str, digest: str) -> RunConfig:
        delay = 0.5
        for attempt in range(CONFIG_ATTEMPTS):
            for r in self.session.get(keys.config(run_id, digest), timeout=CONFIG_TIMEOUT_S):
                if r.ok is None:
                    continue
                try:
                    reply = wire.decode(r.ok.payload, ConfigReply)
                    if reply.digest != digest:
                        raise ValueError(f"asked for config {digest[:12]}, got {reply.digest[:12]}")
                    return reply.config()
                except (WireError, ValueError) as err:
                    raise _BadConfig(f"config {digest[:12]} of run {run_id}: {err}") from err
            if attempt + 1 < CONFIG_ATTEMPTS and self.stop.wait(delay):
                break
            delay *= 2
        raise _Unavailable(f"no master answered for config {digest[:12]} of run {run_id}")

    def close(self) -> None:
        for _, closer in self._cache.values():
            if closer is not None:
                try:
                    closer()
                except Exception:
                    log.exception("closing an evaluator failed")
        self._cache.clear()


# -- how many jobs to hold ------------------------------------------------------------------------
#: A pull for the next jobs goes out when an evaluation starts; the held jobs must last at least this
#: long (s) so that its reply is in before they run out. A get over loopback, Python at both ends,
#: took 0.09-2.7 ms on the project's machine under load: 50 ms leaves room for a LAN, costs a slow
#: evaluation nothing (it holds one job) and lets a fast one hold enough to keep the pull rate down.
COVER_S = 0.05
#: The most jobs a process holds beyond the one it evaluates (the master grants up to its max_batch).
MAX_PREFETCH = 255
#: Weight of the newest evaluation's wall time in the running mean that sizes the prefetch.
SPEED_WEIGHT = 0.2


def prefetch_for(eval_s: float | None, cover_s: float = COVER_S, most: int = MAX_PREFETCH) -> int:
    """Jobs to hold beyond the one being evaluated, for evaluations of eval_s seconds each.

    Enough that the held jobs last cover_s (the time a pull needs to come back), and never fewer
    than one, so the next job is at hand when the current one ends; one before any evaluation is
    timed. Holding no more than that keeps a job's wait behind others short against its lease, and
    leaves the jobs still queued to whichever worker is free.
    """
    if eval_s is None or not math.isfinite(eval_s):
        return 1
    return max(1, min(most, math.ceil(cover_s / max(eval_s, 1e-6))))


class _Speed:
    """Running mean (s) of this process's evaluation wall times (the evaluator's call only)."""

    def __init__(self) -> None:
        self.eval_s: float | None = None

    def note(self, seconds: float) -> None:
        self.eval_s = seconds if self.eval_s is None else self.eval_s + SPEED_WEIGHT * (seconds - self.eval_s)


def _drain(handler: Any, block: bool) -> tuple[list[zenoh.Reply], bool]:
    """The replies a get has received so far, and whether it is over (its channel closed).

    With block, waits until it is over: the master answers once and then ends the query, so this
    returns as soon as its answer is in (or the get's timeout has passed).
    """
    out: list[zenoh.Reply] = []
    while True:
        try:
            r = handler.recv() if block else handler.try_recv()
        except zenoh.ZError:  # empty and closed: every reply is in
            return out, True
        if r is None:
            return out, False
        out.append(r)


def _err_text(r: zenoh.Reply) -> str:
    return r.err.payload.to_bytes().decode(errors="replace")


# -- one evaluating process's loop ----------------------------------------------------------------
@dataclass(frozen=True)
class WorkerOptions:
    """How a worker connects and pulls; times in seconds."""

    connect: tuple[str, ...] = ()
    factory: str | EvaluatorFactory = DEFAULT_FACTORY
    mode: Mode = "client"
    listen: tuple[str, ...] = ()
    runs: tuple[str, ...] = ()  # serve only these runs; empty: any run discovered
    #: jobs held beyond the one being evaluated; None: sized to the measured speed (prefetch_for)
    prefetch: int | None = None
    wait_s: float = 5.0  # long poll at the master when no job is waiting
    lease_s: float | None = None  # zenoh link lease this process announces; None: zenoh's 10 s
    result_retry_s: float = 300.0  # how long undelivered results are retried
    flush_s: float = 0.05  # results are delivered once this much time has passed since the last delivery
    config_file: str | None = None
    max_configs: int = 2  # evaluators kept (one per config digest)

    def __post_init__(self) -> None:
        if self.prefetch is not None and not 0 <= self.prefetch <= MAX_PREFETCH:
            raise ValueError(f"prefetch={self.prefetch} must be between 0 and {MAX_PREFETCH}")

    def zenoh_config(self) -> zenoh.Config:
        return make_config(self.mode, connect=self.connect, listen=self.listen, lease_s=self.lease_s,
                           config_file=self.config_file)


@dataclass
class _RunState:
    misses: int = 0
    cooldown_until: float = 0.0


@dataclass
class _Pull:
    """A job request on its way: the master leases the jobs when it answers."""

    run: str
    handler: Any
    capacity: int
    prefetching: bool  # sent while an evaluation runs (no long poll)
    jobs: list[EvalJob] = field(default_factory=list)
    answered: bool = False
    refused: bool = False


@dataclass
class _Delivery:
    """One ResultBatch, sent until the master answers it (any ack) or result_retry_s has passed."""

    run: str
    payload: bytes
    n: int
    deadline: float
    handler: Any = None  # the get in flight; None while waiting to send again
    retry_at: float = 0.0
    delay: float = 0.2
    replies: list[zenoh.Reply] = field(default_factory=list)


Outcome = EvalResult | JobFailure


@dataclass
class WorkerLoop:
    """Pull, evaluate, deliver, on one session, until `stop` is set.

    The process holds its next job(s) while it evaluates the current one: a pull goes out as an
    evaluation starts, its reply waits in zenoh's channel, and results go out without waiting for
    their acks, which are read between evaluations. It waits only when it holds no job: then it
    first collects the acks (the master may need these results to end its generation), then
    long-polls for work. Every held job is leased to this worker at the master like any other, so
    a held job comes back to the queue when the worker's token goes or its lease runs out.
    """

    session: zenoh.Session
    opts: WorkerOptions
    stop: threading.Event = field(default_factory=threading.Event)
    worker_id: str = field(default_factory=keys.make_worker_id)

    def __post_init__(self) -> None:
        keys.check_id(self.worker_id, "worker id")
        self._evaluators = _Evaluators(self.session, resolve_factory(self.opts.factory),
                                       self.opts.max_configs, self.stop)
        self._runs: dict[str, _RunState] = {r: _RunState() for r in self.opts.runs}
        self._next_discovery = 0.0
        self._turn = 0
        self._empty_pulls = 0
        self._speed = _Speed()
        self._held: collections.deque[EvalJob] = collections.deque()
        self._pull: _Pull | None = None
        self._dry = False  # a prefetch found the queue empty: no more until this worker is idle
        self._pending: list[Outcome] = []  # outcomes not yet sent
        self._deliveries: list[_Delivery] = []
        self._last_delivery = 0.0

    def prefetch(self) -> int:
        """Jobs this process holds beyond the one it evaluates (fixed by the options, or by its speed)."""
        return self.opts.prefetch if self.opts.prefetch is not None else prefetch_for(self._speed.eval_s)

    def run(self) -> None:
        token = self.session.liveliness().declare_token(keys.worker_token(self.worker_id))
        log.info("worker %s serving", self.worker_id)
        try:
            while not self.stop.is_set():
                if self._held:
                    self._work_one()
                else:
                    self._idle()
            self._flush()
        finally:
            with suppress(Exception):  # the session may be closing under us
                token.undeclare()
            self._evaluators.close()

    # -- the two states: holding work, and not ------------------------------------------------------
    def _work_one(self) -> None:
        job = self._held.popleft()
        self._top_up(evaluating=True)  # the next job comes while this one runs
        out = self._evaluate(job)
        if out is not None:
            self._pending.append(out)
        self._poll_pull(block=False)
        self._send_pending(force=not self._held)
        self._poll_deliveries(block=False)

    def _idle(self) -> None:
        self._dry = False
        self._send_pending(force=True)
        # Acks first: the master may be waiting for these results to close its generation, and the
        # jobs of the next one come only then.
        self._poll_deliveries(block=True)
        if self._pull is None:
            self._top_up(evaluating=False)
        retrying = any(d.handler is None for d in self._deliveries)
        if self._pull is not None and not retrying:
            self._poll_pull(block=True)
        elif self._pull is not None:  # results wait to be sent again: look at both now and then
            self._poll_pull(block=False)
            self.stop.wait(0.05)
        else:
            self.stop.wait(0.05 if retrying else 0.5)  # nothing to ask: look again shortly

    def _flush(self) -> None:
        """On stop: send what is computed once and wait for those acks (no retries)."""
        with suppress(Exception):  # the session may be closing
            self._send_pending(force=True)
            self._poll_deliveries(block=True)

    # -- which run to ask -----------------------------------------------------------------------
    def _discover(self, now: float) -> None:
        if self.opts.runs:
            self._next_discovery = now + 3600.0
            return
        found: set[str] = set()
        for r in self.session.get(keys.runs_all(), timeout=3.0):
            if r.ok is None:
                continue
            try:
                found.add(wire.decode(r.ok.payload, RunInfo).run_id)
            except WireError as err:
                log.warning("ignored a run announcement: %s", err)
        for run in found - self._runs.keys():
            log.info("found run %s", run)
            self._runs[run] = _RunState()
        for run in set(self._runs) - found:
            if self._runs[run].misses > 0:
                del self._runs[run]  # gone from discovery and not answering
        self._next_discovery = now + (10.0 if self._runs else 1.0)

    def _next_run(self) -> str | None:
        now = time.monotonic()
        if now >= self._next_discovery:
            self._discover(now)
        ready = sorted(r for r, st in self._runs.items() if st.cooldown_until <= now)
        if not ready:
            return None
        self._turn = (self._turn + 1) % len(ready)
        return ready[self._turn]

    # -- pull -----------------------------------------------------------------------------------
    def _top_up(self, evaluating: bool) -> None:
        """Send a pull if the jobs held (with the one being evaluated) have fallen to half the target."""
        if self._pull is not None or (evaluating and self._dry):
            return
        target = 1 + self.prefetch()
        have = len(self._held) + int(evaluating)
        if have >= target or have > target - max(1, target // 2):
            return  # half full or more: one larger pull later, not one per job
        run = self._next_run()
        if run is None:
            return
        if have == 0:
            # Idle: half the target, so that when a batch arrives, every parked worker takes its
            # share of the first jobs (asking for the whole target, the first to ask would take two
            # slow jobs and leave the last to ask none of a small batch). The rest follows as the
            # first evaluation starts.
            self._start_pull(run, max(1, target // 2), prefetching=False)
        else:
            self._start_pull(run, target - have, prefetching=evaluating)

    def _start_pull(self, run: str, capacity: int, prefetching: bool) -> None:
        if prefetching:
            wait = 0.0  # only an idle worker waits at the master: a free one gets the next job
        else:
            n_ready = sum(1 for st in self._runs.values() if st.cooldown_until <= time.monotonic())
            # With several runs, ask each without waiting; long-poll only after a round found nothing.
            wait = self.opts.wait_s if n_ready <= 1 else (0.0 if self._empty_pulls < n_ready else 1.0)
            wait = min(wait, self.opts.wait_s)
        req = wire.encode(JobRequest(worker_id=self.worker_id, capacity=capacity, wait_s=wait))
        handler = self.session.get(keys.jobs(run), payload=req, timeout=wait + REPLY_MARGIN_S)
        self._pull = _Pull(run, handler, capacity, prefetching)

    def _poll_pull(self, block: bool) -> None:
        p = self._pull
        if p is None:
            return
        replies, done = _drain(p.handler, block)
        for r in replies:
            if r.ok is None:
                text = _err_text(r)
                if text != "Timeout":
                    p.answered, p.refused = True, True
                    log.warning("run %s refused a job request: %s", p.run, text)
                continue
            p.answered = True
            try:
                p.jobs.extend(wire.decode(r.ok.payload, JobBatch).jobs)
            except WireError as err:
                log.warning("dropped a job batch from run %s: %s", p.run, err)
        if done:
            self._pull = None
            self._end_pull(p)

    def _end_pull(self, p: _Pull) -> None:
        st = self._runs.get(p.run)
        if st is not None:
            if not p.answered or p.refused:
                # No master (yet, or the router is down): back off this run, up to 2 s.
                st.misses += 1
                st.cooldown_until = time.monotonic() + min(2.0, 0.1 * 2**st.misses)
                if not p.answered:
                    self._next_discovery = min(self._next_discovery, time.monotonic() + 1.0)
            else:
                st.misses = 0
        self._held.extend(p.jobs)
        if p.prefetching:
            self._dry = not p.jobs
        else:
            self._empty_pulls = 0 if p.jobs else self._empty_pulls + 1

    # -- evaluate and deliver -------------------------------------------------------------------
    def _evaluate(self, job: EvalJob) -> Outcome | None:
        try:
            fn = self._evaluators.get(job.run_id, job.config_digest)
        except _Unavailable as err:
            log.warning("skipped job %s: %s (the master will issue it again)", job.job_id, err)
            return None
        except _BadConfig as err:
            log.error("job %s: %s", job.job_id, err)
            st = self._runs.get(job.run_id)
            if st is not None:  # don't keep taking this run's jobs only to fail them
                st.cooldown_until = time.monotonic() + 60.0
            return JobFailure(run_id=job.run_id, job_id=job.job_id, error=str(err)[:4000])
        t0 = time.perf_counter()
        try:
            res = fn(job, self.worker_id)
        except Exception as err:
            log.exception("job %s failed", job.job_id)
            error = f"{type(err).__name__}: {err}"[:4000]
            return JobFailure(run_id=job.run_id, job_id=job.job_id, error=error)
        self._speed.note(time.perf_counter() - t0)
        if res.job_id != job.job_id or res.run_id != job.run_id:
            return JobFailure(run_id=job.run_id, job_id=job.job_id,
                              error=f"evaluator returned the result of job {res.run_id}/{res.job_id}")
        return res

    def _send_pending(self, force: bool) -> None:
        """Send the outcomes not yet sent, one ResultBatch per run, once flush_s has passed (or now)."""
        now = time.monotonic()
        if not self._pending or (not force and now - self._last_delivery < self.opts.flush_s):
            return
        by_run: dict[str, list[Outcome]] = collections.defaultdict(list)
        for it in self._pending:
            by_run[it.run_id].append(it)
        self._pending = []
        self._last_delivery = now
        for run, its in by_run.items():
            batch = ResultBatch(
                worker_id=self.worker_id,
                results=tuple(i for i in its if isinstance(i, EvalResult)),
                failures=tuple(i for i in its if isinstance(i, JobFailure)),
            )
            d = _Delivery(run, wire.encode(batch), len(its), now + self.opts.result_retry_s)
            self._send(d)
            self._deliveries.append(d)

    def _send(self, d: _Delivery) -> None:
        d.replies = []
        d.handler = self.session.get(keys.results(d.run), payload=d.payload, timeout=ACK_TIMEOUT_S)

    def _poll_deliveries(self, block: bool) -> None:
        """Read the acks that are in (all of them, with block); schedule or make the retries due."""
        keep: list[_Delivery] = []
        for d in self._deliveries:
            if d.handler is None:
                if time.monotonic() < d.retry_at:
                    keep.append(d)
                    continue
                self._send(d)
            replies, done = _drain(d.handler, block)
            d.replies.extend(replies)
            if not done:
                keep.append(d)
            elif not self._answered(d):
                now = time.monotonic()
                if self.stop.is_set() or now + d.delay > d.deadline:
                    log.warning("gave up delivering %d results to run %s", d.n, d.run)
                    continue
                log.info("results for run %s not acked; sending again in %.1f s", d.run, d.delay)
                d.handler, d.retry_at, d.delay = None, now + d.delay, min(d.delay * 2, 5.0)
                keep.append(d)
        self._deliveries = keep

    def _answered(self, d: _Delivery) -> bool:
        """Whether the master answered this delivery (an ack, or a refusal that resending cannot help)."""
        for r in d.replies:
            if r.ok is None:
                text = _err_text(r)
                if text != "Timeout":
                    log.warning("run %s refused %d results: %s", d.run, d.n, text)
                    return True
                continue
            try:
                ack = wire.decode(r.ok.payload, ResultAck)
            except WireError as err:
                log.warning("ignored an ack from run %s: %s", d.run, err)
                continue
            for job_id, status in ack.acks.items():
                if status != "accepted":
                    log.info("result of job %s: %s", job_id, status)
            return True
        return False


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


def _die_with_parent() -> None:
    # A SIGKILLed supervisor cannot stop its children: have the kernel send them SIGTERM.
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:
        pass


def _child_main(opts: WorkerOptions, parent: int, level: int) -> None:
    logging.basicConfig(level=level, format=f"%(asctime)s worker[{os.getpid()}] %(levelname)s %(message)s")
    _die_with_parent()
    if os.getppid() != parent:
        return
    sys.exit(serve_process(opts))


def _supervise(opts: WorkerOptions, processes: int) -> int:
    """Start `processes` evaluating processes, restart those that die, stop all on a signal."""
    from worker import service as this  # picklable by module name even when run as __main__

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
    **options: Any,
) -> int:
    """`demewalk worker`: N evaluating processes, each with its own session; returns the exit code.

    options are WorkerOptions fields (mode, listen, runs, prefetch, wait_s, lease_s, ...). With
    processes > 1 the factory must be importable by a fresh process ("module:function" is safest).
    """
    if processes < 1:
        raise ValueError(f"processes={processes} must be at least 1")
    if not connect and not options.get("config_file") and options.get("mode", "client") == "client":
        connect = DEFAULT_CONNECT  # a client needs somewhere to connect: a router on this host
    opts = WorkerOptions(connect=tuple(connect), factory=evaluate_factory, **options)
    opts = replace(opts, listen=tuple(opts.listen), runs=tuple(opts.runs))
    if processes == 1:
        return serve_process(opts)
    return _supervise(opts, processes)


# -- local runs ----------------------------------------------------------------------------------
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


@contextmanager
def local_workers(
    connect: Sequence[str], processes: int, evaluate_factory: str = DEFAULT_FACTORY, *extra_args: str
) -> Iterator[subprocess.Popen[bytes]]:
    """`demewalk run`'s local workers: a `python -m worker.service` child, stopped (SIGTERM) on exit."""
    cmd = [sys.executable, "-m", "worker.service", "--processes", str(processes), "--factory",
           evaluate_factory, *extra_args]
    for ep in connect:
        cmd += ["--connect", ep]
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]))
    # The workers report on stderr; their stdout only carries PyBullet's connect chatter, which
    # would break into the master's progress lines.
    proc = subprocess.Popen(cmd, cwd=root, env=env, stdout=subprocess.DEVNULL)
    try:
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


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
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.prefetch is not None and not 0 <= args.prefetch <= MAX_PREFETCH:
        parser.error(f"--prefetch {args.prefetch}: give 0 to {MAX_PREFETCH}")
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s worker %(levelname)s %(message)s")
    return run_worker(
        args.connect, args.processes, args.factory, mode=args.mode, listen=args.listen, runs=args.runs,
        prefetch=args.prefetch, wait_s=args.wait, lease_s=args.lease, config_file=args.zenoh_config,
    )


if __name__ == "__main__":
    sys.exit(main())
