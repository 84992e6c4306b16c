"""Print the tables of docs/results.md from run databases (Markdown on stdout).

    python docs/make_results.py runs/ladder.db runs/single.db [--progress docs/progress.csv]

For each run: its size, wall time and rate (from the generations' own timestamps, so pauses between
sessions are left out only if the run was stopped between generations), its first invasions, and
the score terms of its best individual in its highest deme at the last completed generation. With
--progress (the CSV of `demewalk progress`), each run's best time survived in the whole task.
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from demewalk.master.export import open_store, pick_run
from demewalk.worker.scoring import ScoreAccumulator


def _run_tables(db: Path) -> str:
    lines: list[str] = []
    with open_store(db) as store:
        run = pick_run(store, None)
        cfg = run.config()
        gens = [g for g in store.generations(run.id) if g.completed_at is not None]
        evals = sum(g.n_individuals for g in gens)
        # Busy time: each generation's span, so that a stop between sessions is not counted.
        busy = sum(float(g.completed_at) - g.created_at for g in gens)  # type: ignore[operator]
        span = float(gens[-1].completed_at) - gens[0].created_at  # type: ignore[operator]
        invasions = store.invasions(run.id)
        highest = "(one deme)" if cfg.evolution.single_deme else max([i.deme for i in invasions], default=0)
        lines += [f"### {run.name} (`{db.name}`, config `{cfg.digest()[:12]}`)", ""]
        lines += ["| completed generations | evaluations | wall time | evaluated per s | highest deme invaded |",
                  "|---|---|---|---|---|",
                  f"| {len(gens)} | {evals:,} | {span / 60:.0f} min ({busy / 60:.0f} min in generations) | "
                  f"{evals / busy:.2f} | {highest} |", ""]
        if not cfg.evolution.single_deme and invasions:
            lines += ["| deme | first invaded in generation | evaluations so far | founder's score |",
                      "|---|---|---|---|"]
            lines += [f"| {i.deme} | {i.generation} | {i.evaluations_so_far:,} | {i.score:.2f} |"
                      for i in sorted(invasions, key=lambda i: i.deme)]
            lines.append("")
        last = gens[-1].generation
        stats = [s for s in store.deme_stats(run.id, last) if s.best_individual is not None]
        top = max(stats, key=lambda s: s.deme)
        ev = next(e for e in store.evaluations(run.id, last) if e.individual_id == top.best_individual)
        names = list(ev.trials[0].terms)
        terms = {n: float(np.mean([t.terms[n] for t in ev.trials])) for n in names}
        weights = ScoreAccumulator(cfg.score).weights()
        lines += [f"Best of deme {top.deme} at generation {last} (individual {top.best_individual}, score "
                  f"{ev.score:.2f}; test {ev.trials[0].test_length_s:.1f} s), its terms averaged over "
                  f"{len(ev.trials)} trials:", "",
                  "| term | " + " | ".join(names) + " |", "|---|" + "---|" * len(names),
                  "| sum over 10 ms steps | " + " | ".join(f"{terms[n]:.3f}" for n in names) + " |",
                  "| x weight | " + " | ".join(f"{weights.get(n, 0.0) * terms[n]:+.3f}" for n in names) + " |", ""]
    return "\n".join(lines)


def _progress_table(path: Path, n_rows: int = 12) -> str:
    by_run: dict[str, list[dict[str, str]]] = defaultdict(list)
    with path.open() as f:
        for row in csv.DictReader(f):
            by_run[row["run"]].append(row)
    lines: list[str] = []
    for label, rows in by_run.items():
        step = max(1, len(rows) // n_rows)
        picked = rows[::step] + ([rows[-1]] if (len(rows) - 1) % step else [])
        best = max(rows, key=lambda r: float(r["time_survived_s"]))
        lines += [f"{label}: best {float(best['time_survived_s']):.2f} s of {float(best['task_length_s']):.1f} s "
                  f"(generation {best['generation']}, deme {best['deme']}, after {int(best['evaluations']):,} "
                  "evaluations)", "", "| generation | evaluations | from deme | time survived (s) |",
                  "|---|---|---|---|"]
        lines += [f"| {r['generation']} | {int(r['evaluations']):,} | {r['deme']} | {float(r['time_survived_s']):.2f} |"
                  for r in picked]
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("db", nargs="+", type=Path)
    ap.add_argument("--progress", type=Path, help="CSV written by demewalk progress --csv")
    args = ap.parse_args(argv)
    for db in args.db:
        print(_run_tables(db))
    if args.progress:
        print(_progress_table(args.progress))
    return 0


if __name__ == "__main__":
    sys.exit(main())
