"""Dispatch capacity: jobs per second through one master and a couple of no-op worker processes.

    .venv/bin/python bench/dispatch.py [--jobs 20000] [--workers 2] [--batch 64]

Runs master.dispatch.measure_dispatch_jobs_per_s over Zenoh on loopback (peer master, client
workers, real processes) with genomes of the configured size, and ends with one JSON line holding
dispatch_jobs_per_s. Target: at least 2000 jobs/s.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from demewalk.master.dispatch import measure_dispatch_jobs_per_s

TARGET = 2000.0


def genome_bytes() -> int:
    """Bytes of one genome of the default config (10 kB if the layout cannot be built)."""
    try:
        from demewalk.common.config import RunConfig
        from demewalk.common.genome import GenomeLayout

        cfg = RunConfig()
        return GenomeLayout.from_config(cfg.trajectory, cfg.network).n_weights * 4
    except Exception as err:  # the benchmark of the transport must not depend on the controller
        print(f"(configured layout unavailable: {err}; using 10000-byte genomes)", file=sys.stderr)
        return 10_000


def main(jobs: int, workers: int, batch: int, generations: int) -> int:
    size = genome_bytes()
    rate = measure_dispatch_jobs_per_s(n_jobs=jobs, workers=workers, batch=batch, generations=generations,
                                       genome_bytes=size)
    print(f"{jobs} jobs, {workers} workers, pulls of {batch}, genomes of {size} B: {rate:,.0f} jobs/s "
          f"(target {TARGET:,.0f})")
    print(json.dumps({"dispatch_jobs_per_s": round(rate, 1), "jobs": jobs, "workers": workers, "batch": batch,
                      "genome_bytes": size, "target": TARGET}))
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=20_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--batch", type=int, default=64, help="jobs per pull")
    ap.add_argument("--generations", type=int, default=10, help="batches the jobs are submitted in")
    a = ap.parse_args()
    sys.exit(main(a.jobs, a.workers, a.batch, a.generations))
