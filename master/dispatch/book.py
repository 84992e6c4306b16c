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
  evaluated twice. Its first valid result, from worker A, is held (the batch's reader does not
  get it yet) and the job is queued again, at the front, as a check that only a worker other than
  A may lease; if another worker already holds a lease of it (A's copy came late), that lease is
  the check. Leases, expiry, failures and leaving workers apply to a check as to any job, and a
  later copy from A is a "duplicate". The first result from any other worker B is compared with
  A's bit for bit (spot.first_difference): equal, A's result is delivered ("spot-check-ok");
  different ("spot-check-mismatch", logged with the job, A, B and the field), policy "warn"
  delivers A's result and policy "stop" gives the reader a SpotCheckMismatch instead. A check is
  given up and A's result delivered unchecked ("spot-unchecked") when no other worker could take
  it: none is alive that has asked for jobs, when it would be queued or, later, when workers
  leave; or none has taken it lease_s after it was queued (a hung worker that keeps its token).
  A single worker's run never waits on a check.

The book never changes a job or a result, so the run's outcome does not depend on it. It is not
thread-safe: one thread (the dispatcher's) owns it. What it does is told to `notify` as a
DispatchEvent, on that thread; `notify` must not raise.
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


_QUEUED, _LEASED, _DONE = "queued", "leased", "done"


@dataclass(slots=True)
class _Entry:
    job: EvalJob
    state: str = _QUEUED
    worker: str = ""
    seq: int = 0  # lease number: a stale heap entry has an older one
    errors: list[str] = field(default_factory=list)
    held: EvalResult | None = None  # a spot check's first result, waiting for the check's
    first: str = ""  # the worker that sent `held`, which may not take the check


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
    on_mismatch: what a spot check's mismatch does ("warn" or "stop").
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
        self._notify = notify
        self._batch: Batch | None = None
        self._previous: frozenset[str] = frozenset()  # ids of the batch before, for "duplicate"
        self._queue: collections.deque[str] = collections.deque()  # may hold stale ids: see take
        self._n_queued = 0
        self._leases: list[tuple[float, int, str]] = []  # heap of (deadline, seq, job id)
        self._by_worker: dict[str, set[str]] = collections.defaultdict(set)
        self._alive: set[str] = set()
        self._seq = itertools.count(1)
        self._accept_times: collections.deque[float] = collections.deque()
        self._reissued = 0
        self._accepted = 0
        self._ever_submitted = False
        # Spot checks. A queued check waits in _checks (not _queue: its first worker may not take
        # it), counted in _n_queued and, by its first worker, in _checks_of; _check_waits holds
        # when each queued check is given up untaken, as (deadline, seq, job id).
        self._checks: collections.deque[str] = collections.deque()  # may hold stale ids, like _queue
        self._checks_of: collections.Counter[str] = collections.Counter()
        self._check_waits: list[tuple[float, int, str]] = []
        self._askers: set[str] = set()  # workers that asked this book for jobs
        self._excluded: dict[str, str] = {}  # workers that cannot evaluate this run: their error
        self._clock = float("-inf")  # the latest `now` given: times a check re-queued by a leaving worker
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
        """Jobs of the current batch waiting to be leased (spot checks included)."""
        return self._n_queued

    def available_to(self, worker: str) -> bool:
        """Whether a request from `worker` now would get a job (queued checks of its own results do not count)."""
        return worker not in self._excluded and self._n_queued - self._checks_of[worker] > 0

    def excluded(self, worker: str) -> str | None:
        """Why `worker` gets no jobs of this run (it reported it cannot evaluate them), or None."""
        return self._excluded.get(worker)

    def next_expiry(self) -> float | None:
        """When the soonest lease (or wait of a queued check) may run out (monotonic s; it may since
        have ended), None with none."""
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
            jobs_queued=self._n_queued,
            jobs_in_flight=sum(len(v) for v in self._by_worker.values()),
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
        """Make `batch` the current one, its jobs queued in order; the batch before is retired."""
        self._retire()
        self._batch = batch
        self._queue.extend(batch.entries)
        self._n_queued = len(batch.entries)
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
        self._n_queued = 0
        self._leases.clear()
        self._by_worker.clear()
        self._checks.clear()
        self._checks_of.clear()
        self._check_waits.clear()

    # -- leases -------------------------------------------------------------------------------
    def take(self, worker: str, capacity: int, now: float) -> list[EvalJob]:
        """Lease up to min(capacity, max_batch) queued jobs to `worker` until now + lease_s, front first
        (spot checks first, except those of its own results)."""
        self._tick(now)
        self._askers.add(worker)
        batch = self._batch
        taken: list[EvalJob] = []
        if batch is None or worker in self._excluded:
            return taken
        n = min(capacity, self.max_batch)
        if self._checks and n > 0:
            kept: list[str] = []  # checks of this worker's own results, left in their order
            while self._checks and len(taken) < n:
                job_id = self._checks.popleft()
                e = batch.entries.get(job_id)
                if e is None or e.state != _QUEUED or e.held is None:
                    continue  # stale
                if e.first == worker:
                    kept.append(job_id)
                    continue
                self._checks_of[e.first] -= 1
                taken.append(self._lease(e, worker, now))
            self._checks.extendleft(reversed(kept))
        while self._queue and len(taken) < n:
            e = batch.entries.get(self._queue.popleft())
            if e is None or e.state != _QUEUED or e.held is not None:
                continue  # stale: this id was leased or done since it was queued, or is a check now
            taken.append(self._lease(e, worker, now))
        return taken

    def _lease(self, e: _Entry, worker: str, now: float) -> EvalJob:
        e.state, e.worker, e.seq = _LEASED, worker, next(self._seq)
        self._n_queued -= 1
        heapq.heappush(self._leases, (now + self.lease_s, e.seq, e.job.job_id))
        self._by_worker[worker].add(e.job.job_id)
        self._emit("leased", e.job.job_id, worker)
        return e.job

    def put_back(self, worker: str, jobs: Sequence[EvalJob]) -> None:
        """Queue again the jobs leased to `worker` by a reply that never reached it."""
        for job in jobs:
            e = self._batch.entries.get(job.job_id) if self._batch else None
            if e is not None and e.state == _LEASED and e.worker == worker:
                self._requeue(e, "reply-failed")

    def expire(self, now: float) -> None:
        """Issue again every job whose lease has run out by `now`; give up the checks nobody took."""
        self._tick(now)
        batch = self._batch
        while self._leases and self._leases[0][0] <= now:
            _, seq, job_id = heapq.heappop(self._leases)
            e = batch.entries.get(job_id) if batch else None
            if e is not None and e.state == _LEASED and e.seq == seq:
                log.warning("lease of job %s on worker %s expired; issuing it again", job_id, e.worker)
                self._requeue(e, "lease-expired")
        while self._check_waits and self._check_waits[0][0] <= now:
            _, seq, job_id = heapq.heappop(self._check_waits)
            e = batch.entries.get(job_id) if batch else None
            if e is not None and e.state == _QUEUED and e.held is not None and e.seq == seq:
                self._unchecked(e, "no-taker")

    def _requeue(self, e: _Entry, reason: str) -> None:
        """Issue a leased job again (a check as a check, unless no other worker could take it)."""
        self._reissued += 1
        self._emit("reissued", e.job.job_id, detail=reason)
        if e.held is not None and not self._has_checker(e.first):
            self._unchecked(e, "no-other-worker")
            return
        self._by_worker[e.worker].discard(e.job.job_id)
        e.state, e.worker = _QUEUED, ""
        self._n_queued += 1
        if e.held is not None:
            self._queue_check(e)
        else:
            self._queue.appendleft(e.job.job_id)  # re-issued jobs hold up the generation: first out

    # -- workers ------------------------------------------------------------------------------
    def worker_joined(self, worker: str) -> None:
        """A worker's token appeared."""
        if worker not in self._alive:
            self._alive.add(worker)
            log.info("worker %s joined", worker)
            self._emit("worker-joined", worker=worker)

    def worker_left(self, worker: str) -> None:
        """A worker's token went: every job it holds is issued again; checks left without a taker are given up."""
        self._alive.discard(worker)
        log.info("worker %s left", worker)
        self._emit("worker-left", worker=worker)
        batch = self._batch
        for job_id in sorted(self._by_worker.pop(worker, set())):
            e = batch.entries.get(job_id) if batch else None
            if e is not None and e.state == _LEASED and e.worker == worker:
                log.warning("worker %s left holding job %s; issuing it again", worker, job_id)
                self._requeue(e, "worker-lost")
        if batch is not None and self._checks:
            for job_id in dict.fromkeys(self._checks):
                e = batch.entries.get(job_id)
                if e is not None and e.state == _QUEUED and e.held is not None and not self._has_checker(e.first):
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
        if e.held is not None:
            if worker == e.first:
                self._emit("duplicate", res.job_id, worker)  # the first worker's copy again
                return "duplicate"
            self._compare(e, res, worker)
        elif selected(self.run_id, res.job_id, self.spot_fraction):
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
        """The first result of a job chosen for a spot check: held, and the job queued as a check."""
        if not self._has_checker(worker):
            self._spot_unchecked += 1
            self._emit("spot-unchecked", res.job_id, worker, "no-other-worker")
            self._deliver(e, res, worker)
            return
        e.held, e.first = res, worker
        self._emit("spot-check-queued", res.job_id, worker)
        if e.state == _LEASED and e.worker != worker:
            return  # another worker holds a lease of it (this copy came late): its result is the check
        if e.state == _LEASED:
            self._by_worker[worker].discard(e.job.job_id)
            e.state, e.worker = _QUEUED, ""
            self._n_queued += 1
        # else queued (issued again, waiting): its id in _queue is now stale, it waits as a check
        self._queue_check(e)

    def _queue_check(self, e: _Entry) -> None:
        """A queued entry with a held result: at the front of the checks, given up if untaken by lease_s."""
        e.seq = next(self._seq)
        self._checks.appendleft(e.job.job_id)
        self._checks_of[e.first] += 1
        heapq.heappush(self._check_waits, (self._clock + self.lease_s, e.seq, e.job.job_id))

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
        """A failure report from `worker`: the job is issued again, or given up after max_failures."""
        e = self._lookup(fail.run_id, fail.job_id, worker, "a failure")
        if isinstance(e, str):
            return e
        if e.state != _LEASED or e.worker != worker:
            # Only the worker holding a job can fail it: a failure from anyone else (a copy whose
            # lease ran out, or forged bytes naming a guessable job id) must not stop the run.
            log.warning("ignored a failure of job %s from %s, which does not hold it", fail.job_id, worker)
            self._emit("dropped", fail.job_id, worker, "not-holder")
            return "rejected"
        if fail.incompatible:
            if worker not in self._excluded:
                self._excluded[worker] = fail.error
                log.warning("worker %s cannot evaluate run %s and gets none of its jobs: %s", worker, self.run_id,
                            fail.error)
                self._emit("worker-excluded", fail.job_id, worker, fail.error[:200])
            if self._accepted > 0:  # others build this config: the job is not at fault
                self._requeue(e, "incompatible-worker")
                return "accepted"
        log.warning("job %s failed on worker %s: %s", fail.job_id, worker, fail.error)
        e.errors.append(f"{worker}: {fail.error}")
        if len(e.errors) >= self.max_failures:
            self._settle(e)
            assert self._batch is not None
            self._batch.out.put(JobFailedError(fail.job_id, e.errors))
        else:
            self._requeue(e, "failed")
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
            if e.held is not None:
                self._checks_of[e.first] -= 1
        e.state = _DONE
