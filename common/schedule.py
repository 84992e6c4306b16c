"""Which network controls the robot when (paper 2.4-2.5): one table of 100 ms slices.

The default walk has 34 slices driven by 22 evolved networks (chromosomes):

    slices  0-3   chromosomes  0-3   step_off     lean left before the first step
    slices  4-9   chromosomes  4-9   walk_right   right half step, accelerating
    slices 10-15  chromosomes 10-15  walk_left    left full step
    slices 16-21  chromosomes 10-15  walk_right   right full step (same six networks, mirrored)
    slices 22-27  chromosomes 10-15  walk_left    left full step
    slices 28-33  chromosomes 16-21  walk_right   right half step, decelerating

A longer middle (TrajectoryConfig.n_middle_steps, odd) repeats the six middle networks,
alternating walk_left, walk_right, ..., walk_left. The pre-evolved balance network (chromosome
BALANCE = -1, not part of the genome) controls before and after the walk. A linear cross-fade of
crossfade_s straddles every hand-over, including balance -> first step-off and last -> balance:
from crossfade_s / 2 before the boundary to crossfade_s / 2 after it the earlier network's weight
falls 1 -> 0 while the next one's rises 0 -> 1. Times are seconds from the start of the walk.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Final, NamedTuple

from demewalk.common.networks import (
    TOPO_BALANCE,
    TOPO_STEP_OFF,
    TOPO_WALK_LEFT,
    TOPO_WALK_RIGHT,
    TOPOLOGY_NAMES,
)

if TYPE_CHECKING:
    from demewalk.common.config.controller import TrajectoryConfig

#: The chromosome index that stands for the pre-evolved balance network.
BALANCE: Final = -1

# Topologies that may share one chromosome's weights: a network and its mirror image.
_WEIGHT_FAMILY: Final = {TOPO_STEP_OFF: "step_off", TOPO_WALK_RIGHT: "walk", TOPO_WALK_LEFT: "walk"}


class ScheduleError(ValueError):
    """A slice table that does not fit the walk or mixes incompatible topologies."""


class Slice(NamedTuple):
    """One 100 ms slice: the chromosome whose weights run it and how they are connected."""

    chromosome: int
    topology: str


class BlendPart(NamedTuple):
    """One network's share of the control at an instant (weights of a blend sum to 1)."""

    chromosome: int
    topology: str
    weight: float


def default_slices(traj_cfg: TrajectoryConfig) -> tuple[Slice, ...]:
    """The paper's slice table, sized by the config's step-off, step and middle-step counts."""
    n_off, n_step = traj_cfg.step_off_slices, traj_cfg.step_slices
    step_off = [Slice(c, TOPO_STEP_OFF) for c in range(n_off)]
    first = n_off
    middle = first + n_step
    last = middle + n_step
    accelerate = [Slice(first + i, TOPO_WALK_RIGHT) for i in range(n_step)]
    coast: list[Slice] = []
    for k in range(traj_cfg.n_middle_steps):
        # Middle steps alternate from the left leg: even k is a left step.
        topo = TOPO_WALK_LEFT if k % 2 == 0 else TOPO_WALK_RIGHT
        coast += [Slice(middle + i, topo) for i in range(n_step)]
    decelerate = [Slice(last + i, TOPO_WALK_RIGHT) for i in range(n_step)]
    return tuple(step_off + accelerate + coast + decelerate)


class Schedule:
    """The slice table of one walk and the cross-faded blend of networks at any time."""

    def __init__(self, traj_cfg: TrajectoryConfig, slices: Sequence[tuple[int, str]] | None = None):
        self.slice_s: float = traj_cfg.slice_s
        self.crossfade_s: float = traj_cfg.crossfade_s
        self.walk_duration_s: float = traj_cfg.duration_s
        table = default_slices(traj_cfg) if slices is None else tuple(Slice(*s) for s in slices)
        self.slices: tuple[Slice, ...] = table
        self.n_slices: int = len(table)
        self._validate()
        self.n_chromosomes: int = 1 + max(s.chromosome for s in table)

    def _validate(self) -> None:
        covered = self.n_slices * self.slice_s
        if abs(covered - self.walk_duration_s) > 1e-9:
            raise ScheduleError(
                f"{self.n_slices} slices of {self.slice_s} s cover {covered:g} s but the walk "
                f"lasts {self.walk_duration_s:g} s ({round(self.walk_duration_s / self.slice_s)} "
                "slices)"
            )
        family: dict[int, str] = {}
        for i, (chrom, topo) in enumerate(self.slices):
            if topo not in TOPOLOGY_NAMES or topo == TOPO_BALANCE:
                raise ScheduleError(f"slice {i}: topology {topo!r} is not an evolved one "
                                    f"({TOPO_STEP_OFF}, {TOPO_WALK_RIGHT}, {TOPO_WALK_LEFT})")
            if chrom < 0:
                raise ScheduleError(f"slice {i}: chromosome {chrom} is negative")
            fam = _WEIGHT_FAMILY[topo]
            if family.setdefault(chrom, fam) != fam:
                raise ScheduleError(f"slice {i}: chromosome {chrom} is used both as "
                                    f"{family[chrom]} and as {topo}; their weights differ in size")
        missing = sorted(set(range(max(family) + 1)) - set(family))
        if missing:
            raise ScheduleError(f"chromosomes {missing} are never used by the slice table")

    def chromosome_topology(self, chromosome: int) -> str:
        """The topology a chromosome is first connected as (its size is the same in every use)."""
        for s in self.slices:
            if s.chromosome == chromosome:
                return s.topology
        raise KeyError(f"chromosome {chromosome} is not in the schedule")

    def _part(self, segment: int) -> tuple[int, str]:
        """Slice `segment` as (chromosome, topology); balance before and after the walk."""
        if 0 <= segment < self.n_slices:
            return self.slices[segment]
        return BALANCE, TOPO_BALANCE

    def slice_index(self, t_s: float) -> int:
        """Slice in primary control at t_s: -1 before the walk, n_slices after it."""
        # The small tolerance keeps 0.3 / 0.1 = 2.9999999999999996 in slice 3.
        k = math.floor(t_s / self.slice_s + 1e-9)
        return min(max(k, -1), self.n_slices)

    def blend(self, t_s: float) -> tuple[BlendPart, ...]:
        """The networks in control at t_s (s) with weights summing to 1; one or two parts."""
        half = self.crossfade_s / 2
        k = min(max(round(t_s / self.slice_s), 0), self.n_slices)
        offset = t_s - k * self.slice_s
        if half > 0.0 and abs(offset) < half:
            rise = (offset + half) / self.crossfade_s  # 0 -> 1 across the fade
            before, after = self._part(k - 1), self._part(k)
            return (BlendPart(*before, 1.0 - rise), BlendPart(*after, rise))
        return (BlendPart(*self._part(self.slice_index(t_s)), 1.0),)
