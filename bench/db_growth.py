"""How fast a run's SQLite file grows: bytes per 1,000 generations under a retention policy.

    .venv/bin/python bench/db_growth.py [--generations 200] [--retention population_and_best]

Runs the engine for that many generations in a temporary file, with a fake evaluator (score: the
genome's L1 norm, five trials with the real score terms) on the configured full-size genome
layout, the default 19 demes of 30 with 120 alive, and no thresholds (every deme open, so as many
deme bests are kept as the population can spread to). After checkpointing the WAL into the file it
takes its size at half way and at the end, and extrapolates the growth between them to 1,000
generations. Ends with one JSON line holding at least bytes_per_1000_generations.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sqlite3
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from demewalk.common.config import RunConfig
from demewalk.common.messages import EvalJob, EvalResult, TrialResult
from demewalk.master.engine import Engine, GenerationReport, start_run
from demewalk.master.store import Store

TERMS = ("time", "pitch", "roll", "yaw", "com", "joints", "support")


def layout_of(cfg: RunConfig) -> tuple[Any, str]:
    """The run's genome layout, or a same-sized stand-in (2,452 weights); with a word saying which."""
    from demewalk.common.genome import GenomeLayout

    try:
        return GenomeLayout.from_config(cfg.trajectory, cfg.network), "configured"
    except Exception as err:  # a broken controller config must not stop a storage benchmark
        print(f"(configured layout unavailable: {err}; using a 2,452-weight stand-in)", file=sys.stderr)
        sizes = (111,) * 21 + (121,)
        offsets = tuple(int(x) for x in np.cumsum((0, *sizes[:-1])))
        return GenomeLayout({}, ("walk_right",) * 22, sizes, offsets, sum(sizes)), "stand-in"


def fake_evaluate(jobs: list[EvalJob]) -> Iterator[EvalResult]:
    """Results shaped like real ones (so the stored evaluations are too): norm of the genome, jittered."""
    for job in jobs:
        norm = float(np.abs(np.frombuffer(job.genome, dtype="<f4")).sum())
        h = hashlib.sha256(job.genome + job.job_id.encode()).digest()
        trials = tuple(
            TrialResult(seed=seed, time_survived_s=1.0, test_length_s=1.0, fell=h[k] % 2 == 0, diverged=False,
                        terms={t: norm * (1 + h[k + j] / 255) for j, t in enumerate(TERMS)}, total=norm - h[k] / 2550)
            for k, seed in enumerate(job.trial_seeds)
        )
        score = float(np.mean([t.total for t in trials]))
        yield EvalResult(run_id=job.run_id, job_id=job.job_id, score=score, trials=trials, worker="fake")


def checkpointed_size(path: Path) -> int:
    """The file's size in bytes once everything in its WAL is written into it."""
    con = sqlite3.connect(path)
    try:
        busy = con.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()[0]
        if busy:
            raise RuntimeError(f"could not checkpoint {path}")
        return path.stat().st_size
    finally:
        con.close()


def table_bytes(path: Path) -> dict[str, int]:
    """Bytes of pages each table and index holds (SQLite's dbstat), largest first."""
    con = sqlite3.connect(path)
    try:
        rows = con.execute("SELECT name, sum(pgsize) FROM dbstat GROUP BY name ORDER BY 2 DESC").fetchall()
        return {str(name): int(size) for name, size in rows}
    finally:
        con.close()


def main(generations: int, retention: str) -> dict[str, Any]:
    """Run, print the sizes and the extrapolated growth, and return the figures."""
    if generations < 2:
        raise SystemExit("--generations must be at least 2")
    n_demes = RunConfig().evolution.n_demes
    cfg = RunConfig.model_validate(
        {"evolution": {"thresholds": [None] * n_demes, "genome_retention": retention}}
    )
    layout, kind = layout_of(cfg)
    evo = cfg.evolution
    half = generations // 2
    points: dict[int, tuple[int, int, int]] = {}  # generation: (bytes, individuals born, genomes kept)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "growth.sqlite"
        with Store(path) as store:
            run_id = start_run(store, cfg, layout, "growth")

            def measure(report: GenerationReport) -> None:
                done = report.generation + 1
                if done in (half, generations) or done % max(1, generations // 10) == 0:
                    size = checkpointed_size(path)
                    run = store.run(run_id)
                    kept = sum(r.genome is not None for g in range(run.generation + 1)
                               for r in store.population(run_id, g))
                    points[done] = (size, run.next_individual_id, kept)
                    print(f"  generation {done:5d}: {size / 1e6:8.2f} MB, {run.next_individual_id:6d} born, "
                          f"{kept:5d} genomes kept", flush=True)

            print(f"{generations} generations, {evo.n_demes} demes of {evo.deme_size}, {evo.max_alive} alive, "
                  f"{layout.n_weights} weights ({kind} layout), retention {retention!r}:", flush=True)
            Engine(store, run_id, cfg, layout, fake_evaluate, on_generation=measure).run(generations)
        tables = table_bytes(path)
    (size_a, born_a, kept_a), (size_b, born_b, kept_b) = points[half], points[generations]
    per_generation = (size_b - size_a) / (generations - half)
    out: dict[str, Any] = {
        "bench": "db_growth",
        "retention": retention,
        "generations": generations,
        "n_weights": layout.n_weights,
        "layout": kind,
        "bytes_at_end": size_b,
        "bytes_per_1000_generations": round(1000 * per_generation),
        "bytes_per_individual_born": round((size_b - size_a) / max(1, born_b - born_a), 1),
        "bytes_per_genome_kept": round((size_b - size_a) / max(1, kept_b - kept_a), 1),
        "table_bytes": tables,
    }
    print(f"  growth from generation {half} to {generations}: {per_generation / 1e3:.1f} kB per generation, "
          f"{out['bytes_per_individual_born']:.0f} B per individual born, "
          f"{out['bytes_per_genome_kept']:.0f} B per genome kept")
    print(f"  => {out['bytes_per_1000_generations'] / 1e6:.1f} MB per 1,000 generations")
    print("  pages by table: " + ", ".join(f"{k} {v / 1e6:.2f} MB" for k, v in list(tables.items())[:6]))
    print(json.dumps(out, sort_keys=True))
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--generations", type=int, default=200, help="generations to run")
    parser.add_argument("--retention", default="population_and_best", choices=("population_and_best", "all"),
                        help="genome retention (default: the run default)")
    args = parser.parse_args()
    main(args.generations, args.retention)
