"""Shared pre-walks: the master's book of the snapshots its workers computed, as plain code.

A trial's phase before the walk (the crane, balancing, the push and its recovery) depends on the
run's config and the trial seed alone, not on the genome. Under common random numbers every
individual of a deme in a generation meets the same five seeds, so without sharing every process
that evaluates a job of that deme simulates the same five pre-walks again. The book lets each be
simulated once per run: the first worker that needs a seed is told to compute it (a claim), offers
the snapshot back, and every other worker is served those bytes. The rules:

* a seed is expected when it is a trial seed of the current batch or of the conditions the engine
  foresees for the next generation (`expect`); a snapshot offered for any other seed, for another
  config or robot, or whose bytes do not match its digest is refused, and nothing it carried is
  kept or served;
* asked for seeds, the book answers with the snapshots it holds (ready), claims one seed that
  nobody holds or claims for the asker until now + claim_s (compute), and calls the rest pending
  (another worker's claim, or left for the next request); a claim ends when its snapshot arrives,
  when its worker leaves, or when claim_s passes, and the seed can then be claimed again;
* a worker that has no job may be handed the foreseen seeds nobody holds or claims (`hint`): the
  next generation's pre-walks, done in this generation's idle tail;
* with the jobs it leases, a worker may be sent the snapshots held for their seeds (`for_jobs`),
  leaving out those the book has reason to think it has: served or claimed for it, or offered by
  it, in this run's expected seeds (a worker that dropped one asks for it like any other);
* the snapshots of seeds no longer expected are forgotten when a new batch comes, and at most
  `capacity` are kept in any case.

Workers stay stateless: one that gets no answer, or a snapshot that fails its digest, computes the
pre-walk itself, with the same bits (the pre-walk is deterministic, tests hold shared and local runs
equal). The book never changes a snapshot, so a run's history does not depend on it. Times are
passed in as `now` (monotonic s); one thread (the dispatcher's) owns the book.
"""

from __future__ import annotations

import collections
import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from demewalk.common.protocol import PrewalkSnapshot, PrewalkStatus

log = logging.getLogger(__name__)

#: How long (s) a worker may hold a claim before another may compute the seed: a pre-walk takes
#: about 0.3 s on one core, several times that on a loaded one.
DEFAULT_CLAIM_S = 10.0
#: Snapshots kept at most (about 11 kB each on the wire).
DEFAULT_CAPACITY = 2048


@dataclass(frozen=True, slots=True)
class Answer:
    """The book's answer to one request, seed by seed."""

    ready: tuple[PrewalkSnapshot, ...] = ()
    compute: tuple[int, ...] = ()
    pending: tuple[int, ...] = ()


@dataclass(slots=True)
class _Claim:
    worker: str
    deadline: float


@dataclass
class PrewalkStats:
    """Counts since the book was made (for the status and the benchmarks)."""

    stored: int = 0
    known: int = 0
    rejected: int = 0
    late: int = 0  # sound snapshots of a batch that has passed: dropped, no fault of the worker
    served: int = 0  # snapshots sent to a worker
    claimed: int = 0  # claims made (seeds a worker was told to compute)
    hinted: int = 0  # of those, seeds handed to an idle worker ahead of their generation
    bytes_in: int = 0
    bytes_out: int = 0
    by_reason: collections.Counter[str] = field(default_factory=collections.Counter)


