"""The network's side of shared pre-walks: the book of prewalks.py served on the dispatcher's thread.

Two queryables per run (common/keys.py): `prewalks` answers a PrewalkRequest with a PrewalkReply
(the snapshots held, the seeds claimed for the asker, those another worker is computing), and may
hold a request that has only pending seeds until one of them is offered, freed or its wait ends;
`prewalks/offer` answers an offered PrewalkSnapshot with a PrewalkAck. Bad bytes, another config or
another robot get one error reply or a "rejected" ack and a log line; they never reach the book's
snapshots, so a job evaluated after them is done right (the worker computes what it is not given).
"""

from __future__ import annotations

import collections
import logging
from collections.abc import Iterable
from dataclasses import dataclass

import zenoh

from demewalk.common import keys, wire
from demewalk.common.protocol import PrewalkAck, PrewalkReply, PrewalkRequest, PrewalkSnapshot
from demewalk.common.wire import MSGPACK, WireError
from demewalk.master.dispatch.prewalks import Answer, PrewalkBook, PrewalkStats
from demewalk.master.dispatch.replies import drop, reply_err

log = logging.getLogger(__name__)


@dataclass(slots=True)
class _Waiting:
    query: zenoh.Query
    worker: str
    seeds: tuple[int, ...]
    deadline: float


class PrewalkService:
    """One run's shared pre-walks over Zenoh; every method runs on the dispatcher's thread."""

    def __init__(self, run_id: str, config_digest: str, robot_sha256: str, *, claim_s: float,
                 max_wait_s: float) -> None:
        self.run_id = run_id
        self.config_digest = config_digest
        self.book = PrewalkBook(config_digest, robot_sha256, claim_s=claim_s)
        self.max_wait_s = max_wait_s
        self._waiting: collections.deque[_Waiting] = collections.deque()

    @property
    def stats(self) -> PrewalkStats:
        return self.book.stats

    # -- the engine's side ------------------------------------------------------------------------
    def submit(self, seeds: set[int]) -> None:
        """A new batch with these trial seeds."""
        self.book.expect(seeds)

    def foresee(self, seeds: tuple[int, ...]) -> None:
        """Seeds the next generation will probably need."""
        self.book.expect(seeds, foreseen=True)

    def hint(self, worker: str, now: float) -> tuple[int, ...]:
        """A foreseen seed for an idle worker to compute, claimed for it (empty when none is left)."""
        return self.book.hint(worker, 1, now)

    def for_jobs(self, worker: str, seeds: Iterable[int]) -> tuple[PrewalkSnapshot, ...]:
        """The snapshots to send with jobs of these seeds leased to `worker` (PrewalkBook.for_jobs)."""
        return self.book.for_jobs(worker, seeds)

    # -- queries ----------------------------------------------------------------------------------
    def on_request(self, query: zenoh.Query, now: float) -> None:
        try:
            req = wire.decode(query.payload, PrewalkRequest)
        except WireError as err:
            log.warning("dropped a pre-walk request: %s", err)
            reply_err(query, f"bad pre-walk request: {err}")
            return
        if req.config_digest != self.config_digest:
            reply_err(query, f"pre-walks of config {req.config_digest[:12]} are not served here: "
                             f"run {self.run_id} has config {self.config_digest[:12]}")
            return
        ans = self.book.ask(req.worker_id, req.seeds, now)
        if ans.pending and not ans.ready and not ans.compute and req.wait_s > 0:
            self._waiting.append(_Waiting(query, req.worker_id, ans.pending,
                                          now + min(req.wait_s, self.max_wait_s)))
            return
        self._reply(query, ans)

    def on_offer(self, query: zenoh.Query, now: float) -> None:
        try:
            snap = wire.decode(query.payload, PrewalkSnapshot)
        except WireError as err:
            log.warning("dropped a pre-walk offer: %s", err)
            reply_err(query, f"bad pre-walk offer: {err}")
            return
        status, reason = self.book.offer(snap.worker_id or "?", snap)
        try:
            ack = PrewalkAck(run_id=self.run_id, seed=snap.seed, status=status, reason=reason[:1000])
            query.reply(keys.prewalk_offer(self.run_id), wire.encode(ack), encoding=MSGPACK)
        except Exception as err:
            log.debug("pre-walk ack failed: %s", err)
        finally:
            drop(query)
        if status == "stored":
            self._serve_waiting(now, freed={snap.seed})

    def _reply(self, query: zenoh.Query, ans: Answer) -> None:
        try:
            reply = PrewalkReply(run_id=self.run_id, ready=ans.ready, compute=ans.compute, pending=ans.pending)
            query.reply(keys.prewalks(self.run_id), wire.encode(reply), encoding=MSGPACK)
        except Exception as err:
            log.debug("pre-walk reply failed: %s", err)  # the worker computes what it was not sent
        finally:
            drop(query)

    # -- housekeeping -----------------------------------------------------------------------------
    def worker_left(self, worker: str, now: float) -> None:
        freed = set(self.book.worker_left(worker))
        keep: collections.deque[_Waiting] = collections.deque()
        for w in self._waiting:
            if w.worker == worker:
                drop(w.query)
            else:
                keep.append(w)
        self._waiting = keep
        if freed:
            self._serve_waiting(now, freed)

    def housekeeping(self, now: float) -> None:
        """Answer the held requests whose wait is over, or whose seeds were freed by claims run out."""
        freed = set(self.book.expire(now))
        if self._waiting:
            self._serve_waiting(now, freed)

    def _serve_waiting(self, now: float, freed: set[int]) -> None:
        """Answer every held request with a seed in `freed` (offered, or its claim ended), or past its wait."""
        keep: collections.deque[_Waiting] = collections.deque()
        for w in self._waiting:
            if w.deadline <= now or freed.intersection(w.seeds):
                self._reply(w.query, self.book.ask(w.worker, w.seeds, now))
            else:
                keep.append(w)
        self._waiting = keep

    def next_wake(self) -> float | None:
        """When housekeeping next has something to do (monotonic s), None with nothing."""
        times = [w.deadline for w in self._waiting]
        d = self.book.next_deadline()
        if d is not None:
            times.append(d)
        return min(times, default=None)

    def shutdown(self) -> None:
        for w in self._waiting:
            drop(w.query)  # the worker computes its pre-walks itself
        self._waiting.clear()
