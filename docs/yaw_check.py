"""How far controllers turn about the vertical in the whole task, with and without the soles' torsional friction.

    python docs/yaw_check.py zero d15.json [--spin 0 0.06] [--deme 18] [--conditions 20] [--seed 555]

Each controller (an exported file, or `zero`: the suggested walk with the balancer) is tried under the
held-out conditions of `demewalk ladder-check` with `world.foot_spinning_friction_m` set to each value
given (an exported file's own config otherwise). Printed per value: in how many trials the torso's yaw
passes 0.5 rad before the trial ends, the share that survives the whole test, and the mean time
survived (s). A rigid box foot that rolls onto one corner pivots freely about it without torsional
friction, which turned the whole robot by up to 2 rad within one step (docs/results.md).
"""

from __future__ import annotations

import argparse

import numpy as np
from fall_times import held_out_trials  # this folder's script, found beside this one when run

from demewalk.worker.controller import Controller
from demewalk.worker.world import Measurement

YAW_LIMIT_RAD = 0.5


def yaw_check(path: str, spin_m: float, deme: int, n_conditions: int, seed: int) -> tuple[int, float, float]:
    """(trials whose |yaw| passes YAW_LIMIT_RAD, share surviving the whole test, mean time survived s)."""
    peaks = [0.0] * n_conditions  # largest |yaw| of each trial, rad

    def hook(i: int, t: float, m: Measurement, ctrl: Controller) -> None:
        peaks[i] = max(peaks[i], abs(m.torso_rpy[2]))

    test, trials = held_out_trials(path, deme, n_conditions, seed, [f"world.foot_spinning_friction_m={spin_m}"],
                                   on_tick=hook)
    t = np.array([tr.time_survived_s for tr in trials])
    return sum(p > YAW_LIMIT_RAD for p in peaks), float(np.mean(t >= test.end_s - 1e-9)), float(t.mean())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("controllers", nargs="+", help="exported controller files, or 'zero'")
    p.add_argument("--spin", type=float, nargs="+", default=[0.0, 0.06], help="foot_spinning_friction_m values (m)")
    p.add_argument("--deme", type=int, default=18)
    p.add_argument("--conditions", type=int, default=20)
    p.add_argument("--seed", type=int, default=555)
    args = p.parse_args()
    for path in args.controllers:
        for spin in args.spin:
            turned, whole, mean = yaw_check(path, spin, args.deme, args.conditions, args.seed)
            print(f"{path} spin {spin:g} m: yaw past {YAW_LIMIT_RAD} rad in {turned}/{args.conditions}, "
                  f"whole test {whole:.0%}, mean {mean:.2f} s", flush=True)


if __name__ == "__main__":
    main()
