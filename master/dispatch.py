"""Job dispatch over Zenoh: the master's end of the protocol, behind the engine's evaluate_batch.

`Dispatcher(session, run_id, cfg, lease_s)` declares the run's queryables (keys in common/keys.py):

* jobs: a worker sends JobRequest{worker_id, capacity, wait_s} and gets a JobBatch of at most
  `capacity` jobs, each leased to it. With none waiting the request is parked up to wait_s (a long
  poll), so a worker gets work the moment the engine submits it. Workers pull, so work spreads by
  itself to whoever is free, and a job is with one worker at a time in normal operation.
* results: a ResultBatch is answered with a ResultAck (status per job id). The first valid result of
  a job wins; later copies are acked "duplicate" and dropped. The worker retries until acked.
* leases: a leased job is issued again (at the front of the queue) when its worker's liveliness
  token goes (a kill: seen within milliseconds) or when lease_s passes (a hung worker).
* config/<digest>, runs/<run>: the run's canonical config (ConfigReply) and its RunInfo.
* status: a plain `get demewalk/<run>/status` answers JSON (application/json), the StatusReport of
  common/protocol.py: {"protocol", "generation", "demes": [{"deme", "occupancy", "threshold",
  "best", "mean"}], "highest_deme", "run_id", "config_digest", "workers_alive", "workers": [ids],
  "evals_per_s", "jobs_total", "jobs_done", "jobs_queued", "jobs_in_flight", "reissued_total",
  "time"}; the engine's part comes from `status_fn`.
* best/<deme>: BestGenome (msgpack) from `best_fn(deme)`.
* history: a plain `get demewalk/<run>/history?since=G` answers JSON, the HistoryReport of
  common/protocol.py from `history_fn(G)`: {"protocol", "run_id", "since", "generations":
  [{"generation", "evaluations", "demes": [{"deme", "occupancy", "threshold", "best", "mean"}]}],
  "invasions": [{"deme", "generation", "score", "evaluations"}], "next_since"}: the completed
  generations from G on (at most HISTORY_PAGE; next_since, when not null, is where the rest starts).

One dispatcher thread owns all job state; zenoh callbacks only enqueue (a blocking callback stalls
other keys, zenoh.md (g)). The dispatcher moves bytes: it never changes a job or a result, so the
run's outcome does not depend on it. Bad input (malformed bytes, another protocol version, unknown
job or run) is logged and dropped with an error reply; it never stops the dispatcher.
"""

from __future__ import annotations

import collections
import contextlib
import heapq
import itertools
import logging
import math
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from common import keys, wire
from common.config import RunConfig
from common.messages import EvalJob, EvalResult
from common.protocol import (
    AckStatus,
    BestGenome,
    ConfigReply,
    DemeStatus,
    EngineStatus,
    HistoryReport,
    JobBatch,
    JobFailure,
    JobRequest,
    ResultAck,
    ResultBatch,
    RunInfo,
    StatusReport,
)
from common.wire import MSGPACK, WireError

log = logging.getLogger(__name__)

JSON = "application/json"

StatusFn = Callable[[], EngineStatus]
BestFn = Callable[[int], BestGenome | None]
HistoryFn = Callable[[int], HistoryReport]


class JobFailedError(RuntimeError):
    """A job that failed on workers max_failures times; raised from the evaluate_batch iterator."""

    def __init__(self, job_id: str, errors: Sequence[str]) -> None:
        super().__init__(f"job {job_id} failed {len(errors)} times: " + " | ".join(errors))
        self.job_id = job_id
        self.errors = tuple(errors)


@dataclass(frozen=True, slots=True)
class DispatchEvent:
    """What the dispatcher did, for observers (tests, logs): kind and its subject.

    kinds: leased, reissued (detail: worker-lost, lease-expired, failed, reply-failed), accepted,
    duplicate, dropped (detail: the reason), held (results before the first batch), worker-joined,
    worker-left, config-served, submitted, cancelled.
    """

    kind: str
    job_id: str = ""
    worker: str = ""
    detail: str = ""


Observer = Callable[[DispatchEvent], None]


