"""Time the master's per-generation work without evaluation: load, life cycle, commit.

    .venv/bin/python bench/master_lifecycle.py [--individuals 150] [--generations 9]

Runs master.bench_master.measure_lifecycle_ms on the configured full-size genome layout (a stand-in of
22 chromosomes x 150 weights if the layout cannot be built) in a temporary SQLite file, prints
the median milliseconds of each phase, and ends with one JSON line holding at least lifecycle_ms.
Target: lifecycle_ms under 50 for 150 individuals.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from demewalk.common.config import RunConfig
from demewalk.master.bench_master import measure_lifecycle_ms

TARGET_MS = 50.0


def full_layout() -> tuple[Any, str]:
    """The run's genome layout, or a same-sized stand-in; with a word saying which."""
    from demewalk.common.genome import GenomeLayout

    cfg = RunConfig()
    try:
        return GenomeLayout.from_config(cfg.trajectory, cfg.network), "configured"
    except Exception as err:  # a broken controller config must not stop the master's benchmark
        print(f"(configured layout unavailable: {err}; using 22 x 150 weights)", file=sys.stderr)
        sizes = (150,) * 22
        offsets = tuple(range(0, 150 * 22, 150))
        return GenomeLayout({}, ("walk_right",) * 22, sizes, offsets, sum(sizes)), "stand-in"


def main(individuals: int, generations: int) -> dict[str, float | str]:
    """Measure, print the phases in ms, and return the figures."""
    layout, kind = full_layout()
    out: dict[str, float | str] = {"bench": "master_lifecycle", "layout": kind}
    out.update(measure_lifecycle_ms(layout, n_individuals=individuals, generations=generations))
    print(f"{individuals} individuals x {layout.n_weights} weights ({kind} layout), "
          f"median of {generations} generations:")
    for key in ("load_ms", "advance_ms", "commit_ms", "lifecycle_ms"):
        print(f"  {key:>13}: {out[key]:7.2f} ms")
    verdict = "within" if float(out["lifecycle_ms"]) < TARGET_MS else "OVER"
    print(f"  {verdict} the {TARGET_MS:g} ms target")
    print(json.dumps(out, sort_keys=True))
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--individuals", type=int, default=150, help="alive per generation (multiple of 30)")
    parser.add_argument("--generations", type=int, default=9, help="generations to take the median over")
    args = parser.parse_args()
    main(args.individuals, args.generations)
