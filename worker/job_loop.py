"""One evaluating process's loop: pull jobs from the masters, evaluate them, deliver the results.

Per process: discover runs (get demewalk/runs/*, or the runs given), long-poll a run's jobs
queryable, fetch each config once by its digest (worker/evaluators.py keeps the evaluator built from
it), evaluate, deliver results keyed by job id and retry until the master acks them. Results ride on
the next job request to their run when one is due (its reply carries their acks, and the ready
pre-walks of the jobs it leases), which saves the master a query per delivery; those a request did
not deliver are sent on their own, with retries. A process holds its next job while it evaluates one
(a prefetch sized to its measured speed, at least one; worker/prefetch.py), so it never waits for
work while the master has some, and it takes no more than that, so work spreads over processes and
machines by itself. The loop keeps nothing the master cannot lose: a job it dies with, held or under
evaluation, is leased to it and issued again; a held job past its lease is issued again like any
other, and the copy this worker may still deliver is acked as a duplicate and dropped.
worker/service.py runs the loop in processes.

One module, though near 500 lines: one loop on one thread, whose pulls, deliveries and pre-walk
hints share the same held jobs and pending results (a result rides on a pull; a pull's reply acks
a delivery and brings snapshots), so each rule's code sits beside the others it must agree with.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from contextlib import suppress
from dataclasses import dataclass, field
from typing import Any

import zenoh

from demewalk.common import keys, wire
from demewalk.common.messages import EvalJob, EvalResult
from demewalk.common.protocol import JobBatch, JobFailure, JobRequest, ResultAck, ResultBatch, RunInfo
from demewalk.common.wire import WireError
from demewalk.common.zconf import Mode, make_config
from demewalk.worker.evaluators import (
    BadConfigError,
    ConfigUnavailableError,
    EvaluatorCache,
    EvaluatorFactory,
    resolve_factory,
)
from demewalk.worker.prefetch import MAX_PREFETCH, EvalSpeed, prefetch_for

log = logging.getLogger(__name__)

#: The evaluator of `demewalk worker`: worker.trial.TrialRunner.
DEFAULT_FACTORY = "demewalk.worker.service:trial_runner_factory"
#: A job pull waits wait_s at the master; the get allows this much more (s) for the reply to travel.
REPLY_MARGIN_S = 5.0
#: How long (s) a result delivery waits for its ack before sending again.
ACK_TIMEOUT_S = 5.0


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


Outcome = EvalResult | JobFailure
#: The most outcomes one job request carries (the rest go in the next, or on their own).
MAX_CARRIED = 256


@dataclass
class _Pull:
    """A job request on its way: the master leases the jobs when it answers."""

    run: str
    handler: Any
    capacity: int
    prefetching: bool  # sent while an evaluation runs (no long poll)
    jobs: list[EvalJob] = field(default_factory=list)
    hints: list[tuple[str, str, tuple[int, ...]]] = field(default_factory=list)
    answered: bool = False
    refused: bool = False
    carried: list[Outcome] = field(default_factory=list)  # outcomes sent with the request
    acked: set[str] = field(default_factory=set)  # job ids of those the reply acked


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
        self._evaluators = EvaluatorCache(self.session, resolve_factory(self.opts.factory),
                                       self.opts.max_configs, self.stop, self.worker_id)
        self._runs: dict[str, _RunState] = {r: _RunState() for r in self.opts.runs}
        self._next_discovery = 0.0
        self._turn = 0
        self._empty_pulls = 0
        self._speed = EvalSpeed()
        self._held: collections.deque[EvalJob] = collections.deque()
        #: Pre-walks a master asked this idle worker to compute: (run, config digest, seeds).
        self._hints: collections.deque[tuple[str, str, tuple[int, ...]]] = collections.deque()
        self._pull: _Pull | None = None
        #: Runs a prefetch found empty: not asked again until this worker is idle (the others still are).
        self._dry: set[str] = set()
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
                # A hint first: its seeds are claimed for this worker, and jobs of other workers
                # (or its own held ones) may wait for them, while it would wait for theirs.
                if self._hints:
                    self._precompute_one()
                elif self._held:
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
        self._top_up(evaluating=True)  # the next job comes while this one runs (with the last results)
        self._send_pending(force=False)  # what that request did not carry
        out = self._evaluate(job)
        if out is not None:
            self._pending.append(out)
        self._poll_pull(block=False)
        # Held jobs left: the next one's start sends a request that carries these results at once,
        # or, when none is due, they go by the flush rule. None left: the idle turn next sends them
        # with its request for work, or on their own (a request is already on its way).
        if self._held and not self._pull_due():
            self._send_pending(force=False)
        self._poll_deliveries(block=False)

    def _precompute_one(self) -> None:
        """Compute the pre-walks of one hint (a pre-walk's time: a held job waits no longer than that)."""
        run, digest, seeds = self._hints.popleft()
        try:
            self._evaluators.precompute(run, digest, seeds)
        except Exception:
            log.exception("computing pre-walks %s of run %s failed", seeds, run)
        self._poll_pull(block=False)
        self._send_pending(force=True)
        self._poll_deliveries(block=False)

    def _idle(self) -> None:
        # Acks first: the master may be waiting for these results to close its generation, and the
        # jobs of the next one come only then. The results not yet sent go with the request for
        # those jobs (the master takes them as it arrives), or on their own.
        self._poll_deliveries(block=True)
        self._dry.clear()
        if self._pull is None:
            self._top_up(evaluating=False)
        self._send_pending(force=True)
        retrying = any(d.handler is None for d in self._deliveries)
        if self._pull is not None and not retrying:
            self._poll_pull(block=True)
        elif self._pull is not None:  # results wait to be sent again: look at both now and then
            self._poll_pull(block=False)
            self.stop.wait(0.05)
        else:
            self.stop.wait(0.05 if retrying else 0.5)  # nothing to ask: look again shortly

    def _flush(self) -> None:
        """On stop: send what is computed once and wait for those acks (no retries); outcomes that a
        request in flight carries are sent again (a copy the master already has is a duplicate)."""
        with suppress(Exception):  # the session may be closing
            if self._pull is not None:
                self._pending.extend(self._pull.carried)
                self._pull = None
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

    def _next_run(self, skip: set[str] | frozenset[str] = frozenset()) -> str | None:
        """The next run to ask, in turn among those not cooling down and not in skip (None: none)."""
        now = time.monotonic()
        if now >= self._next_discovery:
            self._discover(now)
        ready = sorted(r for r, st in self._runs.items() if st.cooldown_until <= now and r not in skip)
        if not ready:
            return None
        self._turn = (self._turn + 1) % len(ready)
        return ready[self._turn]

    # -- pull -----------------------------------------------------------------------------------
    def _wants_pull(self, have: int) -> bool:
        """Whether holding `have` jobs (with the one being evaluated) calls for a pull: they have
        fallen to half the target (half full or more: one larger pull later, not one per job)."""
        target = 1 + self.prefetch()
        return have < target and have <= target - max(1, target // 2)

    def _pull_due(self) -> bool:
        """Whether the next evaluation's start sends a pull (which then carries the results so far)."""
        return self._pull is None and bool(self._held) and self._wants_pull(len(self._held))

    def _top_up(self, evaluating: bool) -> None:
        """Send a pull if the jobs held (with the one being evaluated) have fallen to half the target."""
        if self._pull is not None:
            return
        target = 1 + self.prefetch()
        have = len(self._held) + int(evaluating)
        if not self._wants_pull(have):
            return
        run = self._next_run(self._dry if evaluating else frozenset())
        if run is None:
            return
        if have == 0:
            # Idle: the whole target in one request (a parked request takes no more than its fair
            # share of a batch that arrives, so the last to ask is not left without a job).
            self._start_pull(run, target, prefetching=False)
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
        carried = [o for o in self._pending if o.run_id == run][:MAX_CARRIED]
        if carried:
            ids = {id(o) for o in carried}
            self._pending = [o for o in self._pending if id(o) not in ids]
            self._last_delivery = time.monotonic()
        req = wire.encode(JobRequest(
            worker_id=self.worker_id, capacity=capacity, wait_s=wait,
            results=tuple(o for o in carried if isinstance(o, EvalResult)),
            failures=tuple(o for o in carried if isinstance(o, JobFailure)),
            prewalks=self._evaluators.shares(run),
        ))
        handler = self.session.get(keys.jobs(run), payload=req, timeout=wait + REPLY_MARGIN_S)
        self._pull = _Pull(run, handler, capacity, prefetching, carried=carried)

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
                batch = wire.decode(r.ok.payload, JobBatch)
                p.jobs.extend(batch.jobs)
                if batch.precompute and batch.config_digest:
                    p.hints.append((p.run, batch.config_digest, batch.precompute))
                self._evaluators.stock(batch.prewalks)
                for job_id, status in batch.acks.items():
                    p.acked.add(job_id)
                    if status != "accepted":
                        log.info("result of job %s: %s", job_id, status)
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
        self._hints.extend(p.hints)
        unacked = [o for o in p.carried if o.job_id not in p.acked]
        if unacked:  # the request did not deliver them: on their own now, retried like any delivery
            self._deliver(p.run, unacked, time.monotonic())
        if p.prefetching:
            if p.jobs:
                self._dry.discard(p.run)
            else:
                self._dry.add(p.run)
        else:
            self._empty_pulls = 0 if (p.jobs or p.hints) else self._empty_pulls + 1

    # -- evaluate and deliver -------------------------------------------------------------------
    def _evaluate(self, job: EvalJob) -> Outcome | None:
        try:
            fn = self._evaluators.get(job.run_id, job.config_digest)
        except ConfigUnavailableError as err:
            log.warning("skipped job %s: %s (the master will issue it again)", job.job_id, err)
            return None
        except BadConfigError as err:
            log.error("job %s: %s", job.job_id, err)
            st = self._runs.get(job.run_id)
            if st is not None:  # don't keep taking this run's jobs only to fail them
                st.cooldown_until = time.monotonic() + 60.0
            return JobFailure(run_id=job.run_id, job_id=job.job_id, error=str(err)[:4000], incompatible=True)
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
            self._deliver(run, its, now)

    def _deliver(self, run: str, its: list[Outcome], now: float) -> None:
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
