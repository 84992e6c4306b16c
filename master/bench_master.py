"""What the master itself costs, evaluation excluded: a generation's life cycle and its commit, and
how fast results are committed.

`demewalk bench master` reports both (`lifecycle_ms`, `results_per_s`): a master whose workers
deliver results faster than it commits them falls behind however fast it dispatches.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from demewalk.common.config import RunConfig
from demewalk.common.genome import GenomeLayout
from demewalk.common.messages import EvalJob, EvalResult, TrialResult
from demewalk.master.engine import COMMIT_MAX, Engine, GenerationReport
from demewalk.master.lifecycle import Individual, Population
from demewalk.master.store import Store


def _norm_scores(jobs: list[EvalJob]) -> Iterator[EvalResult]:
    # A cheap stand-in evaluation: the score is the genome's L1 norm.
    for job in jobs:
        g = np.frombuffer(job.genome, dtype="<f4")
        yield EvalResult(run_id=job.run_id, job_id=job.job_id, score=float(np.abs(g).sum()), trials=())


def measure_lifecycle_ms(
    layout: GenomeLayout,
    *,
    n_individuals: int = 150,
    deme_size: int = 30,
    generations: int = 9,
    directory: str | Path | None = None,
) -> dict[str, float]:
    """Median ms per generation of load + life cycle + commit for n_individuals, evaluation excluded."""
    if n_individuals % deme_size:
        raise ValueError("n_individuals must be a multiple of deme_size")
    n_active = n_individuals // deme_size
    n_demes = max(19, n_active + 1)
    cfg = RunConfig.model_validate({
        "evolution": {
            "n_demes": n_demes, "deme_size": deme_size, "max_alive": n_individuals,
            "thresholds": [None] * n_demes,
        }
    })
    rng = np.random.default_rng(0)
    people = []
    for i in range(n_individuals):
        genome = rng.normal(0.0, 0.3, size=layout.n_weights).astype(np.float32)
        genome.flags.writeable = False
        pos = float(i // deme_size + rng.random())
        people.append(Individual(i, genome, int(pos), pos, 0, None))
    founders = Population(0, tuple(people), n_individuals, frozenset({0}))
    reports: list[GenerationReport] = []
    with tempfile.TemporaryDirectory(dir=directory) as tmp, Store(Path(tmp) / "bench.sqlite") as store:
        run_id = store.create_run("bench", cfg, founders)
        engine = Engine(store, run_id, cfg, layout, _norm_scores, on_generation=reports.append)
        engine.run(generations)

    def median_ms(xs: list[float]) -> float:
        return 1000.0 * statistics.median(xs)

    load = [r.load_s for r in reports]
    life = [r.lifecycle_s for r in reports]
    commit = [r.commit_s for r in reports]
    total = [a + b + c for a, b, c in zip(load, life, commit, strict=True)]
    return {
        "lifecycle_ms": median_ms(total),
        "load_ms": median_ms(load),
        "advance_ms": median_ms(life),
        "commit_ms": median_ms(commit),
        "n_individuals": float(statistics.median(r.n_individuals for r in reports)),
        "n_weights": float(layout.n_weights),
        "generations": float(len(reports)),
    }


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
