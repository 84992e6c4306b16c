"""The Dispatcher: the job book (book.py) served over one Zenoh session, with the run's other queryables.

Two threads: the dispatcher thread owns the book and every query about jobs (zenoh callbacks only
enqueue: a blocking callback stalls other keys, zenoh.md (g)); RunQueries' thread (queries.py)
answers status, best and history, which call the master's callbacks. What this module adds to the
book is the network's side: long polls parked until jobs come, results held until the first
batch, replies that fail, the workers' liveliness tokens, and queries always dropped so that
their gets end. Bad input (malformed bytes, another protocol version, unknown job or run) is
logged and dropped with an error reply; it never stops the dispatcher. The keys and their
replies are listed in the package's docstring.

Longer than this project's 400 lines: one class whose thread owns every piece of job state, and
the network's side of each rule sits next to the others it must agree with (a parked request, a
re-issued lease, a held result, a claim on a pre-walk); the rules themselves live in book.py,
prewalks.py and split.py.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from demewalk.common import keys, wire
from demewalk.common.config import RunConfig
from demewalk.common.messages import EvalJob, EvalResult
from demewalk.common.protocol import (
    AckStatus,
    ConfigReply,
    JobBatch,
    JobRequest,
    ResultAck,
    ResultBatch,
    RunInfo,
    StatusReport,
)
from demewalk.common.wire import MSGPACK, WireError
from demewalk.master.dispatch.book import Batch, DispatchEvent, DispatchStats, JobBook, JobFailedError
from demewalk.master.dispatch.prewalk_service import PrewalkService
from demewalk.master.dispatch.prewalks import DEFAULT_CLAIM_S, PrewalkStats
from demewalk.master.dispatch.queries import BestFn, HistoryFn, RunQueries, StatusFn
from demewalk.master.dispatch.replies import drop, reply_err
from demewalk.master.dispatch.split import TRIAL_JOB_MODES, Merger, TrialJobs, should_split, split
from demewalk.master.dispatch.spot import MismatchPolicy

log = logging.getLogger(__name__)

Observer = Callable[[DispatchEvent], None]

#: Inbox events that carry a zenoh Query, which must be dropped when the dispatcher stops.
_QUERIES = frozenset({"jobs", "results", "prewalks", "offer"})


@dataclass(slots=True)
class _Parked:
    query: zenoh.Query
    worker: str
    capacity: int
    deadline: float
    acks: dict[str, AckStatus]  # of the outcomes its request carried, sent with whatever answers it
    prewalks: bool  # the worker takes the ready pre-walks of its jobs' seeds with them


class Dispatcher:
    """Owns one run's job queue and serves it over a Zenoh session (the caller owns the session).

    One batch at a time: evaluate_batch replaces an unfinished batch. `observer` is called on the
    dispatcher's threads (and zenoh's, for config-served): it must be quick and thread-safe.
    spot_fraction, on_mismatch, spot_beside: the book's spot checks (book.py), off at 0. share_prewalks:
    serve the pre-walks workers compute to the other workers (prewalks.py), and hand idle workers
    the next generation's (`foresee`); off, every process simulates its own. trial_jobs: split
    each individual's job into one job per trial (split.py): "on", "off", or "auto" when a batch
    would give the workers alive fewer than a few jobs each. None of these changes a result.
    """

    def __init__(
        self,
        session: zenoh.Session,
        run_id: str,
        cfg: RunConfig,
        lease_s: float,
        *,
        status_fn: StatusFn | None = None,
        best_fn: BestFn | None = None,
        history_fn: HistoryFn | None = None,
        observer: Observer | None = None,
        max_batch: int = 256,
        max_wait_s: float = 10.0,
        max_failures: int = 3,
        rate_window_s: float = 30.0,
        early_hold_s: float = 30.0,
        spot_fraction: float = 0.0,
        on_mismatch: MismatchPolicy = "warn",
        spot_beside: bool = True,
        share_prewalks: bool = True,
        claim_s: float = DEFAULT_CLAIM_S,
        trial_jobs: TrialJobs = "auto",
    ) -> None:
        if lease_s <= 0:
            raise ValueError(f"lease_s={lease_s} must be positive")
        self.session = session
        self.run_id = keys.check_run_id(run_id)
        self.cfg = cfg
        self.digest = cfg.digest()
        self.lease_s = float(lease_s)
        self.max_batch = max_batch
        self.max_wait_s = max_wait_s
        self.max_failures = max_failures
        self.rate_window_s = rate_window_s
        self.early_hold_s = early_hold_s
        if trial_jobs not in TRIAL_JOB_MODES:
            raise ValueError(f"trial_jobs={trial_jobs!r} is not one of {', '.join(TRIAL_JOB_MODES)}")
        self.trial_jobs: TrialJobs = trial_jobs
        #: Whether the latest batch went out as one job per trial.
        self.last_split = False
        #: When set (e.g. to the engine's stop event), a waiting result iterator ends early.
        self.stop: threading.Event | None = None
        self._observer = observer
        self.started_at = time.time()

        # Dispatcher-thread state: touched by _loop only.
        self._inbox: queue.Queue[tuple[Any, ...]] = queue.Queue()
        self._book = JobBook(self.run_id, self.lease_s, max_batch=max_batch, max_failures=max_failures,
                             rate_window_s=rate_window_s, spot_fraction=spot_fraction, on_mismatch=on_mismatch,
                             spot_beside=spot_beside, notify=self._notify)
        self._parked: collections.deque[_Parked] = collections.deque()
        self._prewalks = (PrewalkService(self.run_id, self.digest, cfg.world.urdf_sha256, claim_s=claim_s,
                                         max_wait_s=max_wait_s) if share_prewalks else None)
        self._stats = DispatchStats()
        #: Queries taken from the workers by kind ("jobs", "results", "prewalks", "offer"): what the
        #: dispatcher's thread pays per query (a reply and a drop) is its main cost at scale.
        self.queries: collections.Counter[str] = collections.Counter()
        self._closed = threading.Event()
        # Results that arrive before the first batch (a restarted master whose engine is still
        # loading) are held, so the retries of workers that finished before the restart count.
        # Those that came with a job request are held without their query (they are acked when sent again).
        self._early: collections.deque[tuple[float, zenoh.Query | None, ResultBatch]] = collections.deque()

        self._config_reply = wire.encode(ConfigReply.of(self.run_id, cfg))
        self._info_reply = wire.encode(
            RunInfo(run_id=self.run_id, config_digest=self.digest, started_at=self.started_at)
        )
        self._queries = RunQueries(self.run_id, cfg, self.stats, status_fn=status_fn, best_fn=best_fn,
                                   history_fn=history_fn)
        self._threads = [threading.Thread(target=self._loop, name=f"dispatch-{run_id}", daemon=True)]
        self._threads[0].start()
        self._threads.append(self._queries.thread)
        self._declared: list[Any] = []
        try:
            self._declare()
        except BaseException:
            self.close()
            raise

    # -- declarations (callbacks only enqueue or send a precomputed reply) ----------------------
    def _declare(self) -> None:
        s, run, inbox = self.session, self.run_id, self._inbox
        # One at a time, so that close() undeclares whatever was declared before a failure: a
        # callback left declared keeps the process from exiting (zenoh.md (g)).
        add = self._declared.append
        add(s.declare_queryable(keys.jobs(run), lambda q: inbox.put(("jobs", q))))
        add(s.declare_queryable(keys.results(run), lambda q: inbox.put(("results", q))))
        add(s.declare_queryable(keys.config(run, self.digest), self._on_config))
        add(s.declare_queryable(keys.run_info(run), self._on_info))
        if self._prewalks is not None:
            add(s.declare_queryable(keys.prewalks(run), lambda q: inbox.put(("prewalks", q))))
            add(s.declare_queryable(keys.prewalk_offer(run), lambda q: inbox.put(("offer", q))))
        self._queries.declare(s, add)
        add(s.liveliness().declare_subscriber(
            keys.workers_all(),
            lambda smp: inbox.put(("live", str(smp.key_expr), smp.kind == zenoh.SampleKind.PUT)),
            history=True,
        ))

    def _on_config(self, q: zenoh.Query) -> None:
        with q:
            q.reply(keys.config(self.run_id, self.digest), self._config_reply, encoding=MSGPACK)
        self._emit("config-served")

    def _on_info(self, q: zenoh.Query) -> None:
        with q:
            q.reply(keys.run_info(self.run_id), self._info_reply, encoding=MSGPACK)

    # -- the engine's side ------------------------------------------------------------------------
    def evaluate_batch(self, jobs: Sequence[EvalJob]) -> Iterator[EvalResult]:
        """Queue these jobs (replacing any unfinished batch) and yield each job's first result.

        Raises ValueError at once for jobs of another run or config, or duplicate job ids; the
        iterator raises JobFailedError when a job failed on workers max_failures times, and its
        subclass SpotCheckMismatch when a spot check found two results differ under policy "stop".
        """
        if self._closed.is_set():
            raise RuntimeError("dispatcher is closed")
        Batch.of(jobs, self.run_id, self.digest)  # the checks apply to the jobs as given
        merger = None
        self.last_split = should_split(self.trial_jobs, len(jobs), len(self._stats.workers))
        if self.last_split:
            merger = Merger.of(jobs)
            jobs = split(jobs)
        batch = Batch.of(jobs, self.run_id, self.digest)
        self._inbox.put(("submit", batch))
        return self._results(batch, merger)

    def _results(self, batch: Batch, merger: Merger | None = None) -> Iterator[EvalResult]:
        n = 0
        try:
            while n < len(batch.entries):
                try:
                    item = batch.out.get(timeout=0.5)  # a timeout keeps Ctrl-C responsive
                except queue.Empty:
                    if self._closed.is_set():
                        raise RuntimeError("dispatcher closed before the batch finished") from None
                    if self.stop is not None and self.stop.is_set():
                        return  # the engine was asked to stop: it keeps what it has, a restart does the rest
                    continue
                if isinstance(item, JobFailedError):
                    raise item
                n += 1
                if merger is None:
                    yield item
                elif (whole := merger.add(item)) is not None:
                    yield whole
        finally:
            if n < len(batch.entries):
                self._inbox.put(("cancel", batch))

    def foresee(self, seeds: Sequence[int]) -> None:
        """Trial seeds the next generation will probably need: idle workers compute their pre-walks
        while the current batch finishes (nothing without shared pre-walks)."""
        if self._prewalks is not None and seeds:
            self._inbox.put(("foresee", tuple(int(s) for s in seeds)))

    def stats(self) -> DispatchStats:
        """The latest snapshot of the dispatcher's state."""
        return self._stats

    def prewalk_stats(self) -> PrewalkStats | None:
        """Counts of the shared pre-walks (None when they are off); read after close, or as a rough live view."""
        return self._prewalks.stats if self._prewalks is not None else None

    def close(self) -> None:
        """Undeclare everything and stop the threads; parked workers get empty batches."""
        if self._closed.is_set():
            return
        for d in self._declared:
            try:
                d.undeclare()
            except Exception as err:  # the session may already be closed
                log.debug("undeclare failed: %s", err)
        self._declared.clear()
        self._closed.set()
        self._inbox.put(("stop",))
        self._queries.stop()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=10)

    def __enter__(self) -> Dispatcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the dispatcher thread ----------------------------------------------------------------
    def _notify(self, event: DispatchEvent) -> None:
        if self._observer is not None:
            try:
                self._observer(event)
            except Exception:
                log.exception("dispatch observer failed")

    def _emit(self, kind: str, job_id: str = "", worker: str = "", detail: str = "") -> None:
        self._notify(DispatchEvent(kind, job_id, worker, detail))

    def _loop(self) -> None:
        while True:
            now = time.monotonic()
            expiry = self._book.next_expiry()
            wake = min(
                [0.5]
                + ([expiry - now] if expiry is not None else [])
                + ([min(p.deadline for p in self._parked) - now] if self._parked else [])
                + ([self._early[0][0] - now] if self._early else [])
                + ([w - now] if self._prewalks is not None and (w := self._prewalks.next_wake()) is not None else [])
            )
            events: list[tuple[Any, ...]] = []
            try:
                events.append(self._inbox.get(timeout=max(0.0, wake)))
                # Drain what else is waiting, so a burst costs one round of expiry and snapshot.
                while len(events) < 256:
                    events.append(self._inbox.get_nowait())
            except queue.Empty:
                pass
            for i, ev in enumerate(events):
                if ev[0] == "stop":
                    for later in events[i + 1:]:
                        if later[0] in _QUERIES:
                            drop(later[1])
                    # the last snapshot, so that stats() after close counts everything handled
                    self._stats = self._book.stats(time.monotonic(), time.time() - self.started_at)
                    self._shutdown()
                    return
                try:
                    self._handle(ev)
                except Exception:
                    log.exception("dispatcher: error handling %s; continuing", ev[0])
            try:
                now = time.monotonic()
                self._expire(now)
                self._serve_parked(now)
                if self._prewalks is not None:
                    self._prewalks.housekeeping(now)
                self._stats = self._book.stats(now, time.time() - self.started_at)
            except Exception:
                log.exception("dispatcher: error in housekeeping; continuing")

    def _handle(self, ev: tuple[Any, ...]) -> None:
        kind = ev[0]
        if kind in _QUERIES:
            self.queries[kind] += 1
        if kind == "jobs":
            self._on_job_request(ev[1])
        elif kind == "results":
            self._on_results(ev[1])
        elif kind == "live":
            self._on_liveliness(ev[1], ev[2])
        elif kind == "submit":
            self._submit(ev[1])
        elif kind == "cancel":
            self._book.cancel(ev[1])
        elif self._prewalks is None:
            return
        elif kind == "prewalks":
            self._prewalks.on_request(ev[1], time.monotonic())
        elif kind == "offer":
            self._prewalks.on_offer(ev[1], time.monotonic())
        elif kind == "foresee":
            self._prewalks.foresee(ev[1])

    def _shutdown(self) -> None:
        if self._prewalks is not None:
            self._prewalks.shutdown()
        for p in self._parked:
            self._reply_batch(p.query, p.worker, [], acks=p.acks)
        self._parked.clear()
        for _, q, _ in self._early:
            if q is not None:
                drop(q)  # unanswered: the worker sends again to whichever master comes next
        self._early.clear()
        while True:  # queries still waiting in the inbox: end their gets now
            try:
                ev = self._inbox.get_nowait()
            except queue.Empty:
                break
            if ev[0] in _QUERIES:
                drop(ev[1])

    def _submit(self, batch: Batch) -> None:
        self._book.submit(batch)
        if self._prewalks is not None:
            self._prewalks.submit({s for e in batch.entries.values() for s in e.job.trial_seeds})
        while self._early:
            _, q, rb = self._early.popleft()
            self._answer_results(q, rb)

    def _expire(self, now: float) -> None:
        while self._early and self._early[0][0] <= now:
            _, q, rb = self._early.popleft()
            self._answer_results(q, rb)
        self._book.expire(now)
        if any(p.deadline <= now for p in self._parked):
            keep: collections.deque[_Parked] = collections.deque()
            for p in self._parked:
                if p.deadline <= now:
                    self._reply_batch(p.query, p.worker, [], acks=p.acks)
                else:
                    keep.append(p)
            self._parked = keep

    def _serve_parked(self, now: float) -> None:
        if not self._parked or self._book.n_queued == 0:
            return
        # A worker for whom the queue holds only spot checks of its own results stays parked:
        # answering it with nothing would only bring its request straight back.
        # Each takes at most its fair share of what is queued, so that the first parked of many,
        # asking for a whole prefetch, does not leave the last none of a small batch.
        share = max(1, self._book.n_queued // len(self._parked))
        keep: collections.deque[_Parked] = collections.deque()
        for p in self._parked:
            if self._book.n_queued > 0 and self._book.available_to(p.worker):
                self._reply_batch(p.query, p.worker, self._book.take(p.worker, min(p.capacity, share), now),
                                  acks=p.acks, prewalks=p.prewalks)
            else:
                keep.append(p)
        self._parked = keep

    def _reply_batch(self, query: zenoh.Query, worker: str, jobs: list[EvalJob], precompute: tuple[int, ...] = (),
                     acks: dict[str, AckStatus] | None = None, prewalks: bool = False) -> None:
        """Answer a job request (and end its query): the jobs leased, the acks of the outcomes it
        carried, and, asked for, the ready pre-walks of the jobs' seeds this worker was not sent."""
        try:
            snaps = (self._prewalks.for_jobs(worker, (s for j in jobs for s in j.trial_seeds))
                     if prewalks and jobs and self._prewalks is not None else ())
            batch = JobBatch(run_id=self.run_id, jobs=jobs, precompute=precompute,
                             config_digest=self.digest if precompute else "", acks=acks or {}, prewalks=snaps)
            query.reply(keys.jobs(self.run_id), wire.encode(batch), encoding=MSGPACK)
        except Exception as err:
            # The worker never got these jobs: put them back rather than wait for the lease.
            log.warning("job reply to %s failed (%s); re-queueing %d jobs", worker, err, len(jobs))
            self._book.put_back(worker, jobs)
        finally:
            drop(query)

    # -- requests from workers ----------------------------------------------------------------
    def _on_job_request(self, query: zenoh.Query) -> None:
        try:
            req = wire.decode(query.payload, JobRequest)
        except WireError as err:
            log.warning("dropped a job request: %s", err)
            self._emit("dropped", detail=f"job request: {err}")
            reply_err(query, f"bad job request: {err}")
            return
        now = time.monotonic()
        acks: dict[str, AckStatus] = {}
        if req.results or req.failures:
            acks = self._take_outcomes(None, req.outcomes(), now)
        why = self._book.excluded(req.worker_id)
        if why is not None:
            reply_err(query, f"worker {req.worker_id} cannot evaluate run {self.run_id} ({why[:300]}); "
                             "it is given none of its jobs")
            return
        jobs = self._book.take(req.worker_id, req.capacity, now)
        if not jobs and req.capacity > 0 and self._prewalks is not None and not self._book.available_to(req.worker_id):
            # Nothing to evaluate: the idle tail of a generation computes the next one's pre-walks.
            hint = self._prewalks.hint(req.worker_id, now)
            if hint:
                self._reply_batch(query, req.worker_id, [], hint, acks=acks)
                return
        if jobs or req.wait_s <= 0 or req.capacity == 0:
            self._reply_batch(query, req.worker_id, jobs, acks=acks, prewalks=req.prewalks)
        else:
            self._parked.append(_Parked(query, req.worker_id, req.capacity, now + min(req.wait_s, self.max_wait_s),
                                        acks, req.prewalks))
            self._emit("parked", worker=req.worker_id)

    def _on_results(self, query: zenoh.Query) -> None:
        try:
            rb = wire.decode(query.payload, ResultBatch)
        except WireError as err:
            log.warning("dropped a result batch: %s", err)
            self._emit("dropped", detail=f"results: {err}")
            reply_err(query, f"bad result batch: {err}")
            return
        self._take_outcomes(query, rb, time.monotonic())

    def _take_outcomes(self, query: zenoh.Query | None, rb: ResultBatch, now: float) -> dict[str, AckStatus]:
        """Take a worker's outcomes, from a result delivery (query) or a job request (None, and the
        acks returned go in the job batch); held, unacked, when they come before the first batch."""
        if not self._book.ever_submitted and self.early_hold_s > 0:
            self._early.append((now + self.early_hold_s, query, rb))
            self._emit("held", worker=rb.worker_id, detail=str(len(rb.results) + len(rb.failures)))
            return {}
        return self._answer_results(query, rb)

    def _answer_results(self, query: zenoh.Query | None, rb: ResultBatch) -> dict[str, AckStatus]:
        acks: dict[str, AckStatus] = {}
        now = time.monotonic()
        for res in rb.results:
            acks[res.job_id] = self._book.accept(res, rb.worker_id, now)
        for fail in rb.failures:
            acks[fail.job_id] = self._book.fail(fail, rb.worker_id)
        if query is None:
            return acks
        try:
            query.reply(keys.results(self.run_id), wire.encode(ResultAck(run_id=self.run_id, acks=acks)),
                        encoding=MSGPACK)
        except Exception as err:
            log.warning("ack to %s failed: %s", rb.worker_id, err)  # the worker will send again
        finally:
            drop(query)
        return acks

    def _on_liveliness(self, key: str, alive: bool) -> None:
        worker = keys.worker_of(key)
        if worker is None:
            return
        if alive:
            self._book.worker_joined(worker)
            return
        self._book.worker_left(worker)
        if self._prewalks is not None:
            self._prewalks.worker_left(worker, time.monotonic())
        keep: collections.deque[_Parked] = collections.deque()
        for p in self._parked:
            if p.worker == worker:
                drop(p.query)  # its get is gone with it; leasing to it would only wait out the lease
            else:
                keep.append(p)
        self._parked = keep

    def status_report(self) -> StatusReport:
        """The current StatusReport: the engine's callback plus the dispatcher's snapshot."""
        return self._queries.status_report()