class PrewalkBook:
    """One run's shared pre-walk snapshots, claims and expected seeds (the rules: the module's docstring)."""

    def __init__(self, config_digest: str, robot_sha256: str, *, claim_s: float = DEFAULT_CLAIM_S,
                 capacity: int = DEFAULT_CAPACITY) -> None:
        if claim_s <= 0:
            raise ValueError(f"claim_s={claim_s} must be positive")
        self.config_digest = config_digest
        self.robot_sha256 = robot_sha256
        self.claim_s = float(claim_s)
        self.capacity = capacity
        self._ready: collections.OrderedDict[int, PrewalkSnapshot] = collections.OrderedDict()
        self._claims: dict[int, _Claim] = {}
        self._current: set[int] = set()  # seeds of the current batch
        self._past: set[int] = set()  # seeds of the batch before, whose snapshots may still come in
        # Seeds foreseen for a generation that turned out not to need them (its demes came out other
        # than foreseen): an idle worker hinted one may still offer it, and is no more at fault.
        self._unneeded: set[int] = set()
        self._foreseen: dict[int, None] = {}  # seeds of the next generation, in the engine's order
        #: worker -> expected seeds it was sent, claimed or offered (it need not be sent them again)
        self._had: dict[str, set[int]] = {}
        self.stats = PrewalkStats()

    # -- what is expected -----------------------------------------------------------------------
    def expect(self, seeds: Iterable[int], *, foreseen: bool = False) -> None:
        """A new batch's seeds, or with foreseen those the next generation will probably need; each
        replaces the set of its kind given before. Snapshots and claims of seeds in neither set are
        forgotten when a batch comes (the two calls may come in either order)."""
        if foreseen:
            ahead = dict.fromkeys(int(s) for s in seeds)
            self._unneeded |= self._foreseen.keys() - ahead.keys()
            self._foreseen = ahead
            return
        new = {int(s) for s in seeds}
        self._past = (self._current | self._foreseen.keys() | self._unneeded) - new
        self._current, self._unneeded = new, set()
        for s in [s for s in self._ready if not self.expected(s)]:
            del self._ready[s]
        for s in [s for s in self._claims if not self.expected(s)]:
            del self._claims[s]
        keep = self._current | self._foreseen.keys()
        self._had = {w: had & keep for w, had in self._had.items()}

    def expected(self, seed: int) -> bool:
        """Whether a snapshot of this seed would be kept."""
        return seed in self._current or seed in self._foreseen

    def has(self, seed: int) -> bool:
        """Whether the book holds this seed's snapshot."""
        return seed in self._ready

    # -- requests -------------------------------------------------------------------------------
    def ask(self, worker: str, seeds: Sequence[int], now: float) -> Answer:
        """What `worker` gets for these seeds now: the snapshots held, one seed claimed for it to
        compute (the first nobody holds or claims), and the rest as pending (claimed by others, or
        left for whoever asks next). One claim at a time spreads a deme's five pre-walks over the
        workers that need them at once, instead of one worker computing all five while the others
        wait. A seed that is not expected is claimed too (its offer will be refused): the book never
        makes a worker wait on a pre-walk nobody else will compute."""
        self.expire(now)
        ready: list[PrewalkSnapshot] = []
        compute: list[int] = []
        pending: list[int] = []
        for seed in dict.fromkeys(int(s) for s in seeds):
            snap = self._ready.get(seed)
            if snap is not None:
                ready.append(self._serve(worker, snap))
                continue
            claim = self._claims.get(seed)
            mine = claim is not None and claim.worker == worker
            if mine or (claim is None and not compute):
                if claim is None and self.expected(seed):
                    self._claims[seed] = _Claim(worker, now + self.claim_s)
                    self.stats.claimed += 1
                    self._note_had(worker, seed)
                compute.append(seed)
            else:
                pending.append(seed)
        return Answer(tuple(ready), tuple(compute), tuple(pending))

    def for_jobs(self, worker: str, seeds: Iterable[int]) -> tuple[PrewalkSnapshot, ...]:
        """The snapshots held of these seeds (of jobs leased to `worker`) that it was not sent,
        claimed or offered before: sent with the jobs, they spare it a request. Claims nothing."""
        had = self._had.get(worker, set())
        out = []
        for seed in dict.fromkeys(int(s) for s in seeds):
            snap = self._ready.get(seed)
            if snap is not None and seed not in had:
                out.append(self._serve(worker, snap))
        return tuple(out)

    def _serve(self, worker: str, snap: PrewalkSnapshot) -> PrewalkSnapshot:
        self._ready.move_to_end(snap.seed)
        self.stats.served += 1
        self.stats.bytes_out += len(snap.bullet_z) + len(snap.extra)
        self._note_had(worker, snap.seed)
        return snap

    def _note_had(self, worker: str, seed: int) -> None:
        if self.expected(seed):
            self._had.setdefault(worker, set()).add(seed)

    def hint(self, worker: str, n: int, now: float) -> tuple[int, ...]:
        """Up to n foreseen seeds that nobody holds or claims, now claimed for `worker` (an idle one)."""
        self.expire(now)
        out: list[int] = []
        for seed in self._foreseen:
            if len(out) >= n:
                break
            if seed in self._ready or seed in self._claims:
                continue
            self._claims[seed] = _Claim(worker, now + self.claim_s)
            self.stats.claimed += 1
            self.stats.hinted += 1
            self._note_had(worker, seed)
            out.append(seed)
        return tuple(out)

    def offer(self, worker: str, snap: PrewalkSnapshot) -> tuple[PrewalkStatus, str]:
        """A snapshot from `worker`: (status, reason). Stored when it is an expected seed's, of this
        config and robot, and its bytes match its digest; refused otherwise, with the reason."""
        reason = ""
        try:
            snap.check(self.config_digest, self.robot_sha256)
        except ValueError as err:
            reason = str(err)
        if not reason and not self.expected(snap.seed):
            if snap.seed in self._past:
                # A worker finished a pre-walk of the batch before after that batch ended (a lease
                # or a check the other copy settled), or one foreseen for a generation that did not
                # need it: expected in a busy cluster, so not a warning.
                self.stats.late += 1
                log.debug("dropped a late pre-walk of seed %d from worker %s", snap.seed, worker)
                return "late", f"seed {snap.seed} is of a batch that has ended"
            reason = (f"seed {snap.seed} is not a trial seed of this run's current generation, "
                      "nor of the next one foreseen")
        if reason:
            self.stats.rejected += 1
            self.stats.by_reason[reason.split(":")[0][:40]] += 1
            log.warning("refused a pre-walk from worker %s: %s", worker, reason)
            return "rejected", reason
        claim = self._claims.get(snap.seed)
        if claim is not None:
            del self._claims[snap.seed]
        self._note_had(worker, snap.seed)
        if snap.seed in self._ready:
            self.stats.known += 1
            return "known", ""
        self._ready[snap.seed] = snap
        while len(self._ready) > self.capacity:
            self._ready.popitem(last=False)
        self.stats.stored += 1
        self.stats.bytes_in += len(snap.bullet_z) + len(snap.extra)
        return "stored", ""

    # -- claims that end without a snapshot ------------------------------------------------------
    def expire(self, now: float) -> tuple[int, ...]:
        """End the claims whose time has passed; the seeds freed."""
        gone = tuple(s for s, c in self._claims.items() if c.deadline <= now)
        for s in gone:
            log.info("claim of pre-walk %s by worker %s ran out", s, self._claims[s].worker)
            del self._claims[s]
        return gone

    def worker_left(self, worker: str) -> tuple[int, ...]:
        """End every claim of a worker that left; the seeds freed."""
        self._had.pop(worker, None)
        gone = tuple(s for s, c in self._claims.items() if c.worker == worker)
        for s in gone:
            del self._claims[s]
        return gone

    def next_deadline(self) -> float | None:
        """When the soonest claim runs out (monotonic s), None with none."""
        return min((c.deadline for c in self._claims.values()), default=None)

    def claimed_by(self, seed: int) -> str | None:
        """The worker holding this seed's claim, if any."""
        c = self._claims.get(seed)
        return c.worker if c is not None else None
