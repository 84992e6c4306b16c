"""Print when controllers fall in one deme's test under held-out conditions (for docs/results.md).

    python docs/fall_times.py d15.json d14.json zero [--deme 18] [--conditions 20] [--seed 555]

Each argument is an exported controller (`demewalk export`) or `zero` (the suggested walk with the
balancer, under the default config). For each, the time survived (s from the walk's start) in every
one of the held-out conditions that `demewalk ladder-check` uses, sorted, and their mean: where in
the walk the falls cluster says which part of the task the controller has not learned.
"""

from __future__ import annotations

import argparse
import functools
from collections.abc import Callable, Sequence

import numpy as np

from demewalk.common.config import RunConfig, apply_overrides
from demewalk.common.deme_tests import DemeTest
from demewalk.common.messages import TrialResult
from demewalk.common.seeding import held_out_seeds
from demewalk.master.export import load_controller
from demewalk.worker.controller import Controller
from demewalk.worker.trial import TrialRunner
from demewalk.worker.world import Measurement

#: A hook at every control tick of the i-th trial: (i, walk time s, the measurement, the controller).
TrialTickHook = Callable[[int, float, Measurement, Controller], None]


def held_out_trials(
    path: str, deme: int, n_conditions: int, seed: int, overrides: Sequence[str] = (),
    on_tick: TrialTickHook | None = None,
) -> tuple[DemeTest, list[TrialResult]]:
    """Deme's test and the trials in it of the controller at `path` (or "zero": the zero genome under
    the default config), one per held-out condition; overrides (`a.b=value`) change its config."""
    cfg, genome = (RunConfig(), None) if path == "zero" else load_controller(path)
    if overrides:
        cfg = apply_overrides(cfg, list(overrides))
    with TrialRunner(cfg) as runner:
        test = runner.tests[deme]
        g = runner.layout.zeros() if genome is None else runner.layout.check(genome)
        return test, [runner.run_trial(g, test, s, on_tick=None if on_tick is None else functools.partial(on_tick, i))
                      for i, s in enumerate(held_out_seeds(seed, n_conditions))]


def fall_times(path: str, deme: int, n_conditions: int, seed: int) -> list[float]:
    """Times survived (s) of the controller at `path` (or "zero") in deme's test, one per condition."""
    return [t.time_survived_s for t in held_out_trials(path, deme, n_conditions, seed)[1]]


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
