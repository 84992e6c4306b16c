"""Speed figures of the simulation, printed by `demewalk bench sim`.

The bare figure is the time spent inside stepSimulation while the robot stands under actuator
control, measured in the same run as the full loop, so both see the same contacts and states.
"""

from __future__ import annotations

import json
import time
from typing import Any

from common.config import RunConfig
from common.robot import joints_to_actuators
from common.trajectories import standing_pose
from worker.actuators import measure_kernel_us_per_step
from worker.world import World


def bench_sim(cfg: RunConfig, seconds: float = 5.0) -> dict[str, Any]:
    """Bare stepSimulation vs the full physics loop, standing robot; rates in steps per second."""
    world = World(cfg.world, cfg.pneumatics)
    try:
        q0 = standing_pose(cfg.trajectory)
        world.place(q0, height_m=0.0)
        world.set_command(joints_to_actuators(q0))
        world.step(round(0.5 * cfg.world.physics_hz))  # settle before timing
        inner = world._step_sim
        spent = [0.0]

        def timed_step(**kwargs: int) -> None:
            t = time.perf_counter()
            inner(**kwargs)
            spent[0] += time.perf_counter() - t

        world._step_sim = timed_step
        n_ticks = max(1, round(seconds / cfg.world.control_dt_s))
        t0 = time.perf_counter()
        for _ in range(n_ticks):
            world.measure()
            world.step_control()
        wall = time.perf_counter() - t0
        n_steps = n_ticks * cfg.world.steps_per_control
        standing = not world.measure().fallen
    finally:
        world.close()
    bare = n_steps / spent[0]
    loop = n_steps / wall
    return {
        "physics_hz": cfg.world.physics_hz,
        "solver_iterations": cfg.world.solver_iterations,
        "simulated_s": n_steps / cfg.world.physics_hz,
        "still_standing": standing,
        "bare_steps_per_s": round(bare, 1),
        "loop_steps_per_s": round(loop, 1),
        "loop_over_bare": round(loop / bare, 3),
        "realtime_factor": round(loop / cfg.world.physics_hz, 2),
        "kernel_us_per_step": round(measure_kernel_us_per_step(cfg.pneumatics, cfg.world.physics_dt_s), 3),
        "step_us": round(1e6 * spent[0] / n_steps, 2),
        "loop_us": round(1e6 * wall / n_steps, 2),
    }


def print_report(result: dict[str, Any], as_json: bool) -> None:
    """Print a benchmark's figures, one per line; with as_json the last line is the JSON object."""
    for k, v in result.items():
        print(f"{k:>24}: {v}")
    if as_json:
        print(json.dumps(result, sort_keys=True))


def main(what: str, cfg: RunConfig, seconds: float, as_json: bool) -> int:
    """Run one named benchmark and print its figures."""
    if what == "sim":
        print_report(bench_sim(cfg, seconds), as_json)
        return 0
    raise ValueError(f"unknown benchmark {what!r}")
