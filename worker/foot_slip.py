"""How far the stance feet slide on the floor during a walk: a measure of a trial, not part of its score.

The paper suspects its walker of relying on "certain foot contacts with the floor" that are not
accurately simulated, and names dragged feet; this makes that a figure (issue 28). What is measured,
in metres:

- At every control tick (10 ms) of the walk, each foot that presses on the floor has a contact patch:
  the mean of its contact points with the plane that carry a normal force (PyBullet's positionOnA,
  on the foot; Bullet also lists points a few millimetres apart, which a hovering foot has).
- For a foot that touched at the previous tick and touches at this one, its slip over the tick is
  the horizontal distance moved by the point of the foot that was the previous tick's patch centre,
  carried with the foot as the rigid body it is. A foot that rolls or pivots about its contact does
  not move that point; one that slides does. Vertical motion (settling, lifting) is not counted.
- A stance phase is a run of consecutive ticks in which one foot presses on the floor; its slip is the sum of its
  ticks' slips. A contact of a single tick slides nothing measurable and is not a stance phase.

The meter only reads the world (contact points and link frames), so a trial measured with it is
bit for bit the trial without it (run_trial's on_tick path, which a test holds equal to the compiled
one). It is a TrialRunner.run_trial hook; measure_trial() runs one trial with it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from demewalk.common.robot import FOOT_LINK_INDICES
from demewalk.worker.bullet import pb

if TYPE_CHECKING:
    from demewalk.common.deme_tests import DemeTest
    from demewalk.common.messages import TrialResult
    from demewalk.worker.controller import Controller
    from demewalk.worker.trial import TrialRunner
    from demewalk.worker.world import Measurement, World

Vec = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Stance:
    """One stance phase of one foot: walk times (s) of its first and last tick in contact, slip (m)."""

    foot: int  # 0 left, 1 right (common.robot.FOOT_LINKS order)
    start_s: float
    end_s: float
    slip_m: float


@dataclass(frozen=True, slots=True)
class FootSlip:
    """The stance phases of one trial's walk and how far each foot slid in them (m)."""

    stances: tuple[Stance, ...]

    @property
    def total_m(self) -> float:
        """Slip of both feet summed over the walk (m)."""
        return float(sum(s.slip_m for s in self.stances))

    @property
    def max_stance_m(self) -> float:
        """The largest slip of one stance phase (m); 0 without any."""
        return max((s.slip_m for s in self.stances), default=0.0)

    @property
    def mean_stance_m(self) -> float:
        """The mean slip per stance phase (m); 0 without any."""
        return self.total_m / len(self.stances) if self.stances else 0.0

    def summary(self) -> dict[str, float | int]:
        """The figures of the trial table and the JSON outputs."""
        return {"total_m": self.total_m, "max_stance_m": self.max_stance_m, "mean_stance_m": self.mean_stance_m,
                "stances": len(self.stances)}


class FootSlipMeter:
    """A run_trial on_tick hook that measures the stance feet's slip (module docstring) in a world."""

    def __init__(self, world: World) -> None:
        self.world = world
        n = len(FOOT_LINK_INDICES)
        self._local: list[tuple[float, float, float] | None] = [None] * n  # last patch centre, foot frame
        self._centre: list[Vec | None] = [None] * n  # ... and in the world frame
        self._open: list[tuple[float, float, float, int] | None] = [None] * n  # start s, last s, slip m, ticks
        self._done: list[Stance] = []

    def __call__(self, t_s: float, m: Measurement, ctrl: Controller) -> None:
        w = self.world
        cid = w.client._client
        points = pb.getContactPoints(bodyA=w.robot, bodyB=w.plane, physicsClientId=cid)
        for f, link in enumerate(FOOT_LINK_INDICES):
            # Only points that bear load: Bullet also reports points up to its contact margin away.
            on = [pt[5] for pt in points if pt[3] == link and pt[9] > 0.0]
            if not on:
                self._close(f)
                continue
            state = pb.getLinkState(w.robot, link, physicsClientId=cid)
            pos, orn = state[4], state[5]  # the link frame, which moves with the foot
            slip = 0.0
            local = self._local[f]
            centre0 = self._centre[f]
            if local is not None and centre0 is not None:
                moved = np.array(pb.multiplyTransforms(pos, orn, local, (0.0, 0.0, 0.0, 1.0))[0])
                slip = math.hypot(moved[0] - centre0[0], moved[1] - centre0[1])
            centre = np.mean(np.array(on), axis=0)
            inv_pos, inv_orn = pb.invertTransform(pos, orn)
            self._local[f] = tuple(pb.multiplyTransforms(inv_pos, inv_orn, centre.tolist(), (0.0, 0.0, 0.0, 1.0))[0])
            self._centre[f] = centre
            opened = self._open[f]
            self._open[f] = (t_s, t_s, 0.0, 1) if opened is None else (opened[0], t_s, opened[2] + slip, opened[3] + 1)

    def _close(self, f: int) -> None:
        opened = self._open[f]
        if opened is not None and opened[3] >= 2:
            self._done.append(Stance(f, round(opened[0], 9), round(opened[1], 9), opened[2]))
        self._open[f], self._local[f], self._centre[f] = None, None, None

    def finish(self) -> FootSlip:
        """The stance phases measured, those still open at the walk's end included, by start time."""
        for f in range(len(FOOT_LINK_INDICES)):
            self._close(f)
        return FootSlip(tuple(sorted(self._done, key=lambda s: (s.start_s, s.foot))))


def measure_trial(runner: TrialRunner, genome: npt.NDArray[np.float32], test: DemeTest,
                  seed: int) -> tuple[TrialResult, FootSlip]:
    """One trial of runner.run_trial() with its stance feet's slip measured (the same result as without)."""
    meter = FootSlipMeter(runner.world)
    result = runner.run_trial(genome, test, seed, on_tick=meter)
    return result, meter.finish()
