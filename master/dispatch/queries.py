"""A run's read-only queryables: status, best/<deme> and history, answered on a thread of their own.

They call the master's callbacks (which read the engine's board or the store), so they are kept
apart from the job traffic: a slow history page never holds up a lease. Each query is answered or
given an error reply, and always dropped, so that its get ends. The replies' forms are in the
package's docstring.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from demewalk.common import keys, wire
from demewalk.common.config import RunConfig
from demewalk.common.protocol import BestGenome, EngineStatus, HistoryReport, StatusReport
from demewalk.common.wire import MSGPACK
from demewalk.master.dispatch.book import DispatchStats
from demewalk.master.dispatch.replies import drop, reply_err

log = logging.getLogger(__name__)

JSON = "application/json"

#: The selector parameters each of these queryables reads, by its key after the run's root; the
#: others read none (and, like any queryable here, ignore what they do not read). A bad value of a
#: parameter read gets one error reply that names it.
PARAMETERS: dict[str, dict[str, str]] = {"history": {"since": "a generation number"}}
#: The largest generation number a parameter may name: the store's integers are SQLite's (int64).
MAX_GENERATION = 2**63 - 1

StatusFn = Callable[[], EngineStatus]
BestFn = Callable[[int], BestGenome | None]
HistoryFn = Callable[[int], HistoryReport]


class RunQueries:
    """Serves one run's status, best and history; `stats` gives the dispatcher's latest snapshot."""

    def __init__(
        self,
        run_id: str,
        cfg: RunConfig,
        stats: Callable[[], DispatchStats],
        *,
        status_fn: StatusFn | None = None,
        best_fn: BestFn | None = None,
        history_fn: HistoryFn | None = None,
    ) -> None:
        self.run_id = run_id
        self.cfg = cfg
        self.digest = cfg.digest()
        self._stats = stats
        self._status_fn = status_fn
        self._best_fn = best_fn
        self._history_fn = history_fn
        self._service: queue.Queue[tuple[str, zenoh.Query] | None] = queue.Queue()
        self.thread = threading.Thread(target=self._serve, name=f"dispatch-svc-{run_id}", daemon=True)
        self.thread.start()

    def declare(self, session: zenoh.Session, add: Callable[[Any], None]) -> None:
        """Declare the queryables on `session`, each handed to `add` (its owner undeclares them)."""
        run, service = self.run_id, self._service
        add(session.declare_queryable(keys.status(run), lambda q: service.put(("status", q))))
        add(session.declare_queryable(keys.best_all(run), lambda q: service.put(("best", q))))
        if self._history_fn is not None:
            add(session.declare_queryable(keys.history(run), lambda q: service.put(("history", q))))

    def stop(self) -> None:
        """Let the thread end once the queries already queued are answered."""
        self._service.put(None)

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
                reply_err(q, f"{kind} failed: {err}")
            finally:
                drop(q)

    def status_report(self) -> StatusReport:
        """The current StatusReport: the engine's callback plus the dispatcher's snapshot."""
        eng = self._status_fn() if self._status_fn else EngineStatus()
        st = self._stats()
        return StatusReport(
            **eng.model_dump(exclude={"protocol"}),
            run_id=self.run_id, config_digest=self.digest, workers_alive=len(st.workers),
            workers=st.workers, evals_per_s=st.evals_per_s, jobs_total=st.jobs_total,
            jobs_done=st.jobs_done, jobs_queued=st.jobs_queued, jobs_in_flight=st.jobs_in_flight,
            reissued_total=st.reissued_total, spot_fraction=st.spot_fraction, spot_checked=st.spot_checked,
            spot_mismatches=st.spot_mismatches, spot_unchecked=st.spot_unchecked,
            spot_mismatch_workers=st.spot_mismatch_workers, time=time.time(),
        )

    def _answer_status(self, q: zenoh.Query) -> None:
        q.reply(keys.status(self.run_id), self.status_report().model_dump_json(), encoding=JSON)

    def _answer_history(self, q: zenoh.Query) -> None:
        assert self._history_fn is not None  # declared only with one
        text = q.parameters.get("since")
        since = 0 if text is None else generation_number(text)
        if since is None:
            reply_err(q, f"parameter since={text!r} is not {PARAMETERS['history']['since']} (0-{MAX_GENERATION}): "
                         f"ask {keys.history(self.run_id)}?since=G")
            return
        report = self._history_fn(since)
        q.reply(keys.history(self.run_id), report.model_dump_json(), encoding=JSON)

    def _answer_best(self, q: zenoh.Query) -> None:
        deme = keys.deme_of(str(q.key_expr))
        if deme is None:
            reply_err(q, f"ask {keys.best(self.run_id, 0)} with a deme number")
            return
        if deme >= self.cfg.evolution.n_demes:
            reply_err(q, f"run {self.run_id} has demes 0-{self.cfg.evolution.n_demes - 1}, not {deme}")
            return
        best = self._best_fn(deme) if self._best_fn else None
        if best is None:
            reply_err(q, f"no best genome for deme {deme}")
            return
        q.reply(keys.best(self.run_id, deme), wire.encode(best), encoding=MSGPACK)


def generation_number(text: str) -> int | None:
    """text as a generation number, or None: ASCII digits only, at most MAX_GENERATION.

    str.isdigit() alone is not the test: it holds for "²" and "١", which int() refuses or reads.
    """
    if not (text.isascii() and text.isdigit()):
        return None
    n = int(text)
    return n if n <= MAX_GENERATION else None
