"""Following live masters over Zenoh: what the dashboard knows of every run on the network.

One thread polls, every poll_s: the run announcements (`demewalk/runs/*`), then each known run's
status; when a run's generation has moved on, its history from the first generation it lacks
(so a dashboard started late gets the whole curve); every `animate_every` generations, the best
genome of the highest deme with a score, which a renderer process turns into a GIF. A run whose
master stops answering is kept, marked disconnected, and picked up again when it answers. A
master of another protocol version is listed as such and not followed.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import multiprocessing as mp
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgpack
import zenoh

from demewalk.common import keys, wire
from demewalk.common.messages import PROTOCOL_VERSION
from demewalk.common.protocol import (
    BestGenome,
    ConfigReply,
    GenerationStats,
    HistoryReport,
    InvasionStats,
    RunInfo,
    StatusReport,
)
from demewalk.common.wire import WireError

log = logging.getLogger(__name__)

#: Seconds between two polls of the network.
DEFAULT_POLL_S = 1.0
#: A new animation every this many generations (or when the highest deme with a score changes).
DEFAULT_ANIMATE_EVERY = 5
#: A run not looked at on the page for this long (s) gets no new animation.
VIEW_TIMEOUT_S = 30.0

Renderer = Callable[..., bytes]


@dataclass
class RunState:
    """What is known of one run; changed by the follower thread only, under the follower's lock."""

    run_id: str
    protocol: int = PROTOCOL_VERSION
    config_digest: str = ""
    status: StatusReport | None = None
    connected: bool = False
    error: str = ""
    seen_at: float = 0.0  # unix time (s) of the last status answered
    history: list[GenerationStats] = field(default_factory=list)
    invasions: dict[int, InvasionStats] = field(default_factory=dict)
    viewed_at: float = 0.0  # monotonic time (s) the page last asked for this run
    animation: bytes | None = None
    animation_label: str = ""
    animation_version: int = 0
    animation_error: str = ""
    animated_generation: int = -1
    animated_deme: int = -1

    @property
    def compatible(self) -> bool:
        return self.protocol == PROTOCOL_VERSION

    def _identity(self) -> dict[str, Any]:
        """Which run, and whether the page can follow it: the fields both views start with."""
        return {"run_id": self.run_id, "protocol": self.protocol, "compatible": self.compatible,
                "connected": self.connected}

    def public(self, since: int = 0) -> dict[str, Any]:
        """The run as the page reads it: JSON-ready, history from generation `since` on."""
        st = self.status
        return {
            **self._identity(),
            "error": self.error,
            "seen_at": self.seen_at,
            "status": None if st is None else st.model_dump(mode="json", exclude={"workers"}),
            "evaluations": self.evaluations(),
            "history_len": len(self.history),
            "history": [g.model_dump(mode="json", exclude={"protocol"}) for g in self.history[since:]],
            "invasions": [i.model_dump(mode="json", exclude={"protocol"}) for i in
                          sorted(self.invasions.values(), key=lambda i: i.deme)],
            "animation": None if self.animation is None else
            {"version": self.animation_version, "label": self.animation_label},
            "animation_error": self.animation_error,
        }

    def summary(self) -> dict[str, Any]:
        """The run's line in the side-by-side view: JSON-ready figures and its first invasions."""
        st = self.status
        return {
            **self._identity(),
            "generation": None if st is None else st.generation,
            "evaluations": self.evaluations(),
            "evals_per_s": None if st is None else st.evals_per_s,
            "workers_alive": None if st is None else st.workers_alive,
            "climb": [{"deme": i.deme, "generation": i.generation, "evaluations": i.evaluations}
                      for i in sorted(self.invasions.values(), key=lambda i: (i.evaluations, i.deme))],
        }

    def evaluations(self) -> int:
        """Evaluations done so far: those of the completed generations and of the current batch."""
        done = self.history[-1].evaluations if self.history else 0
        return done + (self.status.jobs_done if self.status is not None else 0)