@dataclass(frozen=True, slots=True)
class DispatchStats:
    """A snapshot of the dispatcher's state; evals_per_s over the last rate window."""

    workers: tuple[str, ...] = ()
    jobs_total: int = 0
    jobs_done: int = 0
    jobs_queued: int = 0
    jobs_in_flight: int = 0
    reissued_total: int = 0
    accepted_total: int = 0
    evals_per_s: float = 0.0


_QUEUED, _LEASED, _DONE = "queued", "leased", "done"


@dataclass(slots=True)
class _Entry:
    job: EvalJob
    state: str = _QUEUED
    worker: str = ""
    seq: int = 0  # lease number: a stale heap entry has an older one
    errors: list[str] = field(default_factory=list)


@dataclass(slots=True)
class _Batch:
    entries: dict[str, _Entry]
    out: queue.Queue[EvalResult | JobFailedError]
    remaining: int


@dataclass(slots=True)
class _Parked:
    query: zenoh.Query
    worker: str
    capacity: int
    deadline: float


def _drop(query: zenoh.Query) -> None:
    # A get ends only when its Query is dropped (zenoh.md (b)); never leave one to the collector.
    with contextlib.suppress(Exception):  # already dropped, or the session is closed
        query.drop()


def _reply_err(query: zenoh.Query, text: str) -> None:
    try:
        query.reply_err(f"demewalk: {text}".encode())
    except Exception as err:
        log.debug("error reply failed: %s", err)
    _drop(query)


