"""How much the held-out trial conditions differ where the walk starts (for docs/results.md).

    python docs/start_state.py [--conditions 20] [--seed 555]

After the crane, 1.5 s of balance, the push and 4 s of recovery, the robot's state at the walk's
first tick under each held-out condition of `demewalk ladder-check`: the stance width offset (m),
the five controller inputs (common/robot.CONTROLLER_INPUTS), the largest joint speed (rad/s) and
the centre of mass's velocity over the first tick (m/s). Printed: mean, standard deviation and range
of each, over the conditions. The state is the genome's no matter which, so the zero genome is used.
"""

from __future__ import annotations

import argparse

import numpy as np

from demewalk.common.config import RunConfig
from demewalk.common.robot import CONTROLLER_INPUTS
from demewalk.common.seeding import held_out_seeds
from demewalk.worker.trial import TrialRunner


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--conditions", type=int, default=20)
    p.add_argument("--seed", type=int, default=555)
    args = p.parse_args()
    rows = []
    with TrialRunner(RunConfig()) as runner:
        dt = runner.cfg.world.control_dt_s
        for s in held_out_seeds(args.seed, args.conditions):
            seen: dict[str, np.ndarray] = {}

            def hook(t: float, m, ctrl, seen: dict[str, np.ndarray] = seen) -> None:
                if abs(t) < 1e-9:
                    seen["inputs"], seen["com"] = m.inputs.copy(), m.com.copy()
                    seen["qdot"] = np.array([np.abs(m.qdot).max()])
                elif abs(t - dt) < 1e-9:
                    seen["v"] = (m.com - seen["com"]) / dt

            runner.run_trial(runner.layout.zeros(), runner.tests[0], s, on_tick=hook)
            width = runner.prewalk(s).cond.width_offset_m
            rows.append(np.concatenate([[width], seen["inputs"], seen["qdot"], seen["v"]]))
    names = ["width_offset_m", *CONTROLLER_INPUTS, "max_joint_speed", "com_vx_m_s", "com_vy_m_s", "com_vz_m_s"]
    for name, col in zip(names, np.array(rows).T, strict=True):
        print(f"{name:16s} mean {col.mean():+.4f}  sd {col.std():.4f}  range {col.min():+.4f} .. {col.max():+.4f}")


if __name__ == "__main__":
    main()