class Follower:
    """Polls the masters reachable through `session` in a thread of its own (the caller owns the session)."""

    def __init__(self, session: zenoh.Session, *, poll_s: float = DEFAULT_POLL_S,
                 animate_every: int = DEFAULT_ANIMATE_EVERY, renderer: Renderer | None = None,
                 query_timeout_s: float = 2.0) -> None:
        self.session = session
        self.poll_s = poll_s
        self.animate_every = max(1, animate_every)
        self.query_timeout_s = query_timeout_s
        self._renderer = renderer
        self._runs: dict[str, RunState] = {}
        self._configs: dict[str, str] = {}  # digest -> canonical config JSON
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._polled = threading.Condition(self._lock)
        self._polls = 0
        self._pool: cf.ProcessPoolExecutor | None = None
        self._render: tuple[str, int, int, str, cf.Future[bytes]] | None = None  # run, gen, deme, label, job
        self._thread = threading.Thread(target=self._loop, name="dashboard-follower", daemon=True)

    # -- the server's side ---------------------------------------------------------------------
    def start(self) -> Follower:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=10)
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)  # a walk being drawn ends in seconds
            self._pool = None

    def wait_polls(self, n: int = 1, timeout_s: float = 30.0) -> bool:
        """Block until n more polls have finished; False on timeout."""
        with self._polled:
            target = self._polls + n
            return self._polled.wait_for(lambda: self._polls >= target, timeout=timeout_s)

    def runs(self) -> list[dict[str, Any]]:
        """Every run seen, by id: id, protocol, whether followed and connected, its generation."""
        with self._lock:
            return [{"run_id": r.run_id, "protocol": r.protocol, "compatible": r.compatible,
                     "connected": r.connected, "generation": r.status.generation if r.status else None}
                    for r in sorted(self._runs.values(), key=lambda r: r.run_id)]

    def overview(self) -> list[dict[str, Any]]:
        """Every run seen, side by side: its figures now and its climb (each deme's first invasion, with
        the run's evaluations before it), by id. Reading it does not count as viewing a run."""
        with self._lock:
            return [r.summary() for r in sorted(self._runs.values(), key=lambda r: r.run_id)]

    def run(self, run_id: str, since: int = 0) -> dict[str, Any] | None:
        """The run's public state (history from `since` on), or None if it was never seen."""
        with self._lock:
            r = self._runs.get(run_id)
            if r is None:
                return None
            r.viewed_at = time.monotonic()
            return r.public(since)

    def animation(self, run_id: str) -> bytes | None:
        with self._lock:
            r = self._runs.get(run_id)
            return None if r is None else r.animation

    # -- the follower thread ------------------------------------------------------------------
    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self._poll()
            except Exception:
                log.exception("dashboard poll failed; trying again")
            with self._polled:
                self._polls += 1
                self._polled.notify_all()
            self._stop.wait(self.poll_s)  # the polling period, not synchronisation

    def _get(self, selector: str) -> list[zenoh.Reply]:
        return list(self.session.get(selector, timeout=self.query_timeout_s))

    def _poll(self) -> None:
        announced = self._discover()
        with self._lock:
            for run_id, protocol, digest in announced:
                r = self._runs.setdefault(run_id, RunState(run_id))
                r.protocol, r.config_digest = protocol, digest or r.config_digest
            followed = [r.run_id for r in self._runs.values() if r.compatible]
        for run_id in followed:
            self._follow(run_id)
        self._animate()

    def _discover(self) -> list[tuple[str, int, str]]:
        """(run id, protocol version, config digest) of every announced run."""
        found: list[tuple[str, int, str]] = []
        for reply in self._get(keys.runs_all()):
            if reply.ok is None:
                continue
            run_id = keys.run_of(str(reply.ok.key_expr))
            raw = bytes(reply.ok.payload.to_bytes())
            try:
                found.append((run_id or "?", PROTOCOL_VERSION, wire.decode(raw, RunInfo).config_digest))
            except wire.VersionError:
                found.append((run_id or "?", _protocol_of(raw), ""))
            except WireError as err:
                log.warning("ignored a run announcement on %s: %s", reply.ok.key_expr, err)
        return found

    def _follow(self, run_id: str) -> None:
        try:
            status = self._status(run_id)
        except _Unanswered as err:
            with self._lock:
                r = self._runs[run_id]
                r.connected, r.error = False, str(err)
            return
        with self._lock:
            r = self._runs[run_id]
            if status.protocol != PROTOCOL_VERSION:
                r.protocol, r.connected = status.protocol, False
                return
            if status.generation < len(r.history) or (r.config_digest and status.config_digest != r.config_digest
                                                       and r.status is not None):
                r.history.clear()  # another run under the same name: start its curve afresh
                r.invasions.clear()
            r.status, r.connected, r.error, r.seen_at = status, True, "", status.time
            r.config_digest = status.config_digest
            have = len(r.history)
        while have < status.generation:
            try:
                rep = _history_of(self._get(f"{keys.history(run_id)}?since={have}"), run_id)
            except _Unanswered as err:
                log.info("history of %s: %s", run_id, err)
                return
            with self._lock:
                r = self._runs[run_id]
                if len(r.history) != have:
                    return
                r.history.extend(g for g in rep.generations if g.generation >= have)
                for inv in rep.invasions:
                    r.invasions.setdefault(inv.deme, inv)
                have = len(r.history)
            if not rep.generations:
                return  # the generation is counted but not yet committed: next poll

    def _status(self, run_id: str) -> StatusReport:
        replies = self._get(keys.status(run_id))
        for reply in replies:
            if reply.ok is None:
                continue
            raw = bytes(reply.ok.payload.to_bytes())
            try:
                return StatusReport.model_validate_json(raw)
            except ValueError as err:
                protocol = _json_protocol(raw)
                if protocol is not None and protocol != PROTOCOL_VERSION:
                    return StatusReport.model_construct(protocol=protocol)
                raise _Unanswered(f"the master's status could not be read: {err}") from None
        errors = [r.err.payload.to_bytes().decode(errors="replace") for r in replies if r.err is not None]
        raise _Unanswered("; ".join(errors) or "no master answered")

    # -- the animation ------------------------------------------------------------------------
    def _animate(self) -> None:
        if self._renderer is None:
            return
        if self._render is not None:
            run_id, gen, deme, label, fut = self._render
            if not fut.done():
                return
            self._render = None
            with self._lock:
                r = self._runs[run_id]
                try:
                    r.animation = fut.result()
                    r.animation_label, r.animation_error = label, ""
                    r.animation_version += 1
                except Exception as err:
                    log.warning("animation of %s deme %d failed: %s", run_id, deme, err)
                    r.animation_error = f"the animation of deme {deme} failed: {err}"
        now = time.monotonic()
        with self._lock:
            wanted = [(r.run_id, r.status.generation, _top_deme(r.status), r.config_digest)
                      for r in self._runs.values()
                      if r.connected and r.status is not None and now - r.viewed_at < VIEW_TIMEOUT_S
                      and _top_deme(r.status) is not None
                      and (r.animated_deme != _top_deme(r.status)
                           or r.status.generation >= r.animated_generation + self.animate_every)]
        for run_id, gen, deme, digest in wanted:
            assert deme is not None
            try:
                best = wire.decode(_one(self._get(keys.best(run_id, deme))), BestGenome)
                cfg_json = self._config(run_id, digest)
            except (_Unanswered, WireError, ValueError) as err:
                log.info("no animation of %s deme %d yet: %s", run_id, deme, err)
                continue
            with self._lock:
                r = self._runs[run_id]
                r.animated_generation, r.animated_deme = gen, deme
            label = f"run {run_id}: deme {deme}, generation {best.generation}, score {best.score:.2f}"
            seed = best.trial_seeds[0] if best.trial_seeds else 0
            fut = self._executor().submit(self._renderer, cfg_json, best.genome, deme, seed, label)
            self._render = (run_id, gen, deme, label, fut)
            return  # one at a time

    def _executor(self) -> cf.ProcessPoolExecutor:
        if self._pool is None:
            # A fresh interpreter: PyBullet and numba stay out of the web server's process.
            self._pool = cf.ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=_ignore_sigint)
        return self._pool

    def _config(self, run_id: str, digest: str) -> str:
        if digest not in self._configs:
            reply = wire.decode(_one(self._get(keys.config(run_id, digest))), ConfigReply)
            reply.config()  # checks the text against its digest
            self._configs[digest] = reply.config_json
        return self._configs[digest]


