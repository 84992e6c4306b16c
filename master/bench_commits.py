"""How fast the master commits results: five-trial results into a real store, in the engine's groups.

`demewalk bench master` reports it beside the life cycle's cost (`results_per_s`): a master whose
workers deliver results faster than this falls behind however fast it dispatches.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from demewalk.common.config import RunConfig
from demewalk.common.genome import GenomeLayout
from demewalk.common.messages import EvalResult, TrialResult
from demewalk.master.engine import COMMIT_MAX
from demewalk.master.lifecycle import Individual, Population
from demewalk.master.store import Store


def measure_commit_results_per_s(cfg: RunConfig, groups: int = 8, group: int = COMMIT_MAX) -> dict[str, float]:
    """Results per second of Store.add_evaluations, `groups` commits of `group` five-trial results
    each (the engine's largest group), into a fresh store on disk; the median over the groups."""
    layout = GenomeLayout.from_config(cfg.trajectory, cfg.network)
    n = groups * group
    rng = np.random.default_rng(0)
    zero = np.zeros(layout.n_weights, dtype=np.float32)
    zero.flags.writeable = False
    founders = Population(0, tuple(Individual(i, zero, 0, 0.0, 0, None) for i in range(cfg.evolution.deme_size)),
                          cfg.evolution.deme_size, frozenset({0}))
    rates = []
    with tempfile.TemporaryDirectory() as tmp, Store(Path(tmp) / "commits.sqlite") as store:
        run_id = store.create_run("bench", cfg, founders)
        for k in range(groups):
            items = []
            for i in range(k * group, (k + 1) * group):
                trials = tuple(TrialResult(seed=int(s), time_survived_s=float(rng.uniform(0, 6)), test_length_s=5.8,
                                           fell=True, diverged=False, terms={"time": 1.0, "forward": 2.0}, total=3.0)
                               for s in rng.integers(0, 2**62, 5))
                items.append((1_000_000 + i, 18, EvalResult(run_id="bench", job_id=f"bench:0:{i}", score=3.0,
                                                            trials=trials, worker="w", wall_time_s=0.5)))
            t0 = time.perf_counter()
            store.add_evaluations(run_id, 0, items)
            rates.append(group / (time.perf_counter() - t0))
    return {"results_per_s": round(statistics.median(rates), 1), "results_committed": n, "group": group}
