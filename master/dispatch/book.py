"""The job book: one run's evaluation jobs, their leases and their outcomes, as plain code.

Everything the dispatcher decides about jobs is decided here, with no network, no thread and no
clock of its own: every time is passed in as `now` (monotonic s), so each rule is tested by
calling methods (tests/test_job_book.py). The rules:

* a batch replaces the one before; its jobs queue in the order given;
* a worker asking for jobs takes at most min(capacity, max_batch) from the front of the queue,
  each leased to it until now + lease_s; what it already holds does not count against it, so a
  worker may hold its next job while it evaluates one (prefetch);
* a job goes back to the queue, at the front (re-issued jobs hold up the generation), when its
  lease runs out, when its worker leaves, when the reply that carried it failed, or when its
  worker reports a failure; after max_failures failures it is given up, and the batch's reader
  gets a JobFailedError instead of a result;
* the first valid result of a job wins, whoever sends it (evaluation is deterministic, so the late
  copy of a worker whose lease ran out is as good as the re-issued one's); every later copy, and
  a result for the batch before, is acked "duplicate" and dropped. A result whose trial seeds are
  not its job's is "rejected", one of another run "unknown-run", one of a job never issued
  "unknown-job"; only the worker holding a job can fail it;
* a failure reported as incompatible (the worker cannot build the run's config: another robot,
  genome layout or version) excludes that worker from the run, with one log line: it is leased no
  more jobs, and once any worker has delivered a result of the run (so the config can be built)
  the job is queued again without counting as a failure; before that it counts, so that a config
  no worker can build still ends the run after max_failures;
* spot checks (spot_fraction > 0): a job chosen by spot.selected (the run and job id alone) is
  evaluated twice, by two different workers, at the same time: it is queued as two copies, side by
  side, and no worker leases both (a worker skips a copy it may not take, which keeps its place
  for the next one). The first valid result, from worker A, is held (the batch's reader does not
  get it yet); a copy of the job still queued then goes to the front, and only a worker other
  than A may lease it. Leases, expiry, failures and leaving workers apply to each copy as to any
  job, and a later copy from A is a "duplicate". The first result from any other worker B is
  compared with A's bit for bit (spot.first_difference): equal, A's result is delivered
  ("spot-check-ok"); different ("spot-check-mismatch", logged with the job, A, B and the field),
  policy "warn" delivers A's result and policy "stop" gives the reader a SpotCheckMismatch
  instead. A check is given up and A's result delivered unchecked ("spot-unchecked") when no
  other worker could take it: none holds a copy and none is alive that has asked for jobs, when
  A's result arrives or, later, when workers leave; or no copy is in flight and none has been
  taken lease_s after it was queued (a hung worker that keeps its token). A single worker's run
  never waits on a check.

The book never changes a job or a result, so the run's outcome does not depend on it. It is not
thread-safe: one thread (the dispatcher's) owns it. What it does is told to `notify` as a
DispatchEvent, on that thread; `notify` must not raise.

One module, though near 600 lines: the rules above are one state machine over the same entries
(queued copies, leases, held results, outcomes); each rule's code changes counters the others
read, and side by side a change to one shows what the others need.
"""

from __future__ import annotations

import collections
import heapq
import itertools
import logging
import queue
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from demewalk.common.messages import EvalJob, EvalResult
from demewalk.common.protocol import AckStatus, JobFailure
from demewalk.master.dispatch.spot import POLICIES, MismatchPolicy, check_fraction, first_difference, selected

log = logging.getLogger(__name__)


class JobFailedError(RuntimeError):
    """A job that failed on workers max_failures times; raised from the evaluate_batch iterator."""

    def __init__(self, job_id: str, errors: Sequence[str]) -> None:
        super().__init__(f"job {job_id} failed {len(errors)} times: " + " | ".join(errors))
        self.job_id = job_id
        self.errors = tuple(errors)


class SpotCheckMismatch(JobFailedError):
    """Two workers returned different results for one job (policy "stop"); raised like JobFailedError.

    first: the worker whose result came first; second: the checking worker; field: where they differ.
    """

    def __init__(self, job_id: str, first: str, second: str, field: str) -> None:
        msg = (f"spot check of job {job_id}: workers {first} and {second} returned different results "
               f"(first difference: {field})")
        RuntimeError.__init__(self, msg)
        self.job_id, self.first, self.second, self.field = job_id, first, second, field
        self.errors = (msg,)


