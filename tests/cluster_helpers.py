"""Helpers for tests that run real demewalk processes: a cheap config and store comparisons."""

from __future__ import annotations

from pathlib import Path

from common.config import RunConfig, apply_overrides
from master.store import Store

#: One deme of 30, two trials each: a real but short evolution; everything kept for comparisons.
CHEAP = ["evolution.max_alive=30", "trial.n_trials=2", "seed=4242", "evolution.genome_retention=all"]


def cheap_config(retention: str = "all") -> RunConfig:
    """The cheap config; retention "population_and_best" is the default of a real run."""
    return apply_overrides(RunConfig(), [*CHEAP, f"evolution.genome_retention={retention}"])


def history(db: Path, name: str = "main") -> dict[str, object]:
    """Everything of a run that must not depend on how it was evaluated: scores, trials, genomes."""
    with Store(db, create=False) as s:
        run = s.run_by_name(name)
        evals = {
            e.job_id: (e.score, [(t.seed, t.time_survived_s, t.total, dict(t.terms)) for t in e.trials])
            for e in s.evaluations(run.id)
        }
        pop = [(r.id, r.deme, r.position, r.genome) for r in s.population(run.id, run.generation)]
        stats = [(d.generation, d.deme, d.occupancy, d.mean, d.max) for d in s.deme_stats(run.id)]
    return {"generation": run.generation, "evaluations": evals, "population": pop, "stats": stats}
