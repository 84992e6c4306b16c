"""Config of the controller: suggested trajectories (and the network schedule's timing) and networks.

Defaults follow Palmer & Miller 2.3-2.5: a 0.4 s step-off, five 0.6 s steps (a right half step,
left, right, left full steps, a right half step), 100 ms network slices with 50 ms cross-fades,
and about 1.2 m of forward travel of the centre of mass.
"""

from __future__ import annotations

import json
import math

from pydantic import Field, model_validator

from demewalk.common.config.base import Section
from demewalk.common.config.world import shipped_robot_intact
from demewalk.common.kinematics import KinematicsError
from demewalk.common.resources import BALANCER_FILE  # the shipped pre-evolved balance network
from demewalk.common.trajectories import check_walk

# Durations must be whole numbers of slices; this absorbs float noise such as 0.6 / 0.1.
_SLICE_TOLERANCE = 1e-9


def _whole_slices(duration_s: float, slice_s: float) -> int | None:
    """Number of slices in duration_s, or None if it is not a whole number."""
    n = duration_s / slice_s
    k = round(n)
    return k if k >= 1 and abs(n - k) < _SLICE_TOLERANCE * max(1.0, n) else None


class TrajectoryConfig(Section):
    """The suggested walk: steps, timing, centre-of-mass path, and the network slices over it.

    The walk is a step-off, a right half step, n_middle_steps full steps alternating left, right,
    left, ... and a final right half step. n_middle_steps must be odd: the middle steps start and
    end with the left leg so that both half steps are of the right leg, as in the paper.
    """

    step_off_s: float = Field(default=0.4, gt=0.0, le=5.0, description="lean left before the first step")
    step_s: float = Field(default=0.6, gt=0.0, le=5.0, description="duration of every step, half or full")
    n_middle_steps: int = Field(default=3, ge=1, le=99, description="full steps between the half steps; odd")
    step_length_m: float = Field(
        default=0.3, gt=0.0, le=0.6,
        description="distance between the feet at double support; the COM travels (n_middle+1) times it",
    )
    swing_clearance_m: float = Field(default=0.05, ge=0.0, le=0.2, description="peak lift of the swing ankle")
    stand_knee_rad: float = Field(
        default=0.5, gt=0.0, le=1.5,
        description="knee bend of the standing pose; hip pitch -k/2 and ankle pitch -k/2 keep it upright",
    )
    sway_m: float = Field(
        default=0.05, ge=0.0, le=0.12,
        description="lateral COM shift towards the stance foot at each lift-off (and in the step-off)",
    )
    slice_s: float = Field(default=0.1, gt=0.0, le=1.0, description="control period of one network")
    crossfade_s: float = Field(default=0.05, ge=0.0, le=1.0, description="blend straddling each hand-over")

    @model_validator(mode="after")
    def _consistent(self) -> TrajectoryConfig:
        if self.n_middle_steps % 2 != 1:
            raise ValueError(
                f"n_middle_steps={self.n_middle_steps} must be odd (left, right, left, ...): both "
                "half steps are of the right leg, so the middle must start and end with the left"
            )
        for name in ("step_off_s", "step_s"):
            if _whole_slices(getattr(self, name), self.slice_s) is None:
                raise ValueError(
                    f"{name}={getattr(self, name)} is not a whole number of slices of "
                    f"slice_s={self.slice_s}"
                )
        if self.crossfade_s > self.slice_s:
            raise ValueError(
                f"crossfade_s={self.crossfade_s} is longer than slice_s={self.slice_s}: "
                "neighbouring fades would overlap"
            )
        # The kinematic check: reach and joint limits of the shipped robot (common.robot.DEFAULT_URDF),
        # if it is there and is the robot recorded with it; if not, the command that loads it says so.
        if not shipped_robot_intact():
            return self
        try:
            check_walk(self)
        except KinematicsError as err:  # a TrajectoryError, or a robot description it cannot use
            raise ValueError(str(err)) from None
        return self

    @property
    def n_steps(self) -> int:
        """All steps of the walk: two half steps and the full ones."""
        return self.n_middle_steps + 2

    @property
    def step_off_slices(self) -> int:
        return round(self.step_off_s / self.slice_s)

    @property
    def step_slices(self) -> int:
        return round(self.step_s / self.slice_s)

    @property
    def duration_s(self) -> float:
        """The walk from the first step-off slice to the return to standing (s)."""
        # Rounded so that 34 slices of 0.1 s give 3.4 s, not 3.4000000000000004.
        return round((self.step_off_slices + self.n_steps * self.step_slices) * self.slice_s, 12)

    @property
    def forward_distance_m(self) -> float:
        """Total forward travel of the body (m): half, full steps and half again."""
        return (self.n_middle_steps + 1) * self.step_length_m


class NetworkConfig(Section):
    """Network sizes and output scaling (the topologies themselves are in common/networks.py).

    Every output is output_scale_rad * tanh(.), a deviation in actuator coordinates added to the
    suggested trajectory; 0.3 rad lets a network move a joint well off the suggestion without
    being able to command a joint from one limit to the other.
    """

    hidden_balance: int = Field(default=5, ge=1, le=64, description="paper: 5 internal neurons")
    hidden_step_off: int = Field(default=5, ge=1, le=64)
    hidden_walk: int = Field(default=6, ge=1, le=64, description="shared by walk-left and walk-right")
    output_scale_rad: float = Field(default=0.3, gt=0.0, le=1.0)
    balancer_weights: tuple[float, ...] = Field(
        default=(),
        description=(
            "weights of the pre-evolved balance network; default: those of common/data/balancer.json "
            "(all zero if that file is absent or of another size). Part of the config, so that the "
            "config digest names everything an evaluation depends on and workers need no file of their own"
        ),
    )

    @model_validator(mode="before")
    @classmethod
    def _default_balancer(cls, data: object) -> object:
        if isinstance(data, dict) and not data.get("balancer_weights"):
            hidden = int(data.get("hidden_balance", 5))
            n = (2 + 1) * hidden + (hidden + 1) * 3
            shipped = _shipped_balancer_weights()
            data = {**data, "balancer_weights": shipped if len(shipped) == n else (0.0,) * n}
        return data

    @model_validator(mode="after")
    def _balancer_fits(self) -> NetworkConfig:
        # balance: 2 inputs + bias into hidden_balance tanh units, hidden + bias into 3 outputs.
        expected = (2 + 1) * self.hidden_balance + (self.hidden_balance + 1) * 3
        if len(self.balancer_weights) != expected:
            raise ValueError(
                f"balancer_weights has {len(self.balancer_weights)} values but a balance network with "
                f"hidden_balance={self.hidden_balance} has {expected}"
            )
        if not all(math.isfinite(w) for w in self.balancer_weights):
            raise ValueError("balancer_weights must be finite")
        return self


def _shipped_balancer_weights() -> tuple[float, ...]:
    """The shipped balancer's weights, or 33 zeros (the default size) if there is none yet."""
    if not BALANCER_FILE.is_file():
        return (0.0,) * 33
    doc = json.loads(BALANCER_FILE.read_text())
    return tuple(float(w) for w in doc["weights"])
