"""The task's judgement of one trial (paper 2.6): named score terms and their weighted total.

The terms are raw sums over the 10 ms control steps of the walk; `time` is the time survived (s).
The total is time_weight_per_s * time - sum of weight * term over the error terms, so that a test
can check it is exactly the weighted sum of what is reported.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np
import numpy.typing as npt

from demewalk.common.config import ScoreConfig

ERROR_TERMS: Final = ("pitch", "roll", "yaw", "com", "joints", "support")
TERMS: Final = ("time", *ERROR_TERMS)


def _err(value: float, form: str) -> float:
    return value * value if form == "square" else abs(value)


class ScoreAccumulator:
    """Sums the error terms step by step while the robot is up, then weighs them."""

    def __init__(self, cfg: ScoreConfig) -> None:
        self.cfg = cfg
        self.sums = dict.fromkeys(ERROR_TERMS, 0.0)
        self.steps = 0

    def add(
        self,
        torso_rpy_rad: tuple[float, float, float],
        com_error_m: float,
        joint_error_rad: npt.NDArray[np.float64],
        support_error_m: float,
    ) -> None:
        """Add one control step's errors: torso attitude, COM off its path, joints off theirs,
        torso COM off the feet centre (horizontal)."""
        c, s = self.cfg, self.sums
        roll, pitch, yaw = torso_rpy_rad
        s["pitch"] += _err(pitch, c.pitch_form)
        s["roll"] += _err(roll, c.roll_form)
        s["yaw"] += _err(yaw, c.yaw_form)
        s["com"] += _err(com_error_m, c.com_form)
        if c.joint_form == "square":
            s["joints"] += float(np.dot(joint_error_rad, joint_error_rad))
        else:
            s["joints"] += float(np.abs(joint_error_rad).sum())
        s["support"] += _err(support_error_m, c.support_form)
        self.steps += 1

    def load(self, sums: tuple[float, ...], steps: int) -> None:
        """Take over error sums (ERROR_TERMS order) and a step count summed elsewhere, as the
        compiled control tick does (worker/native_loop.py) with the same operations as add()."""
        if len(sums) != len(ERROR_TERMS):
            raise ValueError(f"{len(sums)} sums for the {len(ERROR_TERMS)} error terms")
        self.sums = dict(zip(ERROR_TERMS, (float(v) for v in sums), strict=True))
        self.steps = steps

    def weights(self) -> dict[str, float]:
        """Signed weight of every term: positive for time, negative for the errors."""
        c = self.cfg
        return {
            "time": c.time_weight_per_s,
            "pitch": -c.pitch_weight,
            "roll": -c.roll_weight,
            "yaw": -c.yaw_weight,
            "com": -c.com_weight,
            "joints": -c.joint_weight,
            "support": -c.support_weight,
        }

    def finish(self, time_survived_s: float) -> tuple[dict[str, float], float]:
        """The named terms and their weighted total. Non-finite sums count as the worst case."""
        terms = {"time": float(time_survived_s), **self.sums}
        for k, v in terms.items():
            if not math.isfinite(v):
                # A diverged simulation must not poison the mean: its errors saturate.
                terms[k] = 0.0 if k == "time" else 1e6
        w = self.weights()
        total = sum(w[k] * terms[k] for k in TERMS)
        return terms, float(total)
