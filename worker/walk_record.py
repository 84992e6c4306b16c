"""Recording one trial's walk for pictures: the robot's pose at every control tick, and its result.

During TrialRunner.run_trial a tick hook keeps the robot's pose (base pose and true joint angles
read from the simulation), the network in control and the running score at every 10 ms control
tick; after a fall the world is simulated on a little, so the fall shows. The hook only reads the
world, so the recorded trial is the scored one. worker/render.py draws the frames from these poses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from demewalk.common.config import RunConfig
from demewalk.common.deme_tests import DemeTest
from demewalk.common.messages import TrialResult
from demewalk.common.robot import N_JOINTS
from demewalk.common.schedule import Schedule
from demewalk.worker.controller import Controller
from demewalk.worker.picture import RenderError
from demewalk.worker.scoring import ScoreAccumulator
from demewalk.worker.trial import TrialRunner
from demewalk.worker.world import Measurement, World

#: After a fall the world is simulated on (last command held) this long (s), so the fall shows.
DEFAULT_TAIL_S: Final = 0.5
JOINTS: Final = list(range(N_JOINTS))


@dataclass(frozen=True, slots=True)
class Pose:
    """The robot at one control tick and what its frame says (m, quaternion xyzw, rad, s)."""

    time_s: float  # walk time
    base_pos: tuple[float, float, float]
    base_orn: tuple[float, float, float, float]
    q: tuple[float, ...]
    network: str  # "step-off 2", "walk-right 7", "balance", "inhibited", "fallen"
    score: float  # the trial's score so far


@dataclass(frozen=True, slots=True)
class WalkRecord:
    """A recorded trial: one pose per 10 ms tick (plus the tail after a fall) and its result."""

    deme: int
    seed: int
    control_dt_s: float
    urdf: str  # the robot drawn
    poses: tuple[Pose, ...]
    result: TrialResult


def network_label(schedule: Schedule, test: DemeTest, t_s: float) -> str:
    """The network in primary control at walk time t_s (s), as people read it: "walk-right 7"."""
    if test.after == "inhibited" and t_s >= test.control_end_s - 1e-9:
        return "inhibited"
    k = schedule.slice_index(t_s)
    if not 0 <= k < schedule.n_slices:
        return "balance"
    chromosome, topology = schedule.slices[k]
    return f"{topology.replace('_', '-')} {chromosome}"


def _pose_of(world: World, t_s: float, network: str, score: float) -> Pose:
    c = world.client
    pos, orn = c.getBasePositionAndOrientation(world.robot)
    q = tuple(float(s[0]) for s in c.getJointStates(world.robot, JOINTS))
    return Pose(t_s, (pos[0], pos[1], pos[2]), (orn[0], orn[1], orn[2], orn[3]), q, network, score)


class WalkRecorder:
    """The tick hook: keeps a Pose per tick and mirrors the trial's score as it accumulates."""

    def __init__(self, world: World, cfg: RunConfig, test: DemeTest) -> None:
        self.world, self.test = world, test
        self.schedule = Schedule(cfg.trajectory)
        self.score = ScoreAccumulator(cfg.score)
        self.poses: list[Pose] = []
        self._com0: npt.NDArray[np.float64] | None = None

    def __call__(self, t_s: float, m: Measurement, ctrl: Controller) -> None:
        # The same sums as TrialRunner.run_trial: the score shown at tick t covers the ticks before
        # it, so the last frame's score is the trial's total.
        if self._com0 is None:
            self._com0 = m.com - ctrl.walk.com(0.0)
        running = self.score.finish(round(t_s, 9))[1]
        self.poses.append(_pose_of(self.world, t_s, network_label(self.schedule, self.test, t_s), running))
        if not m.fallen and t_s < self.test.end_s - 1e-9:
            self.score.add_tick(m.torso_rpy, m.com, self._com0, ctrl.walk.com(t_s), m.torso_pos, m.feet_centre, m.q,
                                ctrl.walk.joints(t_s))


def record_walk(
    runner: TrialRunner,
    genome: npt.NDArray[np.float32],
    deme: int,
    seed: int,
    tail_s: float = DEFAULT_TAIL_S,
) -> WalkRecord:
    """Run one trial of genome on a deme's test and record it; after a fall, tail_s (s) more."""
    if not 0 <= deme < len(runner.tests):
        raise RenderError(f"deme {deme} is outside the ladder 0..{len(runner.tests) - 1}")
    test = runner.tests[deme]
    rec = WalkRecorder(runner.world, runner.cfg, test)
    result = runner.run_trial(genome, test, seed, on_tick=rec)
    world, dt = runner.world, runner.cfg.world.control_dt_s
    if not rec.poses:
        # It fell before the walk, so no tick was recorded: show where the pre-walk phase ended.
        world.restore_snapshot(runner.prewalk(seed).snapshot)
        rec.poses.append(_pose_of(world, 0.0, "fell before the walk", result.total))
    if result.fell:
        last = rec.poses[-1]
        for k in range(1, round(tail_s / dt) + 1):
            world.step_control()  # the last command stays in force while the robot goes down
            pose = _pose_of(world, round(last.time_s + k * dt, 9), "fallen", result.total)
            if not all(math.isfinite(v) for v in pose.base_pos):
                break
            rec.poses.append(pose)
    return WalkRecord(deme, seed, dt, str(runner.cfg.world.urdf), tuple(rec.poses), result)