@dataclass(frozen=True, slots=True)
class DispatchEvent:
    """What the dispatcher did, for observers (tests, logs): kind and its subject.

    kinds: leased, reissued (detail: worker-lost, lease-expired, failed, reply-failed,
    incompatible-worker), accepted,
    duplicate, dropped (detail: the reason), held (results before the first batch), worker-joined,
    worker-left, worker-excluded (detail: its error), config-served, submitted, cancelled, parked
    (the dispatcher's: a job request left waiting for work); spot checks: spot-check-queued (worker: the
    first, A), spot-check-ok (worker: the checker B, detail: A), spot-check-mismatch (worker: B,
    detail: "A vs B: field (value vs value)"), spot-unchecked (worker: A, detail: no-other-worker
    or no-taker).
    """

    kind: str
    job_id: str = ""
    worker: str = ""
    detail: str = ""


Notify = Callable[[DispatchEvent], None]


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
    spot_fraction: float = 0.0  # the fraction of jobs spot-checked
    spot_checked: int = 0  # jobs whose two results were compared
    spot_mismatches: int = 0  # of those, the ones that differed
    spot_unchecked: int = 0  # jobs chosen for a check but delivered unchecked (no other worker)
    spot_mismatch_workers: tuple[str, ...] = ()  # every worker on either side of a mismatch


@dataclass(slots=True)
class _Entry:
    job: EvalJob
    needed: int = 1  # results wanted, each from another worker: 2 for a spot-checked job
    queued: int = 0  # copies waiting to be leased
    leases: dict[str, int] = field(default_factory=dict)  # worker -> its lease's number
    done: bool = False
    errors: list[str] = field(default_factory=list)
    held: EvalResult | None = None  # a spot check's first result, waiting for the check's
    first: str = ""  # the worker that sent `held`, which may not take the check
    wait_seq: int = 0  # the number of the held result's wait for a taker


@dataclass(slots=True)
class Batch:
    """One submitted batch: its jobs by id, the outcomes its reader waits on, how many are still open."""

    entries: dict[str, _Entry]
    out: queue.Queue[EvalResult | JobFailedError]
    remaining: int

    @classmethod
    def of(cls, jobs: Sequence[EvalJob], run_id: str, digest: str) -> Batch:
        """A batch of these jobs; ValueError for a job of another run or config, or a job id given twice."""
        entries: dict[str, _Entry] = {}
        for job in jobs:
            if job.run_id != run_id or job.config_digest != digest:
                raise ValueError(
                    f"job {job.job_id} is for run {job.run_id!r} config {job.config_digest[:12]}; "
                    f"this dispatcher serves {run_id!r} config {digest[:12]}"
                )
            if job.job_id in entries:
                raise ValueError(f"job id {job.job_id} appears twice in one batch")
            entries[job.job_id] = _Entry(job)
        return cls(entries, queue.Queue(), len(entries))


