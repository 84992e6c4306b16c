"""Which trial conditions a controller fails in: survival of a deme's test by push size, push direction
and stance width, under held-out conditions (for docs/results.md).

    python docs/fail_by_condition.py walker.json [--deme 18] [--conditions 200] [--seed 999]

Each trial's condition (push impulse in N s and its horizontal direction, the stance-width offset)
is drawn from its seed (worker/trial.trial_condition); a trial whose pre-walk phase fell uses the
seed's next condition, and that one is the one counted. The share surviving the whole test is
printed per band of each, then the times of the falls: whether the failures cluster in some
conditions says what the trial protocol asks that the controller has not learned.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from fall_times import held_out_trials

from demewalk.common.config import RunConfig
from demewalk.master.export import load_controller
from demewalk.worker.trial import trial_condition

#: Push-direction bands (rad, 0 = forward, +pi/2 = to the robot's left).
DIRECTIONS = (("forward", -math.pi / 4, math.pi / 4), ("left", math.pi / 4, 3 * math.pi / 4),
              ("right", -3 * math.pi / 4, -math.pi / 4))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("controller", help="an exported controller file, or 'zero'")
    p.add_argument("--deme", type=int, default=18)
    p.add_argument("--conditions", type=int, default=200)
    p.add_argument("--seed", type=int, default=999)
    args = p.parse_args()
    cfg = RunConfig() if args.controller == "zero" else load_controller(args.controller)[0]
    test, trials = held_out_trials(args.controller, args.deme, args.conditions, args.seed)
    conds = [trial_condition(cfg, t.seed, t.condition) for t in trials]
    up = np.array([t.time_survived_s >= test.end_s - 1e-9 for t in trials])
    impulse = np.array([c.push_impulse_n_s for c in conds])
    direction = np.array([c.push_direction_rad for c in conds])
    width = np.array([c.width_offset_m for c in conds])
    print(f"{args.controller}: survived {up.mean():.0%} of {len(trials)} (deme {args.deme}, seed {args.seed})")
    lo, hi = cfg.trial.push_impulse_min_n_s, cfg.trial.push_impulse_max_n_s
    edges = np.linspace(lo, hi, 4)
    for a, b in itertools.pairwise(edges):
        m = (impulse >= a) & (impulse <= b if b == edges[-1] else impulse < b)
        print(f"  push {a:5.2f}-{b:5.2f} N s: {up[m].mean():4.0%} of {m.sum()}")
    for name, a, b in DIRECTIONS:
        m = (direction >= a) & (direction < b)
        print(f"  push {name:>8}: {up[m].mean():4.0%} of {m.sum()}")
    m = np.abs(direction) >= 3 * math.pi / 4
    print(f"  push {'backward':>8}: {up[m].mean():4.0%} of {m.sum()}")
    for name, m in (("narrower", width < -0.01), ("within 1 cm", np.abs(width) <= 0.01), ("wider", width > 0.01)):
        print(f"  stance {name:>11}: {up[m].mean():4.0%} of {m.sum()}")
    falls = sorted(t.time_survived_s for t, u in zip(trials, up, strict=True) if not u)
    print("  falls at (s from the walk's start): " + " ".join(f"{x:.2f}" for x in falls))


if __name__ == "__main__":
    main()
