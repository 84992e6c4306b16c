"""Time one network forward pass (common.networks.deviation) per topology, and a blended step.

    .venv/bin/python bench/network_forward.py [--n 200000]

Prints microseconds per call for each topology and for a cross-faded pair of walk networks (what
the controller does inside a fade), then one JSON line with the same numbers.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from demewalk.common.config.controller import NetworkConfig, TrajectoryConfig
from demewalk.common.genome import GenomeLayout, blended_deviation
from demewalk.common.networks import TOPO_WALK_LEFT, TOPO_WALK_RIGHT, deviation, make_topologies
from demewalk.common.schedule import BlendPart


def _time_us(fn: object, n: int) -> float:
    """Best of three runs of n calls of fn(), in microseconds per call."""
    assert callable(fn)
    fn()  # compile and warm the caches
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def main(n: int) -> dict[str, float]:
    """Measure and print µs per forward pass; returns the numbers by name."""
    rng = np.random.default_rng(0)
    topologies = make_topologies(NetworkConfig())
    x = rng.normal(0.0, 0.3, 5)
    results: dict[str, float] = {}
    for name, topo in topologies.items():
        w = rng.normal(0.0, 1.0, topo.n_weights).astype(np.float32)
        results[name] = _time_us(lambda topo=topo, w=w: deviation(topo, w, x), n)
        print(f"{name:>11}: {topo.n_weights:4d} weights  {results[name]:6.2f} µs per forward")
    layout = GenomeLayout.from_config(TrajectoryConfig(), NetworkConfig())
    genome = rng.normal(0.0, 1.0, layout.n_weights).astype(np.float32)
    balance = np.zeros(topologies["balance"].n_weights)
    parts = (BlendPart(15, TOPO_WALK_LEFT, 0.3), BlendPart(10, TOPO_WALK_RIGHT, 0.7))
    results["blend_of_two"] = _time_us(
        lambda: blended_deviation(layout, genome, balance, parts, x), n // 2
    )
    print(f"{'blend of 2':>11}: {results['blend_of_two']:6.2f} µs per control step in a fade")
    print(json.dumps({"bench": "network_forward", "n": n, "us_per_call": results}))
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=200_000, help="calls per timing run")
    main(parser.parse_args().n)
