"""The pre-evolved balance network (paper 2.5): its standing trial, its evolution, its check.

A balance trial uses the trial protocol's conditions (push size and direction, stance width) but
never starts the walk: the robot is lowered, the balancer alone holds the standing pose, the push
hits it at push_time_s, and the trial lasts duration_s. The balancer is evolved with the project's
own GA operators (segregation and the paper's point mutation) on a single chromosome. Its trials
run in worker/simulate.py's LocalPool (local processes each holding one World, or this process).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from demewalk.common.config import RunConfig
from demewalk.common.config.controller import BALANCER_FILE
from demewalk.common.ga_ops import mutate_weight
from demewalk.common.networks import TOPO_BALANCE, make_topologies, save_network
from demewalk.common.robot import joints_to_actuators
from demewalk.worker.conditions import push, set_condition, trial_condition
from demewalk.worker.controller import balance_deviation
from demewalk.worker.simulate import LocalPool
from demewalk.worker.world import World

Vec = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class BalanceTrial:
    """Outcome of one standing trial: time upright (s) and the mean torso tilt error (rad)."""

    seed: int
    survived_s: float
    fell: bool
    mean_abs_pitch_rad: float


def balance_trial(
    world: World, cfg: RunConfig, weights: Vec | None, seed: int, duration_s: float
) -> BalanceTrial:
    """Stand for duration_s (s) under the balancer (or the fixed pose when weights is None)."""
    cond = trial_condition(cfg, seed)
    from demewalk.common.trajectories import standing_pose

    topo = make_topologies(cfg.network)[TOPO_BALANCE]
    q0 = standing_pose(cfg.trajectory, width_offset_m=cond.width_offset_m)
    a0 = joints_to_actuators(q0)
    set_condition(world, cond)  # the drawn floor, payload and latency, if any
    world.rebuild()
    world.place(q0, height_m=cfg.trial.drop_height_m)
    world.set_command(a0)
    world.lower(cfg.trial.lower_speed_m_s, cfg.trial.release_s)
    dt = cfg.world.control_dt_s
    push_tick = round(cfg.trial.push_time_s / dt)
    n_ticks = round(duration_s / dt)
    pitch_sum, counted = 0.0, 0
    for i in range(n_ticks):
        if i == push_tick:
            push(world, cfg, cond)
        m = world.measure()
        if not world.lowering:
            if m.fallen:
                return BalanceTrial(seed, i * dt, True, pitch_sum / max(1, counted))
            pitch_sum += abs(m.torso_rpy[1])
            counted += 1
        cmd = a0 if weights is None else a0 + balance_deviation(topo, weights, m.inputs)
        world.set_command(cmd)
        world.step_control()
    return BalanceTrial(seed, duration_s, False, pitch_sum / max(1, counted))


def check_seeds(root: int, n: int) -> tuple[int, ...]:
    """Seeds of the check's trials, independent of those used while evolving."""
    seq = np.random.SeedSequence(root, spawn_key=(7,))
    return tuple(int(s) for s in seq.generate_state(n, dtype=np.uint64) >> np.uint64(1))


def _fitness(trials: list[BalanceTrial], duration_s: float) -> float:
    # Time upright dominates; a small tilt penalty breaks ties among survivors.
    return float(np.mean([t.survived_s / duration_s - 0.5 * t.mean_abs_pitch_rad for t in trials]))


@dataclass(frozen=True, slots=True)
class _Stand:
    """A pool process's state: the config and the one World its balance trials run in."""

    cfg: RunConfig
    world: World

    def close(self) -> None:
        self.world.close()


def _stand(cfg: RunConfig) -> _Stand:
    return _Stand(cfg, World(cfg.world, cfg.pneumatics))


def _balance_trials(stand: _Stand, task: tuple[Vec | None, tuple[int, ...], float]) -> list[BalanceTrial]:
    """The standing trials of one weight vector (None: the fixed pose) on seeds, each duration_s (s) long."""
    weights, seeds, duration_s = task
    return [balance_trial(stand.world, stand.cfg, weights, s, duration_s) for s in seeds]


def _pool(cfg: RunConfig, processes: int) -> LocalPool[_Stand]:
    """processes local processes for the balance trials; one (or fewer) is this process."""
    return LocalPool(_stand, cfg, processes, in_process=processes <= 1)