class Dispatcher:
    """Owns one run's job queue and serves it over a Zenoh session (the caller owns the session).

    One batch at a time: evaluate_batch replaces an unfinished batch. `observer` is called on the
    dispatcher's threads (and zenoh's, for config-served): it must be quick and thread-safe.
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
        self._status_fn = status_fn
        self._best_fn = best_fn
        self._history_fn = history_fn
        #: When set (e.g. to the engine's stop event), a waiting result iterator ends early.
        self.stop: threading.Event | None = None
        self._observer = observer
        self.started_at = time.time()

        # Dispatcher-thread state: touched by _loop only.
        self._inbox: queue.Queue[tuple[Any, ...]] = queue.Queue()
        self._batch: _Batch | None = None
        self._previous: frozenset[str] = frozenset()  # ids of the batch before, for "duplicate"
        self._queue: collections.deque[str] = collections.deque()  # may hold stale ids: see _take
        self._n_queued = 0
        self._leases: list[tuple[float, int, str]] = []  # heap of (deadline, seq, job id)
        self._by_worker: dict[str, set[str]] = collections.defaultdict(set)
        self._alive: set[str] = set()
        self._parked: collections.deque[_Parked] = collections.deque()
        self._seq = itertools.count(1)
        self._accept_times: collections.deque[float] = collections.deque()
        self._reissued = 0
        self._accepted = 0
        self._stats = DispatchStats()
        self._closed = threading.Event()
        # Results that arrive before the first batch (a restarted master whose engine is still
        # loading) are held, so the retries of workers that finished before the restart count.
        self._ever_submitted = False
        self._early: collections.deque[tuple[float, zenoh.Query, ResultBatch]] = collections.deque()

        self._config_reply = wire.encode(ConfigReply.of(self.run_id, cfg))
        self._info_reply = wire.encode(
            RunInfo(run_id=self.run_id, config_digest=self.digest, started_at=self.started_at)
        )
        self._service: queue.Queue[tuple[str, zenoh.Query] | None] = queue.Queue()
        self._threads = [
            threading.Thread(target=self._loop, name=f"dispatch-{run_id}", daemon=True),
            threading.Thread(target=self._serve, name=f"dispatch-svc-{run_id}", daemon=True),
        ]
        for t in self._threads:
            t.start()
        self._declared: list[Any] = []
        try:
            self._declare()
        except BaseException:
            self.close()
            raise

    # -- declarations (callbacks only enqueue or send a precomputed reply) ----------------------
    def _declare(self) -> None:
        s, run, inbox, service = self.session, self.run_id, self._inbox, self._service
        # One at a time, so that close() undeclares whatever was declared before a failure: a
        # callback left declared keeps the process from exiting (zenoh.md (g)).
        add = self._declared.append
        add(s.declare_queryable(keys.jobs(run), lambda q: inbox.put(("jobs", q))))
        add(s.declare_queryable(keys.results(run), lambda q: inbox.put(("results", q))))
        add(s.declare_queryable(keys.config(run, self.digest), self._on_config))
        add(s.declare_queryable(keys.run_info(run), self._on_info))
        add(s.declare_queryable(keys.status(run), lambda q: service.put(("status", q))))
        add(s.declare_queryable(keys.best_all(run), lambda q: service.put(("best", q))))
        if self._history_fn is not None:
            add(s.declare_queryable(keys.history(run), lambda q: service.put(("history", q))))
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
        iterator raises JobFailedError when a job failed on workers max_failures times.
        """
        if self._closed.is_set():
            raise RuntimeError("dispatcher is closed")
        entries: dict[str, _Entry] = {}
        for job in jobs:
            if job.run_id != self.run_id or job.config_digest != self.digest:
                raise ValueError(
                    f"job {job.job_id} is for run {job.run_id!r} config {job.config_digest[:12]}; "
                    f"this dispatcher serves {self.run_id!r} config {self.digest[:12]}"
                )
            if job.job_id in entries:
                raise ValueError(f"job id {job.job_id} appears twice in one batch")
            entries[job.job_id] = _Entry(job)
        batch = _Batch(entries, queue.Queue(), len(entries))
        self._inbox.put(("submit", batch))
        return self._results(batch)

    def _results(self, batch: _Batch) -> Iterator[EvalResult]:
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
                yield item
        finally:
            if n < len(batch.entries):
                self._inbox.put(("cancel", batch))

    def stats(self) -> DispatchStats:
        """The latest snapshot of the dispatcher's state."""
        return self._stats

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
        self._service.put(None)
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=10)

    def __enter__(self) -> Dispatcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the dispatcher thread ----------------------------------------------------------------
    def _emit(self, kind: str, job_id: str = "", worker: str = "", detail: str = "") -> None:
        if self._observer is not None:
            try:
                self._observer(DispatchEvent(kind, job_id, worker, detail))
            except Exception:
                log.exception("dispatch observer failed")

    def _loop(self) -> None:
        while True:
            now = time.monotonic()
            wake = min(
                [0.5]
                + ([self._leases[0][0] - now] if self._leases else [])
                + ([min(p.deadline for p in self._parked) - now] if self._parked else [])
                + ([self._early[0][0] - now] if self._early else [])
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
                        if later[0] in ("jobs", "results"):
                            _drop(later[1])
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
                self._snapshot(now)
            except Exception:
                log.exception("dispatcher: error in housekeeping; continuing")

    def _handle(self, ev: tuple[Any, ...]) -> None:
        kind = ev[0]
        if kind == "jobs":
            self._on_job_request(ev[1])
        elif kind == "results":
            self._on_results(ev[1])
        elif kind == "live":
            self._on_liveliness(ev[1], ev[2])
        elif kind == "submit":
            self._submit(ev[1])
        elif kind == "cancel" and self._batch is ev[1]:
            self._retire_batch()
            self._emit("cancelled")

    def _shutdown(self) -> None:
        for p in self._parked:
            self._reply_batch(p.query, p.worker, [])
        self._parked.clear()
        for _, q, _ in self._early:
            _drop(q)  # unanswered: the worker sends again to whichever master comes next
        self._early.clear()
        while True:  # queries still waiting in the inbox: end their gets now
            try:
                ev = self._inbox.get_nowait()
            except queue.Empty:
                break
            if ev[0] in ("jobs", "results"):
                _drop(ev[1])

    # -- batches and leases -------------------------------------------------------------------
    def _retire_batch(self) -> None:
        if self._batch is not None:
            self._previous = frozenset(self._batch.entries)
        self._batch = None
        self._queue.clear()
        self._n_queued = 0
        self._leases.clear()
        self._by_worker.clear()

    def _submit(self, batch: _Batch) -> None:
        self._retire_batch()
        self._batch = batch
        self._queue.extend(batch.entries)
        self._n_queued = len(batch.entries)
        self._emit("submitted", detail=str(len(batch.entries)))
        self._ever_submitted = True
        while self._early:
            _, q, rb = self._early.popleft()
            self._answer_results(q, rb)

    def _requeue(self, e: _Entry, reason: str) -> None:
        if e.state == _LEASED:
            self._by_worker[e.worker].discard(e.job.job_id)
        e.state, e.worker = _QUEUED, ""
        self._queue.appendleft(e.job.job_id)  # re-issued jobs hold up the generation: first out
        self._n_queued += 1
        self._reissued += 1
        self._emit("reissued", e.job.job_id, detail=reason)

    def _take(self, worker: str, capacity: int, now: float) -> list[EvalJob]:
        batch = self._batch
        taken: list[EvalJob] = []
        if batch is None:
            return taken
        n = min(capacity, self.max_batch)
        while self._queue and len(taken) < n:
            e = batch.entries.get(self._queue.popleft())
            if e is None or e.state != _QUEUED:
                continue  # stale: this id was leased or done since it was queued
            e.state, e.worker, e.seq = _LEASED, worker, next(self._seq)
            self._n_queued -= 1
            heapq.heappush(self._leases, (now + self.lease_s, e.seq, e.job.job_id))
            self._by_worker[worker].add(e.job.job_id)
            taken.append(e.job)
            self._emit("leased", e.job.job_id, worker)
        return taken

    def _expire(self, now: float) -> None:
        while self._early and self._early[0][0] <= now:
            _, q, rb = self._early.popleft()
            self._answer_results(q, rb)
        batch = self._batch
        while self._leases and self._leases[0][0] <= now:
            _, seq, job_id = heapq.heappop(self._leases)
            e = batch.entries.get(job_id) if batch else None
            if e is not None and e.state == _LEASED and e.seq == seq:
                log.warning("lease of job %s on worker %s expired; issuing it again", job_id, e.worker)
                self._requeue(e, "lease-expired")
        if any(p.deadline <= now for p in self._parked):
            keep: collections.deque[_Parked] = collections.deque()
            for p in self._parked:
                if p.deadline <= now:
                    self._reply_batch(p.query, p.worker, [])
                else:
                    keep.append(p)
            self._parked = keep

    def _serve_parked(self, now: float) -> None:
        while self._parked and self._n_queued > 0:
            p = self._parked.popleft()
            self._reply_batch(p.query, p.worker, self._take(p.worker, p.capacity, now))

    def _reply_batch(self, query: zenoh.Query, worker: str, jobs: list[EvalJob]) -> None:
        try:
            query.reply(keys.jobs(self.run_id), wire.encode(JobBatch(run_id=self.run_id, jobs=jobs)),
                        encoding=MSGPACK)
        except Exception as err:
            # The worker never got these jobs: put them back rather than wait for the lease.
            log.warning("job reply to %s failed (%s); re-queueing %d jobs", worker, err, len(jobs))
            batch = self._batch
            for job in jobs:
                e = batch.entries.get(job.job_id) if batch else None
                if e is not None and e.state == _LEASED and e.worker == worker:
                    self._requeue(e, "reply-failed")
        finally:
            _drop(query)

    # -- requests from workers ----------------------------------------------------------------
    def _on_job_request(self, query: zenoh.Query) -> None:
        try:
            req = wire.decode(query.payload, JobRequest)
        except WireError as err:
            log.warning("dropped a job request: %s", err)
            self._emit("dropped", detail=f"job request: {err}")
            _reply_err(query, f"bad job request: {err}")
            return
        now = time.monotonic()
        jobs = self._take(req.worker_id, req.capacity, now)
        if jobs or req.wait_s <= 0 or req.capacity == 0:
            self._reply_batch(query, req.worker_id, jobs)
        else:
            self._parked.append(
                _Parked(query, req.worker_id, req.capacity, now + min(req.wait_s, self.max_wait_s))
            )

    def _on_results(self, query: zenoh.Query) -> None:
        try:
            rb = wire.decode(query.payload, ResultBatch)
        except WireError as err:
            log.warning("dropped a result batch: %s", err)
            self._emit("dropped", detail=f"results: {err}")
            _reply_err(query, f"bad result batch: {err}")
            return
        if not self._ever_submitted and self.early_hold_s > 0:
            self._early.append((time.monotonic() + self.early_hold_s, query, rb))
            self._emit("held", worker=rb.worker_id, detail=str(len(rb.results) + len(rb.failures)))
            return
        self._answer_results(query, rb)

    def _answer_results(self, query: zenoh.Query, rb: ResultBatch) -> None:
        acks: dict[str, AckStatus] = {}
        for res in rb.results:
            acks[res.job_id] = self._accept(res, rb.worker_id)
        for fail in rb.failures:
            acks[fail.job_id] = self._failed(fail, rb.worker_id)
        try:
            query.reply(keys.results(self.run_id), wire.encode(ResultAck(run_id=self.run_id, acks=acks)),
                        encoding=MSGPACK)
        except Exception as err:
            log.warning("ack to %s failed: %s", rb.worker_id, err)  # the worker will send again
        finally:
            _drop(query)

    def _lookup(self, run_id: str, job_id: str, worker: str, what: str) -> _Entry | AckStatus:
        if run_id != self.run_id:
            log.warning("dropped %s for unknown run %r (job %s, worker %s)", what, run_id, job_id, worker)
            self._emit("dropped", job_id, worker, "unknown-run")
            return "unknown-run"
        e = self._batch.entries.get(job_id) if self._batch else None
        if e is None:
            if job_id in self._previous:
                self._emit("duplicate", job_id, worker)
                return "duplicate"
            log.warning("dropped %s for unknown job %s (worker %s)", what, job_id, worker)
            self._emit("dropped", job_id, worker, "unknown-job")
            return "unknown-job"
        if e.state == _DONE:
            self._emit("duplicate", job_id, worker)
            return "duplicate"
        return e

    def _settle(self, e: _Entry) -> None:
        """Take a job out of the queue and its lease: it has an outcome."""
        if e.state == _LEASED:
            self._by_worker[e.worker].discard(e.job.job_id)
        elif e.state == _QUEUED:
            self._n_queued -= 1  # its id stays in the deque, stale
        e.state = _DONE

    def _accept(self, res: EvalResult, worker: str) -> AckStatus:
        e = self._lookup(res.run_id, res.job_id, worker, "a result")
        if isinstance(e, str):
            return e
        seeds = tuple(t.seed for t in res.trials)
        if seeds != e.job.trial_seeds:
            log.warning("rejected result of job %s from %s: trial seeds %s, job has %s",
                        res.job_id, worker, seeds, e.job.trial_seeds)
            self._emit("dropped", res.job_id, worker, "rejected")
            return "rejected"
        self._settle(e)
        assert self._batch is not None
        self._batch.remaining -= 1
        self._accepted += 1
        self._accept_times.append(time.monotonic())
        self._batch.out.put(res)
        self._emit("accepted", res.job_id, worker)
        return "accepted"

    def _failed(self, fail: JobFailure, worker: str) -> AckStatus:
        e = self._lookup(fail.run_id, fail.job_id, worker, "a failure")
        if isinstance(e, str):
            return e
        if e.state != _LEASED or e.worker != worker:
            # Only the worker holding a job can fail it: a failure from anyone else (a copy whose
            # lease ran out, or forged bytes naming a guessable job id) must not stop the run.
            log.warning("ignored a failure of job %s from %s, which does not hold it", fail.job_id, worker)
            self._emit("dropped", fail.job_id, worker, "not-holder")
            return "rejected"
        log.warning("job %s failed on worker %s: %s", fail.job_id, worker, fail.error)
        e.errors.append(f"{worker}: {fail.error}")
        if len(e.errors) >= self.max_failures:
            self._settle(e)
            assert self._batch is not None
            self._batch.out.put(JobFailedError(fail.job_id, e.errors))
        else:
            self._requeue(e, "failed")
        return "accepted"

    def _on_liveliness(self, key: str, alive: bool) -> None:
        worker = keys.worker_of(key)
        if worker is None:
            return
        if alive:
            if worker not in self._alive:
                self._alive.add(worker)
                log.info("worker %s joined", worker)
                self._emit("worker-joined", worker=worker)
            return
        self._alive.discard(worker)
        log.info("worker %s left", worker)
        self._emit("worker-left", worker=worker)
        batch = self._batch
        for job_id in sorted(self._by_worker.pop(worker, set())):
            e = batch.entries.get(job_id) if batch else None
            if e is not None and e.state == _LEASED and e.worker == worker:
                log.warning("worker %s left holding job %s; issuing it again", worker, job_id)
                self._requeue(e, "worker-lost")
        keep: collections.deque[_Parked] = collections.deque()
        for p in self._parked:
            if p.worker == worker:
                _drop(p.query)  # its get is gone with it; leasing to it would only wait out the lease
            else:
                keep.append(p)
        self._parked = keep

    def _snapshot(self, now: float) -> None:
        while self._accept_times and self._accept_times[0] < now - self.rate_window_s:
            self._accept_times.popleft()
        span = min(self.rate_window_s, max(1e-3, time.time() - self.started_at))
        b = self._batch
        self._stats = DispatchStats(
            workers=tuple(sorted(self._alive)),
            jobs_total=len(b.entries) if b else 0,
            jobs_done=len(b.entries) - b.remaining if b else 0,
            jobs_queued=self._n_queued,
            jobs_in_flight=sum(len(v) for v in self._by_worker.values()),
            reissued_total=self._reissued,
            accepted_total=self._accepted,
            evals_per_s=len(self._accept_times) / span,
        )

    # -- the service thread: status and best (they call the master's callbacks) ----------------
    def _serve(self) -> None:
        while (item := self._service.get()) is not None:
            kind, q = item
            try:
                if kind == "status":
                    self._answer_status(q)
                elif kind == "history":
                    self._answer_history(q)
                else:
                    self._answer_best(q)
            except Exception as err:
                log.exception("%s query failed", kind)
                _reply_err(q, f"{kind} failed: {err}")
            finally:
                _drop(q)

    def status_report(self) -> StatusReport:
        """The current StatusReport: the engine's callback plus the dispatcher's snapshot."""
        eng = self._status_fn() if self._status_fn else EngineStatus()
        st = self._stats
        return StatusReport(
            **eng.model_dump(exclude={"protocol"}),
            run_id=self.run_id, config_digest=self.digest, workers_alive=len(st.workers),
            workers=st.workers, evals_per_s=st.evals_per_s, jobs_total=st.jobs_total,
            jobs_done=st.jobs_done, jobs_queued=st.jobs_queued, jobs_in_flight=st.jobs_in_flight,
            reissued_total=st.reissued_total, time=time.time(),
        )

    def _answer_status(self, q: zenoh.Query) -> None:
        q.reply(keys.status(self.run_id), self.status_report().model_dump_json(), encoding=JSON)

    def _answer_history(self, q: zenoh.Query) -> None:
        assert self._history_fn is not None  # declared only with one
        text = q.parameters.get("since")
        if text is not None and not text.isdigit():
            _reply_err(q, f"since={text!r} is not a generation number: ask {keys.history(self.run_id)}?since=G")
            return
        report = self._history_fn(int(text) if text is not None else 0)
        q.reply(keys.history(self.run_id), report.model_dump_json(), encoding=JSON)

    def _answer_best(self, q: zenoh.Query) -> None:
        deme = keys.deme_of(str(q.key_expr))
        if deme is None:
            _reply_err(q, f"ask {keys.best(self.run_id, 0)} with a deme number")
            return
        if deme >= self.cfg.evolution.n_demes:
            _reply_err(q, f"run {self.run_id} has demes 0-{self.cfg.evolution.n_demes - 1}, not {deme}")
            return
        best = self._best_fn(deme) if self._best_fn else None
        if best is None:
            _reply_err(q, f"no best genome for deme {deme}")
            return
        q.reply(keys.best(self.run_id, deme), wire.encode(best), encoding=MSGPACK)


class StatusBoard:
    """The engine's latest status, for the status queryable (thread-safe).

    Pass `board.update` as Engine(on_generation=...) and `board.status` as Dispatcher(status_fn=...);
    update reads a GenerationReport's generation, stats (deme, occupancy, threshold, max, mean) and
    invasions; highest_deme is the highest deme ever invaded (the founding deme counts).
    """

    def __init__(self, generation: int = 0, highest_invaded: int | None = None) -> None:
        self._status = EngineStatus(generation=generation, highest_deme=highest_invaded)
        self._highest = highest_invaded
        self._lock = threading.Lock()

    def update(self, report: Any) -> None:
        def finite(x: float | None) -> float | None:
            return x if x is not None and math.isfinite(x) else None  # -inf threshold: none

        demes = tuple(
            DemeStatus(deme=s.deme, occupancy=s.occupancy, threshold=finite(s.threshold), best=finite(s.max),
                       mean=finite(s.mean))
            for s in report.stats
        )
        # The highest deme reached is the highest ever invaded (it may have emptied since).
        invaded = [i.deme for i in getattr(report, "invasions", ())]
        if self._highest is not None:
            invaded.append(self._highest)
        self._highest = max(invaded) if invaded else self._highest
        status = EngineStatus(generation=report.generation + 1, demes=demes, highest_deme=self._highest)
        with self._lock:
            self._status = status

    def set(self, status: EngineStatus) -> None:
        with self._lock:
            self._status = status

    def status(self) -> EngineStatus:
        with self._lock:
            return self._status


# -- clients of the master's queryables (demewalk status / best) --------------------------------
def measure_dispatch_jobs_per_s(
    n_jobs: int = 20_000,
    workers: int = 2,
    batch: int = 64,
    generations: int = 10,
    genome_bytes: int = 10_000,
    timeout_s: float = 180.0,
) -> float:
    """Jobs per second through one master and `workers` worker processes with a no-op evaluator.

    The workers pull `batch` jobs at a time; the jobs are submitted as `generations` batches, and
    the time runs from the first submit to the last result.
    """
    import numpy as np

    from common.zconf import free_port, loopback_endpoint, loopback_master_config

    cfg = RunConfig()
    run_id = "bench-dispatch"
    port = free_port()
    rng = np.random.default_rng(0)
    per_gen = max(1, n_jobs // generations)

    def make_jobs(g: int, n: int) -> list[EvalJob]:
        genome = rng.standard_normal(genome_bytes // 4).astype("<f4").tobytes()
        return [EvalJob(run_id=run_id, job_id=f"{g}:{i}", generation=g, deme=0, genome=genome,
                        trial_seeds=(1, 2, 3, 4, 5), config_digest=cfg.digest()) for i in range(n)]

    warmup = make_jobs(0, 2 * workers * batch)
    gens = [make_jobs(g, per_gen) for g in range(1, generations + 1)]
    joined: queue.Queue[str] = queue.Queue()

    def observe(ev: DispatchEvent) -> None:
        if ev.kind == "worker-joined":
            joined.put(ev.worker)

    root = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, "-m", "worker.service", "--connect", loopback_endpoint(port), "--processes", "1",
           "--factory", "worker.service:noop_factory", "--prefetch", str(batch - 1)]
    with zenoh.open(loopback_master_config(port)) as s, \
            Dispatcher(s, run_id, cfg, lease_s=60.0, observer=observe, max_batch=batch) as d:
        procs = [subprocess.Popen(cmd, cwd=root) for _ in range(workers)]
        try:
            for _ in range(workers):
                joined.get(timeout=timeout_s)
            for _ in d.evaluate_batch(warmup):  # config fetch and first imports out of the timing
                pass
            t0 = time.perf_counter()
            n = 0
            for jobs in gens:
                for _ in d.evaluate_batch(jobs):
                    n += 1
            elapsed = time.perf_counter() - t0
        finally:
            for p in procs:
                p.terminate()
            for p in procs:
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
    return n / elapsed
