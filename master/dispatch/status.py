"""The status board: the engine's latest status, which the dispatcher's status queryable reads.

The engine writes it once a generation (its GenerationReport); the dispatcher's service thread
reads it on every status query. Holding it here keeps the engine free of Zenoh and the
dispatcher free of the engine.
"""

from __future__ import annotations

import math
import threading
from typing import Any

from demewalk.common.protocol import DemeStatus, EngineStatus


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

