"""How large a run archive is: bytes for a run of N generations (target: under 5 MB at 1,000 with 120 alive).

    .venv/bin/python bench/archive_size.py [--generations 1000] [--keep-every 25] [--thresholds ladder|none]

Runs the engine for that many generations in a temporary store with the fake evaluator of
bench/db_growth.py (results shaped like real ones: five trials with the real score terms) on the
configured full-size genome layout, 19 demes of 30 with 120 alive, then writes the run's archive and
reports its size, what it holds, and how the payload's parts compare before compression. With the
ladder's thresholds the fake's scores (a genome's L1 norm) climb the ladder as mutations accumulate;
with none every deme is open, so as many deme bests are kept as the population can spread to (the
larger archive). Ends with one JSON line holding at least archive_bytes.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import msgpack

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.db_growth import fake_evaluate, layout_of
from demewalk.common.config import RunConfig
from demewalk.master.archive import read_archive, write_archive
from demewalk.master.engine import Engine, start_run
from demewalk.master.store import Store


def _part_bytes(payload: dict[str, Any]) -> dict[str, int]:
    """Bytes of each top-level part of the payload as msgpack, before compression."""
    return {k: len(msgpack.packb(v, use_bin_type=True)) for k, v in payload.items()}


def main(generations: int, keep_every: int, thresholds: str) -> dict[str, Any]:
    """Run, archive, print the figures and return them."""
    n_demes = RunConfig().evolution.n_demes
    evo: dict[str, Any] = {"thresholds": [None] * n_demes} if thresholds == "none" else {}
    cfg = RunConfig.model_validate({"evolution": evo})
    layout, kind = layout_of(cfg)
    with tempfile.TemporaryDirectory() as tmp:
        db, out = Path(tmp) / "run.sqlite", Path(tmp) / "run.dwa"
        t0 = time.perf_counter()
        with Store(db) as store:
            run_id = start_run(store, cfg, layout, "bench")
            Engine(store, run_id, cfg, layout, fake_evaluate).run(generations)
            t1 = time.perf_counter()
            summary = write_archive(store, None, out, keep_every=keep_every)
            t2 = time.perf_counter()
            occupied = len({s.deme for s in store.deme_stats(run_id) if s.occupancy > 0})
        db_bytes = db.stat().st_size
        parts = _part_bytes(read_archive(out))
    res: dict[str, Any] = {
        "bench": "archive_size",
        "generations": generations,
        "alive": cfg.evolution.max_alive,
        "n_weights": layout.n_weights,
        "layout": kind,
        "thresholds": thresholds,
        "keep_every": keep_every,
        "demes_ever_occupied": occupied,
        "archive_bytes": summary.size_bytes,
        "store_bytes": db_bytes,
        "individuals": summary.n_individuals,
        "genomes_kept": summary.n_genomes,
        "evaluations_kept": summary.n_evaluations,
        "payload_part_bytes": parts,
        "run_s": round(t1 - t0, 1),
        "archive_s": round(t2 - t1, 2),
    }
    print(f"{generations} generations, {cfg.evolution.max_alive} alive, {layout.n_weights} weights ({kind}), "
          f"thresholds {thresholds}, {occupied} demes ever occupied:")
    print(f"  archive {summary.size_bytes / 1e6:.2f} MB (target < 5 MB), the store {db_bytes / 1e6:.1f} MB; "
          f"{summary.n_individuals} individuals, {summary.n_genomes} genomes, {summary.n_evaluations} evaluations "
          f"kept; written in {t2 - t1:.1f} s")
    print("  payload before compression: " + ", ".join(
        f"{k} {v / 1e6:.2f} MB" for k, v in sorted(parts.items(), key=lambda kv: -kv[1])[:6]))
    print(json.dumps(res, sort_keys=True))
    return res


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--generations", type=int, default=1000)
    parser.add_argument("--keep-every", type=int, default=25)
    parser.add_argument("--thresholds", choices=("ladder", "none"), default="none")
    args = parser.parse_args()
    main(args.generations, args.keep_every, args.thresholds)
