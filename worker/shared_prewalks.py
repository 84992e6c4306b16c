"""A worker's end of shared pre-walks: ask the run's master for snapshots, offer the ones computed here.

The master's side and the rules are in master/dispatch/prewalks.py. This end never makes an
evaluation depend on the master: whatever is not answered, not valid or not sent in time, the
TrialRunner computes itself, with the same bits. A master that serves no pre-walks (an older one,
or one started with sharing off) answers nothing; the worker then stops asking it for a minute.
Snapshots that came with the jobs (worker/job_loop.py) are stocked here and answer a request
without a query; they are checked against their digest when installed, like any other.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import zenoh

from demewalk.common import keys, wire
from demewalk.common.protocol import PrewalkAck, PrewalkReply, PrewalkRequest, PrewalkSnapshot
from demewalk.common.wire import WireError

log = logging.getLogger(__name__)

#: Beyond the wait asked for, how long (s) a request's get waits for the reply to travel.
REPLY_MARGIN_S = 3.0
#: After a request that nobody answered, how long (s) the worker computes its pre-walks alone.
SILENT_BACKOFF_S = 60.0
#: Offers whose acks are not yet read, at most (older ones are let go unread).
MAX_OPEN_OFFERS = 64
#: Snapshots that came with jobs kept at most, waiting for their jobs (older ones are let go).
MAX_STOCK = 256
#: How long (s) a job waits, in all, for pre-walks that other workers are computing before it
#: computes them itself.
SHARED_WAIT_S = 20.0


class PrewalkShare(Protocol):
    """Where an evaluator gets the pre-walks other workers computed, and offers its own (SharedPrewalks)."""

    def ask(self, config_digest: str, seeds: Sequence[int], wait_s: float = 0.0) -> PrewalkReply | None: ...

    def offer(self, snap: PrewalkSnapshot) -> None: ...


def gather(share: PrewalkShare, config_digest: str, seeds: Sequence[int], *, have: Callable[[int], bool],
           install: Callable[[PrewalkSnapshot], bool], make: Callable[[int], PrewalkSnapshot],
           wait_s: float = SHARED_WAIT_S) -> None:
    """Get the pre-walks of these seeds before their trials: install what the share holds, make
    (compute) and offer the one it claims for this worker, and wait for those others compute, until
    every seed is had or wait_s (s) has passed. Whatever is still missing then (no answer, a refused
    snapshot, the time up) the evaluator computes itself when its trial comes."""
    want = [s for s in dict.fromkeys(seeds) if not have(s)]
    deadline = time.monotonic() + wait_s
    wait = 0.0
    while want:
        reply = share.ask(config_digest, want, wait)
        if reply is None:
            return
        for snap in reply.ready:
            if snap.seed in want:
                install(snap)
        for seed in reply.compute:
            if seed in want:
                share.offer(make(seed))
        want = [s for s in reply.pending if s in want and not have(s)]
        wait = min(wait_s, deadline - time.monotonic())
        if wait <= 0:
            return


class SharedPrewalks:
    """Asks run `run_id`'s master for pre-walk snapshots and offers it those computed here."""

    def __init__(self, session: zenoh.Session, run_id: str, worker_id: str,
                 stop: threading.Event | None = None) -> None:
        self.session = session
        self.run_id = run_id
        self.worker_id = worker_id
        self.stop = stop
        self._silent_until = 0.0
        self._offers: list[Any] = []
        self._stock: collections.OrderedDict[int, PrewalkSnapshot] = collections.OrderedDict()
        #: Counts, for tests and benchmarks.
        self.asked = 0
        self.received = 0
        self.offered = 0
        self.refused = 0

    def stock(self, snap: PrewalkSnapshot) -> None:
        """Keep a snapshot that came with a job, to answer the request its job makes."""
        self._stock[snap.seed] = snap
        self._stock.move_to_end(snap.seed)
        while len(self._stock) > MAX_STOCK:
            self._stock.popitem(last=False)

    def ask(self, config_digest: str, seeds: Sequence[int], wait_s: float = 0.0) -> PrewalkReply | None:
        """The answer for these seeds: the stocked snapshots, and for the rest the master's (held up
        to wait_s s when all are pending); None when nothing is stocked and no master answered, the
        answer was an error, or sharing is paused."""
        stocked = tuple(snap for s in dict.fromkeys(seeds)
                        if (snap := self._stock.pop(s, None)) is not None and snap.config_digest == config_digest)
        self.received += len(stocked)
        rest = tuple(s for s in seeds if s not in {snap.seed for snap in stocked})
        if not rest:
            return PrewalkReply(run_id=self.run_id, ready=stocked)
        out = self._ask(config_digest, rest, wait_s)
        if not stocked:
            return out
        if out is None:
            return PrewalkReply(run_id=self.run_id, ready=stocked)
        return out.model_copy(update={"ready": stocked + out.ready})

    def _ask(self, config_digest: str, seeds: Sequence[int], wait_s: float) -> PrewalkReply | None:
        self._read_acks()
        if time.monotonic() < self._silent_until or (self.stop is not None and self.stop.is_set()):
            return None
        req = PrewalkRequest(worker_id=self.worker_id, config_digest=config_digest, seeds=tuple(seeds),
                             wait_s=wait_s)
        self.asked += 1
        answered = False
        out: PrewalkReply | None = None
        for r in self.session.get(keys.prewalks(self.run_id), payload=wire.encode(req),
                                  timeout=wait_s + REPLY_MARGIN_S):
            if r.ok is None:
                text = r.err.payload.to_bytes().decode(errors="replace")
                answered = answered or text != "Timeout"
                log.warning("pre-walk request to run %s: %s", self.run_id, text)
                continue
            answered = True
            try:
                out = wire.decode(r.ok.payload, PrewalkReply)
            except WireError as err:
                log.warning("ignored a pre-walk reply from run %s: %s", self.run_id, err)
        if not answered:
            self._silent_until = time.monotonic() + SILENT_BACKOFF_S
        if out is not None:
            self.received += len(out.ready)
        return out

    def offer(self, snap: PrewalkSnapshot) -> None:
        """Send a snapshot computed here to the master; its ack is read later, without waiting."""
        if time.monotonic() < self._silent_until:
            return
        self._read_acks()
        if len(self._offers) >= MAX_OPEN_OFFERS:
            self._offers.pop(0)
        self._offers.append(self.session.get(keys.prewalk_offer(self.run_id), payload=wire.encode(snap),
                                             timeout=REPLY_MARGIN_S))
        self.offered += 1

    def _read_acks(self) -> None:
        keep = []
        for handler in self._offers:
            done = False
            while True:
                try:
                    r = handler.try_recv()
                except zenoh.ZError:  # closed: every reply is in
                    done = True
                    break
                if r is None:
                    break
                self._note_ack(r)
            if not done:
                keep.append(handler)
        self._offers = keep

    def _note_ack(self, r: zenoh.Reply) -> None:
        if r.ok is None:
            text = r.err.payload.to_bytes().decode(errors="replace")
            if text != "Timeout":
                self.refused += 1
                log.warning("run %s refused a pre-walk: %s", self.run_id, text)
            return
        try:
            ack = wire.decode(r.ok.payload, PrewalkAck)
        except WireError as err:
            log.warning("ignored a pre-walk ack from run %s: %s", self.run_id, err)
            return
        if ack.status == "rejected":
            self.refused += 1
            log.warning("run %s refused the pre-walk of seed %s: %s", self.run_id, ack.seed, ack.reason)

    def close(self) -> None:
        """Read the acks that are in; let the rest go."""
        self._read_acks()
        self._offers.clear()
