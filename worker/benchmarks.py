"""Speed figures of the simulation, printed by `demewalk bench sim`.

The bare figure is the time spent inside stepSimulation while the robot stands under actuator
control, measured in the same run as the full loop, so both see the same contacts and states. When
World.step() runs its compiled loop (worker/native_loop.py), that loop times its own stepSimulation
calls (the C command and its submit, without pybullet's Python wrapper).
"""

from __future__ import annotations

import json
import time
from typing import Any

from demewalk.common.config import RunConfig
from demewalk.common.robot import joints_to_actuators
from demewalk.common.trajectories import standing_pose
from demewalk.worker.actuators import measure_kernel_us_per_step
from demewalk.worker.world import World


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
        native = world.native_timer()
        if native is not None:
            native.time_steps(True)
        n_ticks = max(1, round(seconds / cfg.world.control_dt_s))
        t0 = time.perf_counter()
        for _ in range(n_ticks):
            world.measure()
            world.step_control()
        wall = time.perf_counter() - t0
        if native is not None:
            spent[0] += native.step_time_s
            native.time_steps(False)
        n_steps = n_ticks * cfg.world.steps_per_control
        standing = not world.measure().fallen
        native_used = world.native_loop
    finally:
        world.close()
    bare = n_steps / spent[0]
    loop = n_steps / wall
    return {
        "physics_hz": cfg.world.physics_hz,
        "native_loop": native_used,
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


def bench_eval(cfg: RunConfig, demes: tuple[int, ...] = (0, 8, 18), repeats: int = 5) -> dict[str, Any]:
    """Evaluations per second of a zero genome per deme, with the pre-walk cache warm.

    eval_over_test_sim is an evaluation's wall time over that of simulating its test alone (the
    walk loops of its five trials); prewalk costs are per evaluation, cold cache against warm.
    physics_share is the share of an evaluation's wall time spent in whole physics steps (actuator
    kernel, torques, stepSimulation, joint read), step_share that in stepSimulation alone.
    speedup_over_python_tick times the same job, in turn, with the control tick in Python (the
    physics block still compiled) and in compiled code, and divides the CPU time (process time) the
    one took by that of the other: on a shared machine wall time also counts the waits for a core,
    which other work decides. speedup_over_before does the same against the Python tick with every
    restore rebuilding the world (the code before the compiled tick and the kept-body restore). native_loop and
    native_tick say which paths ran; without the compiled tick the Python one is timed twice and
    the speedup is about 1.
    """
    from demewalk.common.messages import EvalJob
    from demewalk.common.seeding import trial_seeds
    from demewalk.worker.trial import TrialRunner

    out: dict[str, Any] = {"evals_per_s": {}, "eval_over_test_sim": {}, "prewalk_cost_s": {},
                           "physics_share": {}, "step_share_by_deme": {}, "speedup_over_python_tick": {},
                           "python_tick_evals_per_s": {}, "speedup_over_before": {}}
    step_time = [0.0]
    with TrialRunner(cfg) as runner:
        inner = runner.world._step_sim

        def timed_step(**kwargs: int) -> None:
            t = time.perf_counter()
            inner(**kwargs)
            step_time[0] += time.perf_counter() - t

        runner.world._step_sim = timed_step
        native = runner.world.native_timer()
        zero = runner.layout.to_bytes(runner.layout.zeros())
        for deme in demes:
            seeds = trial_seeds(cfg.seed, 0, deme, 0, common_random_numbers=True, n=cfg.trial.n_trials)
            job = EvalJob(run_id="bench", job_id=f"bench:{deme}", generation=0, deme=deme, genome=zero,
                          trial_seeds=seeds, config_digest=cfg.digest())
            t = time.perf_counter()
            runner.evaluate(job)  # cold: simulates the five pre-walk phases
            cold = time.perf_counter() - t
            # The variants alternate over the repeats, so that all see the same load on the machine:
            # the Python tick with rebuilding restores (as before this change), the Python tick, the compiled.
            variants = ((False, False), (False, True), (True, True))
            warm = {True: 0.0, False: 0.0}
            walk = restore = physics = steps = 0.0
            cpu = dict.fromkeys(variants, 0.0)
            for _ in range(repeats):
                for compiled, reuse in variants:
                    runner.native_tick, runner.world.reuse_bodies = compiled, reuse
                    runner.timing = dict.fromkeys(runner.timing, 0.0)
                    step_time[0] = 0.0
                    if native is not None:
                        native.time_steps(True)
                    t, c = time.perf_counter(), time.process_time()
                    runner.evaluate(job)
                    spent = time.perf_counter() - t
                    cpu[compiled, reuse] += time.process_time() - c
                    if reuse:
                        warm[compiled] += spent
                    if compiled:
                        walk += runner.timing["walk_s"]
                        restore += runner.timing["restore_s"]
                        steps += step_time[0] + (native.step_time_s if native is not None else 0.0)
                        physics += native.physics_time_s if native is not None else 0.0
                    if native is not None:
                        native.time_steps(False)
            runner.native_tick = runner.world.reuse_bodies = True
            d = str(deme)
            per_eval = warm[True] / repeats
            out["evals_per_s"][d] = round(1.0 / per_eval, 3)
            out["python_tick_evals_per_s"][d] = round(repeats / warm[False], 3)
            out["speedup_over_python_tick"][d] = round(cpu[False, True] / cpu[True, True], 3)
            out["speedup_over_before"][d] = round(cpu[False, False] / cpu[True, True], 3)
            out["eval_over_test_sim"][d] = round(warm[True] / walk, 3)
            out["prewalk_cost_s"][d] = {"uncached": round(cold - per_eval, 4), "cached": round(restore / repeats, 4)}
            out["physics_share"][d] = round(physics / warm[True], 3) if native is not None else None
            out["step_share_by_deme"][d] = round(steps / warm[True], 3)
        out["native_loop"] = runner.world.native_loop
        out["native_tick"] = runner.native_walks > 0
    shares = out["step_share_by_deme"].values()
    out["step_share"] = round(sum(shares) / len(shares), 3)
    out["eval_over_test_sim_worst"] = max(out["eval_over_test_sim"].values())
    out["eval_over_test_sim"] = out["eval_over_test_sim_worst"]
    return out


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
    if what == "eval":
        print_report(bench_eval(cfg), as_json)
        return 0
    raise ValueError(f"unknown benchmark {what!r}")