def evolve_balancer(
    cfg: RunConfig,
    *,
    generations: int,
    population: int,
    trials: int,
    duration_s: float,
    seed: int,
    processes: int = 1,
    progress: Callable[[int, float, float], None] | None = None,
    checkpoint: Callable[[Vec, list[dict[str, float]]], None] | None = None,
    start: Vec | None = None,
) -> tuple[Vec, list[dict[str, float]]]:
    """Evolve the balance network from all-zero weights (or `start`); returns the final elite and the history.

    Every generation all individuals meet the same, fresh pushes; the best half breed (a copy of
    one parent's single chromosome, then the paper's point mutation one to five times) and the
    generation's best is kept unchanged, so it is re-tried on new pushes every generation.
    checkpoint(elite, history) is called after each generation, so a stopped evolution keeps its work.
    """
    topo = make_topologies(cfg.network)[TOPO_BALANCE]
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1,)))
    pop = [np.zeros(topo.n_weights) if start is None else np.array(start, dtype=np.float64)
           for _ in range(population)]
    for g in pop[1:]:
        _mutate_in_place(g, rng, cfg, passes=3)
    history: list[dict[str, float]] = []
    with _pool(cfg, processes) as pool:
        for gen in range(generations):
            seeds = tuple(int(s) for s in rng.integers(0, 2**62, size=trials))
            results = pool.map(_balance_trials, [(w, seeds, duration_s) for w in pop])
            fits = np.array([_fitness(r, duration_s) for r in results])
            order = np.argsort(-fits, kind="stable")
            survival = float(np.mean([not t.fell for t in results[order[0]]]))
            history.append({"generation": gen, "best": float(fits[order[0]]), "mean": float(fits.mean()),
                            "best_survival": survival})
            if progress:
                progress(gen, float(fits[order[0]]), survival)
            parents = [pop[i] for i in order[: max(2, population // 2)]]
            elite = pop[order[0]].copy()
            if checkpoint:
                checkpoint(elite, history)
            pop = [elite]
            while len(pop) < population:
                child = parents[int(rng.integers(len(parents)))].copy()
                _mutate_in_place(child, rng, cfg, passes=1 + int(rng.integers(5)))
                pop.append(child)
    return pop[0], history


def _mutate_in_place(w: Vec, rng: np.random.Generator, cfg: RunConfig, passes: int) -> None:
    ev = cfg.evolution
    for _ in range(passes):
        i = int(rng.integers(w.size))
        w[i] = mutate_weight(float(w[i]), rng, flip_rate=ev.flip_rate, r_low=ev.r_low, r_high=ev.r_high,
                             zero_halfwidth=ev.zero_halfwidth)


def check_balancer(
    cfg: RunConfig, weights: Vec, *, trials: int, duration_s: float, seed: int, processes: int = 1
) -> dict[str, Any]:
    """Survival rate over seeded pushes, with the balancer and with the fixed standing pose."""
    seeds = check_seeds(seed, trials)
    chunks = [seeds[i::max(1, processes)] for i in range(max(1, processes))]
    tasks = [(weights, c, duration_s) for c in chunks] + [(None, c, duration_s) for c in chunks]
    with _pool(cfg, processes) as pool:
        done = pool.map(_balance_trials, tasks)
    with_net = [t for r in done[: len(chunks)] for t in r]
    fixed = [t for r in done[len(chunks):] for t in r]
    return {
        "trials": trials,
        "duration_s": duration_s,
        "push_impulse_n_s": [cfg.trial.push_impulse_min_n_s, cfg.trial.push_impulse_max_n_s],
        "survival": sum(not t.fell for t in with_net) / trials,
        "survival_fixed_pose": sum(not t.fell for t in fixed) / trials,
        "mean_survived_s": float(np.mean([t.survived_s for t in with_net])),
        "mean_survived_fixed_s": float(np.mean([t.survived_s for t in fixed])),
    }


def write_balancer(cfg: RunConfig, weights: Vec, meta: dict[str, Any], path: Path = BALANCER_FILE) -> None:
    """Write the balance network file and, beside it, how it was made."""
    path.parent.mkdir(parents=True, exist_ok=True)
    save_network(path, make_topologies(cfg.network)[TOPO_BALANCE], weights)
    meta = {**meta, "config": cfg.model_dump(mode="json")}
    path.with_suffix(".meta.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