class JobBook:
    """One run's queue, leases, re-issues and acknowledgements (the rules: this module's docstring).

    lease_s: how long a worker may hold a job (s); max_batch: the most jobs one request takes;
    max_failures: failures of one job before it is given up; rate_window_s: the window of
    evals_per_s (s); spot_fraction: the fraction of jobs spot-checked, in [0, 1] (0: none);
    on_mismatch: what a spot check's mismatch does ("warn" or "stop"); spot_beside: a check's copy
    goes out with the first (off: only once the first result is in, as before it was beside).
    """

    def __init__(
        self,
        run_id: str,
        lease_s: float,
        *,
        max_batch: int = 256,
        max_failures: int = 3,
        rate_window_s: float = 30.0,
        spot_fraction: float = 0.0,
        on_mismatch: MismatchPolicy = "warn",
        spot_beside: bool = True,
        notify: Notify | None = None,
    ) -> None:
        if lease_s <= 0:
            raise ValueError(f"lease_s={lease_s} must be positive")
        if on_mismatch not in POLICIES:
            raise ValueError(f"on_mismatch={on_mismatch!r} is not one of {', '.join(POLICIES)}")
        self.run_id = run_id
        self.lease_s = float(lease_s)
        self.max_batch = max_batch
        self.max_failures = max_failures
        self.rate_window_s = rate_window_s
        self.spot_fraction = check_fraction(spot_fraction)
        self.on_mismatch = on_mismatch
        self.spot_beside = spot_beside
        self._notify = notify
        self._batch: Batch | None = None
        self._previous: frozenset[str] = frozenset()  # ids of the batch before, for "duplicate"
        # The queue holds job ids, one per queued copy, and may hold more (stale ones, skipped):
        # an entry's `queued` says how many of its copies are really waiting.
        self._queue: collections.deque[str] = collections.deque()
        self._n_queued = 0  # queued copies of open jobs
        self._n_open = 0  # jobs of the batch without an outcome
        self._n_leased = 0  # of those, the ones with a copy in flight
        self._leases: list[tuple[float, int, str, str]] = []  # heap of (deadline, seq, job id, worker)
        self._by_worker: dict[str, set[str]] = collections.defaultdict(set)
        # Open jobs with a queued copy that some worker may not take (it holds a copy, or sent the
        # held result): the few that availability must look at. Held: open jobs with a held result.
        self._restricted: set[str] = set()
        self._held: set[str] = set()
        self._check_waits: list[tuple[float, int, str]] = []  # heap of (deadline, seq, job id)
        self._alive: set[str] = set()
        self._seq = itertools.count(1)
        self._accept_times: collections.deque[float] = collections.deque()
        self._reissued = 0
        self._accepted = 0
        self._ever_submitted = False
        self._askers: set[str] = set()  # workers that asked this book for jobs
        self._excluded: dict[str, str] = {}  # workers that cannot evaluate this run: their error
        self._clock = float("-inf")  # the latest `now` given: times a wait begun by a leaving worker
        self._spot_checked = 0
        self._spot_mismatches = 0
        self._spot_unchecked = 0
        self._mismatch_workers: set[str] = set()

    def _emit(self, kind: str, job_id: str = "", worker: str = "", detail: str = "") -> None:
        if self._notify is not None:
            self._notify(DispatchEvent(kind, job_id, worker, detail))

    def _tick(self, now: float) -> None:
        self._clock = max(self._clock, now)

    # -- what there is --------------------------------------------------------------------------
    @property
    def batch(self) -> Batch | None:
        """The current batch, if any."""
        return self._batch

    @property
    def ever_submitted(self) -> bool:
        """Whether any batch was ever submitted (results before the first are held by the dispatcher)."""
        return self._ever_submitted

    @property
    def n_queued(self) -> int:
        """Copies of the current batch's jobs waiting to be leased (a spot-checked job has two)."""
        return self._n_queued

    def available_to(self, worker: str) -> bool:
        """Whether a request from `worker` now would get a job (copies it may not take do not count)."""
        if worker in self._excluded or self._n_queued == 0 or self._batch is None:
            return False
        entries = self._batch.entries
        barred = sum(entries[j].queued for j in self._restricted if self._barred(entries[j], worker))
        return self._n_queued > barred

    def excluded(self, worker: str) -> str | None:
        """Why `worker` gets no jobs of this run (it reported it cannot evaluate them), or None."""
        return self._excluded.get(worker)

    def next_expiry(self) -> float | None:
        """When the soonest lease (or wait of a held result for its check) may run out (monotonic s;
        it may since have ended), None with none."""
        soonest = [h[0][0] for h in (self._leases, self._check_waits) if h]
        return min(soonest) if soonest else None

    def stats(self, now: float, elapsed_s: float) -> DispatchStats:
        """A snapshot at `now`; elapsed_s: how long the dispatcher has run (s), for the rate's span."""
        while self._accept_times and self._accept_times[0] < now - self.rate_window_s:
            self._accept_times.popleft()
        span = min(self.rate_window_s, max(1e-3, elapsed_s))
        b = self._batch
        return DispatchStats(
            workers=tuple(sorted(self._alive)),
            jobs_total=len(b.entries) if b else 0,
            jobs_done=len(b.entries) - b.remaining if b else 0,
            jobs_queued=self._n_open - self._n_leased,
            jobs_in_flight=self._n_leased,
            reissued_total=self._reissued,
            accepted_total=self._accepted,
            evals_per_s=len(self._accept_times) / span,
            spot_fraction=self.spot_fraction,
            spot_checked=self._spot_checked,
            spot_mismatches=self._spot_mismatches,
            spot_unchecked=self._spot_unchecked,
            spot_mismatch_workers=tuple(sorted(self._mismatch_workers)),
        )

    # -- batches ------------------------------------------------------------------------------
    def submit(self, batch: Batch) -> None:
        """Make `batch` the current one, its jobs queued in order (a spot-checked job's two copies side
        by side); the batch before is retired."""
        self._retire()
        self._batch = batch
        for job_id, e in batch.entries.items():
            e.needed = 2 if self.spot_beside and selected(self.run_id, job_id, self.spot_fraction) else 1
            e.queued = e.needed
            self._queue.extend([job_id] * e.needed)
            self._n_queued += e.needed
        self._n_open = len(batch.entries)
        self._emit("submitted", detail=str(len(batch.entries)))
        self._ever_submitted = True

    def cancel(self, batch: Batch) -> bool:
        """Retire `batch` if it is still the current one (its reader stopped waiting); True if it was."""
        if self._batch is not batch:
            return False
        self._retire()
        self._emit("cancelled")
        return True

    def _retire(self) -> None:
        if self._batch is not None:
            self._previous = frozenset(self._batch.entries)
        self._batch = None
        self._queue.clear()
        self._n_queued = self._n_open = self._n_leased = 0
        self._leases.clear()
        self._by_worker.clear()
        self._restricted.clear()
        self._held.clear()
        self._check_waits.clear()

    # -- copies -------------------------------------------------------------------------------
    @staticmethod
    def _barred(e: _Entry, worker: str) -> bool:
        """Whether `worker` may not lease a copy of e: it holds one, or sent e's held result."""
        return worker in e.leases or worker == e.first

    def _mark(self, e: _Entry) -> None:
        """Keep e's place in `_restricted` true after a change to its copies."""
        job_id = e.job.job_id
        if not e.done and e.queued > 0 and (e.leases or e.first):
            self._restricted.add(job_id)
        else:
            self._restricted.discard(job_id)

    def _want(self, e: _Entry, front: bool) -> None:
        """Queue as many copies of open entry e as it still needs (results wanted, less the held one
        and the copies in flight); with `front`, its queued copies go to the front."""
        want = max(0, e.needed - (e.held is not None) - len(e.leases))
        if front:  # every queued copy moves up; its old places in the deque go stale
            self._queue.extendleft([e.job.job_id] * want)
        elif want > e.queued:
            self._queue.extend([e.job.job_id] * (want - e.queued))
        self._n_queued += want - e.queued
        e.queued = want
        self._mark(e)
        if e.held is not None and e.queued > 0 and not e.leases:
            # The check waits for a taker, for lease_s at most (a hung worker may keep its token).
            e.wait_seq = next(self._seq)
            heapq.heappush(self._check_waits, (self._clock + self.lease_s, e.wait_seq, e.job.job_id))

    def _drop_lease(self, e: _Entry, worker: str) -> None:
        if e.leases.pop(worker, None) is not None:
            self._by_worker[worker].discard(e.job.job_id)
            if not e.leases:
                self._n_leased -= 1

    # -- leases -------------------------------------------------------------------------------
    def take(self, worker: str, capacity: int, now: float) -> list[EvalJob]:
        """Lease up to min(capacity, max_batch) queued jobs to `worker` until now + lease_s, front first;
        a copy it may not take (of a job it holds, or the check of its own result) keeps its place."""
        self._tick(now)
        self._askers.add(worker)
        batch = self._batch
        taken: list[EvalJob] = []
        if batch is None or worker in self._excluded:
            return taken
        n = min(capacity, self.max_batch)
        kept: dict[str, None] = {}  # ids of copies it may not take, in their order
        while self._queue and len(taken) < n:
            job_id = self._queue.popleft()
            e = batch.entries.get(job_id)
            if e is None or e.done or e.queued == 0:
                continue  # stale: leased or done since it was queued
            if self._barred(e, worker):
                kept[job_id] = None
                continue
            taken.append(self._lease(e, worker, now))
        for job_id in reversed(kept):
            e = batch.entries[job_id]
            self._queue.extendleft([job_id] * e.queued)
        return taken

    def _lease(self, e: _Entry, worker: str, now: float) -> EvalJob:
        seq = next(self._seq)
        if not e.leases:
            self._n_leased += 1
        e.leases[worker] = seq
        e.queued -= 1
        self._n_queued -= 1
        self._mark(e)
        heapq.heappush(self._leases, (now + self.lease_s, seq, e.job.job_id, worker))
        self._by_worker[worker].add(e.job.job_id)
        self._emit("leased", e.job.job_id, worker)
        return e.job

    def put_back(self, worker: str, jobs: Sequence[EvalJob]) -> None:
        """Queue again the jobs leased to `worker` by a reply that never reached it."""
        for job in jobs:
            e = self._batch.entries.get(job.job_id) if self._batch else None
            if e is not None and not e.done and worker in e.leases:
                self._requeue(e, worker, "reply-failed")

    def expire(self, now: float) -> None:
        """Issue again every copy whose lease has run out by `now`; give up the checks nobody took."""
        self._tick(now)
        batch = self._batch
        while self._leases and self._leases[0][0] <= now:
            _, seq, job_id, worker = heapq.heappop(self._leases)
            e = batch.entries.get(job_id) if batch else None
            if e is not None and not e.done and e.leases.get(worker) == seq:
                log.warning("lease of job %s on worker %s expired; issuing it again", job_id, worker)
                self._requeue(e, worker, "lease-expired")
        while self._check_waits and self._check_waits[0][0] <= now:
            _, seq, job_id = heapq.heappop(self._check_waits)
            e = batch.entries.get(job_id) if batch else None
            if e is not None and not e.done and e.held is not None and not e.leases and e.wait_seq == seq:
                self._unchecked(e, "no-taker")

    def _requeue(self, e: _Entry, worker: str, reason: str) -> None:
        """Issue again the copy of open entry e leased to `worker` (first out: re-issued jobs hold up
        the generation), unless it was a check that no other worker could take now."""
        self._reissued += 1
        self._emit("reissued", e.job.job_id, detail=reason)
        self._drop_lease(e, worker)
        if e.held is not None and not e.leases and not self._has_checker(e.first):
            self._unchecked(e, "no-other-worker")
            return
        self._want(e, front=True)

    # -- workers ------------------------------------------------------------------------------
    def worker_joined(self, worker: str) -> None:
        """A worker's token appeared."""
        if worker not in self._alive:
            self._alive.add(worker)
            log.info("worker %s joined", worker)
            self._emit("worker-joined", worker=worker)

    def worker_left(self, worker: str) -> None:
        """A worker's token went: every copy it holds is issued again; checks left without a taker are given up."""
        self._alive.discard(worker)
        log.info("worker %s left", worker)
        self._emit("worker-left", worker=worker)
        batch = self._batch
        for job_id in sorted(self._by_worker.get(worker, set())):
            e = batch.entries.get(job_id) if batch else None
            if e is not None and not e.done and worker in e.leases:
                log.warning("worker %s left holding job %s; issuing it again", worker, job_id)
                self._requeue(e, worker, "worker-lost")
        self._by_worker.pop(worker, None)
        if batch is not None:
            for job_id in sorted(self._held):
                e = batch.entries[job_id]
                if not e.done and not e.leases and not self._has_checker(e.first):
                    self._unchecked(e, "no-other-worker")

    # -- outcomes -----------------------------------------------------------------------------
    def accept(self, res: EvalResult, worker: str, now: float) -> AckStatus:
        """A result from `worker` at `now`: "accepted" if it is the job's first (given to the batch's
        reader, or held for a spot check) or a spot check's (compared with the first)."""
        self._tick(now)
        e = self._lookup(res.run_id, res.job_id, worker, "a result")
        if isinstance(e, str):
            return e
        seeds = tuple(t.seed for t in res.trials)
        if seeds != e.job.trial_seeds:
            log.warning("rejected result of job %s from %s: trial seeds %s, job has %s",
                        res.job_id, worker, seeds, e.job.trial_seeds)
            self._emit("dropped", res.job_id, worker, "rejected")
            return "rejected"
        if e.held is not None and worker == e.first:
            self._emit("duplicate", res.job_id, worker)  # the first worker's copy again
            return "duplicate"
        self._drop_lease(e, worker)
        if e.held is not None:
            self._compare(e, res, worker)
        elif e.needed > 1 or (not self.spot_beside and selected(self.run_id, res.job_id, self.spot_fraction)):
            e.needed = 2
            self._hold(e, res, worker)
        else:
            self._deliver(e, res, worker)
        return "accepted"

    def _deliver(self, e: _Entry, res: EvalResult, worker: str) -> None:
        """Give `res` to the batch's reader: the job is done."""
        self._settle(e)
        assert self._batch is not None
        self._batch.remaining -= 1
        self._accepted += 1
        self._accept_times.append(self._clock)
        self._batch.out.put(res)
        self._emit("accepted", res.job_id, worker)

    # -- spot checks --------------------------------------------------------------------------
    def _has_checker(self, first: str) -> bool:
        """Whether a worker other than `first` is alive and has asked for jobs (so could take a check)."""
        return any(w != first and w in self._askers and w not in self._excluded for w in self._alive)

    def _hold(self, e: _Entry, res: EvalResult, worker: str) -> None:
        """The first result of a job chosen for a spot check: held until another worker's copy comes."""
        if not e.leases and not self._has_checker(worker):
            self._spot_unchecked += 1
            self._emit("spot-unchecked", res.job_id, worker, "no-other-worker")
            self._deliver(e, res, worker)
            return
        e.held, e.first = res, worker
        self._held.add(e.job.job_id)
        self._emit("spot-check-queued", res.job_id, worker)
        self._want(e, front=True)  # a copy not yet taken is now what the generation waits on

    def _unchecked(self, e: _Entry, reason: str) -> None:
        """Give up the check of e: its held result is delivered as it is."""
        assert e.held is not None
        log.info("spot check of job %s given up (%s); its result from %s is used unchecked",
                 e.job.job_id, reason, e.first)
        self._spot_unchecked += 1
        self._emit("spot-unchecked", e.job.job_id, e.first, reason)
        self._deliver(e, e.held, e.first)

    def _compare(self, e: _Entry, res: EvalResult, worker: str) -> None:
        """The check's result from `worker` against the held one: deliver, warn or stop."""
        held, first = e.held, e.first
        assert held is not None
        self._spot_checked += 1
        diff = first_difference(held, res)
        if diff is None:
            self._emit("spot-check-ok", res.job_id, worker, first)
            self._deliver(e, held, first)
            return
        self._spot_mismatches += 1
        self._mismatch_workers.update((first, worker))
        log.warning("spot check mismatch: job %s from workers %s and %s differs in %s; policy %s",
                    res.job_id, first, worker, diff, self.on_mismatch)
        self._emit("spot-check-mismatch", res.job_id, worker, f"{first} vs {worker}: {diff}")
        if self.on_mismatch == "warn":
            self._deliver(e, held, first)
            return
        self._settle(e)
        assert self._batch is not None
        self._batch.out.put(SpotCheckMismatch(res.job_id, first, worker, diff.path))

    def fail(self, fail: JobFailure, worker: str) -> AckStatus:
        """A failure report from `worker`: its copy is issued again, or the job given up after max_failures."""
        e = self._lookup(fail.run_id, fail.job_id, worker, "a failure")
        if isinstance(e, str):
            return e
        if worker not in e.leases:
            # Only a worker holding a copy can fail it: a failure from anyone else (a copy whose
            # lease ran out, or forged bytes naming a guessable job id) must not stop the run.
            log.warning("ignored a failure of job %s from %s, which does not hold it", fail.job_id, worker)
            self._emit("dropped", fail.job_id, worker, "not-holder")
            return "rejected"
        said = False  # the worker's exclusion line already says why this job failed
        if fail.incompatible:
            said = worker in self._excluded
            if not said:
                self._excluded[worker] = fail.error
                log.warning("worker %s cannot evaluate run %s and gets none of its jobs: %s", worker, self.run_id,
                            fail.error)
                self._emit("worker-excluded", fail.job_id, worker, fail.error[:200])
                said = True
            if self._accepted > 0:  # others build this config: the job is not at fault
                self._requeue(e, worker, "incompatible-worker")
                return "accepted"
        if said:
            log.info("job %s failed on worker %s, which cannot evaluate this run", fail.job_id, worker)
        else:
            log.warning("job %s failed on worker %s: %s", fail.job_id, worker, fail.error)
        e.errors.append(f"{worker}: {fail.error}")
        if len(e.errors) >= self.max_failures:
            self._settle(e)
            assert self._batch is not None
            self._batch.out.put(JobFailedError(fail.job_id, e.errors))
        else:
            self._requeue(e, worker, "failed")
        return "accepted"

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
        if e.done:
            self._emit("duplicate", job_id, worker)
            return "duplicate"
        return e

    def _settle(self, e: _Entry) -> None:
        """Take a job out of the queue and its leases: it has an outcome."""
        for worker in list(e.leases):
            self._drop_lease(e, worker)
        self._n_queued -= e.queued  # its ids stay in the deque, stale
        e.queued = 0
        e.done = True
        self._n_open -= 1
        self._restricted.discard(e.job.job_id)
        self._held.discard(e.job.job_id)
