"""Which way a controller falls in a deme's test, under the held-out conditions.

    python docs/fall_direction.py d18.json [--deme 18] [--conditions 20] [--seed 555]

For each condition, sorted by time survived: the torso's roll, pitch and yaw (rad; pitch > 0 leans
forward) and the whole-body centre of mass ahead of (dx) and to the left of (dy) the feet's centre
(cm), 0.1 s before the trial ends, so that early forward falls in the walk and backward falls in the
balancing after it can be told apart.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from fall_times import held_out_trials

#: How long before the end of a trial its state is shown (control ticks of 10 ms).
BEFORE_END_TICKS = 10


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("controller", help="an exported controller file, or 'zero'")
    p.add_argument("--deme", type=int, default=18)
    p.add_argument("--conditions", type=int, default=20)
    p.add_argument("--seed", type=int, default=555)
    args = p.parse_args()
    history: dict[int, list[tuple[float, ...]]] = {}

    def record(i: int, t: float, m: object, ctrl: object) -> None:
        rpy, com, feet = m.torso_rpy, m.com, m.feet_centre  # type: ignore[attr-defined]
        history.setdefault(i, []).append((t, *rpy, float(com[0] - feet[0]), float(com[1] - feet[1])))

    _, trials = held_out_trials(args.controller, args.deme, args.conditions, args.seed, on_tick=record)
    for i, tr in sorted(enumerate(trials), key=lambda it: it[1].time_survived_s):
        h = history[i]
        t, roll, pitch, yaw, dx, dy = h[max(0, len(h) - 1 - BEFORE_END_TICKS)]
        print(f"{tr.time_survived_s:5.2f} s {'fell' if tr.fell else 'up  '}  at {t:.2f} s: roll {roll:+.2f} "
              f"pitch {pitch:+.2f} yaw {yaw:+.2f}  centre of mass ahead {dx * 100:+5.1f} cm, left {dy * 100:+5.1f} cm")


if __name__ == "__main__":
    main()