def _ignore_sigint() -> None:
    # A Ctrl-C in the terminal reaches the renderer too; the dashboard ends it, without a traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class _Unanswered(RuntimeError):
    """A query that got no usable reply."""


def _one(replies: list[zenoh.Reply]) -> bytes:
    for reply in replies:
        if reply.ok is not None:
            return bytes(reply.ok.payload.to_bytes())
    errors = [r.err.payload.to_bytes().decode(errors="replace") for r in replies if r.err is not None]
    raise _Unanswered("; ".join(errors) or "no master answered")


def _history_of(replies: list[zenoh.Reply], run_id: str) -> HistoryReport:
    raw = _one(replies)
    try:
        return HistoryReport.model_validate_json(raw)
    except ValueError as err:
        raise _Unanswered(f"the history of run {run_id} could not be read: {err}") from None


def _top_deme(status: StatusReport) -> int | None:
    """The highest deme that has a best score now."""
    scored = [d.deme for d in status.demes if d.best is not None and d.occupancy > 0]
    return max(scored) if scored else None


def _protocol_of(raw: bytes) -> int:
    try:
        obj = msgpack.unpackb(raw, raw=False)
        return int(obj.get("protocol", -1)) if isinstance(obj, dict) else -1
    except Exception:  # any malformed announcement counts as a foreign one
        return -1


def _json_protocol(raw: bytes) -> int | None:
    import json

    try:
        obj = json.loads(raw)
    except ValueError:
        return None
    value = obj.get("protocol") if isinstance(obj, dict) else None
    return value if isinstance(value, int) else None
