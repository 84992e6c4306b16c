"""The randomised conditions of one trial (paper 2.4), all drawn from its seed, and how they enter the world.

A trial's condition is its push (size and direction), its stance width offset and, when the
config's trial fields ask for them, its floor friction, torso payload and control latency. The
walking trials (worker/trial.py) and the balancer's standing trials (worker/balancer.py) draw
them the same way, and put them into a World the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from demewalk.common.config import RunConfig
from demewalk.worker.world import World


@dataclass(frozen=True, slots=True)
class TrialCondition:
    """The randomised conditions of one trial, all drawn from its seed."""

    seed: int
    push_impulse_n_s: float
    push_direction_rad: float
    width_offset_m: float
    attempt: int = 0
    #: Combined floor friction coefficient (ground x foot); None: the world's fixed friction.
    friction: float | None = None
    payload_kg: float = 0.0  # added to the torso, kg
    latency_steps: int = 0  # control latency, whole physics steps


def trial_condition(cfg: RunConfig, seed: int, attempt: int = 0) -> TrialCondition:
    """The conditions of the trial with this seed: push size and direction, stance width offset,
    and (trial.friction_*, payload_kg_*, latency_s_*) the floor friction, torso payload and latency.

    attempt > 0 draws a fresh condition from the same seed (see PREWALK_ATTEMPTS). The floor, payload
    and latency come from three uniforms drawn after the others, always, so neither the older draws
    nor each other depend on which ranges are set; each is uniform on its [min, max].
    """
    t = cfg.trial
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(attempt,)))
    impulse = float(rng.uniform(t.push_impulse_min_n_s, t.push_impulse_max_n_s))
    direction = float(rng.uniform(-math.pi, math.pi))
    width = float(rng.uniform(-t.foot_spacing_range_m, t.foot_spacing_range_m))
    u_floor, u_payload, u_latency = (float(u) for u in rng.random(3))
    friction = None
    if t.friction_min is not None and t.friction_max is not None:
        friction = t.friction_min + (t.friction_max - t.friction_min) * u_floor
    payload = t.payload_kg_min + (t.payload_kg_max - t.payload_kg_min) * u_payload if t.draws_payload else 0.0
    latency = 0
    if t.draws_latency:
        latency_s = t.latency_s_min + (t.latency_s_max - t.latency_s_min) * u_latency
        latency = round(latency_s * cfg.world.physics_hz)
    return TrialCondition(seed, impulse, direction, width, attempt, friction, payload, latency)


def set_condition(world: World, cond: TrialCondition) -> None:
    """Put a condition's floor friction, torso payload and control latency into the world (before a
    trial's rebuild or restore; the world keeps them across both)."""
    world.set_trial_physics(cond.friction, cond.payload_kg, cond.latency_steps)


def noise_seed(seed: int, attempt: int, phase: int) -> np.random.SeedSequence:
    """The sensor-noise stream of one phase (1: before the walk, 2: the walk) of a trial."""
    return np.random.SeedSequence(seed, spawn_key=(attempt, phase))


def push(world: World, cfg: RunConfig, cond: TrialCondition) -> None:
    """Start the condition's push: its impulse (N s) spread over push_duration_s, horizontally."""
    f = cond.push_impulse_n_s / cfg.trial.push_duration_s
    d = cond.push_direction_rad
    world.push(np.array([f * math.cos(d), f * math.sin(d), 0.0]), cfg.trial.push_duration_s)
