"""Print when controllers fall in one deme's test under held-out conditions (for docs/results.md).

    python docs/fall_times.py d15.json d14.json zero [--deme 18] [--conditions 20] [--seed 555]

Each argument is an exported controller (`demewalk export`) or `zero` (the suggested walk with the
balancer, under the default config). For each, the time survived (s from the walk's start) in every
one of the held-out conditions that `demewalk ladder-check` uses, sorted, and their mean: where in
the walk the falls cluster says which part of the task the controller has not learned.
"""

from __future__ import annotations

import argparse

import numpy as np

from demewalk.common.config import RunConfig
from demewalk.common.seeding import held_out_seeds
from demewalk.master.export import load_controller
from demewalk.worker.trial import TrialRunner


def fall_times(path: str, deme: int, n_conditions: int, seed: int) -> list[float]:
    """Times survived (s) of the controller at `path` (or "zero") in deme's test, one per condition."""
    cfg, genome = (RunConfig(), None) if path == "zero" else load_controller(path)
    with TrialRunner(cfg) as runner:
        test = runner.tests[deme]
        g = runner.layout.zeros() if genome is None else runner.layout.check(genome)
        return [runner.run_trial(g, test, s).time_survived_s for s in held_out_seeds(seed, n_conditions)]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("controllers", nargs="+", help="exported controller files, or 'zero'")
    p.add_argument("--deme", type=int, default=18)
    p.add_argument("--conditions", type=int, default=20)
    p.add_argument("--seed", type=int, default=555)
    args = p.parse_args()
    for path in args.controllers:
        t = np.array(fall_times(path, args.deme, args.conditions, args.seed))
        print(f"{path}: " + " ".join(f"{x:.2f}" for x in sorted(t)) + f" | mean {t.mean():.2f} s")


if __name__ == "__main__":
    main()
