"""The history queryable's source: a run's per-generation statistics, read from its store.

A dashboard started late asks `demewalk/<run>/history?since=0` and gets every completed generation
(in pages of HISTORY_PAGE), then asks from the generation after the last one it has. Completed
generations never change, so they are read from the store once and kept: the usual question (one
new generation) costs one small query.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from pathlib import Path

from demewalk.common.protocol import HISTORY_PAGE, DemeStatus, GenerationStats, HistoryReport, InvasionStats
from demewalk.master.store import Store

#: What the dispatcher calls for the history queryable: history_fn(since) -> HistoryReport.
HistoryFn = Callable[[int], HistoryReport]


def _finite(x: float | None) -> float | None:
    return x if x is not None and math.isfinite(x) else None


class HistorySource:
    """Completed generations of one run in a store, kept once read (thread-safe)."""

    def __init__(self, db: Path, run_id: int, run_name: str) -> None:
        self.db = Path(db)
        self.run_id = run_id
        self.run_name = run_name
        self._gens: list[GenerationStats] = []  # generations 0.. in order, all completed
        self._invasions: tuple[InvasionStats, ...] = ()
        self._lock = threading.Lock()

    def _refresh(self) -> None:
        """Read the generations completed since the last read, and the invasions."""
        with Store(self.db, create=False) as store:
            done = [g for g in store.generations(self.run_id) if g.completed_at is not None]
            have = len(self._gens)
            total = self._gens[-1].evaluations if self._gens else 0
            new = [g for g in done if g.generation >= have]
            stats = store.deme_stats(self.run_id) if len(new) > 1 else (
                store.deme_stats(self.run_id, new[0].generation) if new else ())
            by_gen: dict[int, list[DemeStatus]] = {}
            for s in stats:
                if s.generation >= have and s.occupancy > 0:
                    by_gen.setdefault(s.generation, []).append(DemeStatus(
                        deme=s.deme, occupancy=s.occupancy, threshold=_finite(s.threshold),
                        best=_finite(s.max), mean=_finite(s.mean)))
            for g in new:
                if g.generation != len(self._gens):
                    break  # a gap: completed generations are contiguous, so it is a half-written one
                total += g.n_individuals  # every individual of a completed generation was evaluated once
                self._gens.append(GenerationStats(generation=g.generation, evaluations=total,
                                                  demes=tuple(by_gen.get(g.generation, ()))))
            self._invasions = tuple(
                InvasionStats(deme=i.deme, generation=i.generation, score=i.score, evaluations=i.evaluations_so_far)
                for i in store.invasions(self.run_id)
            )

    def __call__(self, since: int) -> HistoryReport:
        """Generations since..since+HISTORY_PAGE-1 that are complete, and the invasions among them."""
        since = max(0, int(since))
        with self._lock:
            self._refresh()
            page = tuple(self._gens[since: since + HISTORY_PAGE])
            more = since + HISTORY_PAGE < len(self._gens)
            last = page[-1].generation if page else since - 1
            invasions = tuple(i for i in self._invasions if since <= i.generation <= last)
        return HistoryReport(run_id=self.run_name, since=since, generations=page, invasions=invasions,
                             next_since=last + 1 if more else None)
