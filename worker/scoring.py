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
from demewalk.worker.tick_kernels import add_errors, tick_errors

Vec = npt.NDArray[np.float64]

ERROR_TERMS: Final = ("pitch", "roll", "yaw", "com", "joints", "support")
TERMS: Final = ("time", *ERROR_TERMS)


class ScoreAccumulator:
    """Sums the error terms step by step while the robot is up, then weighs them.

    The sums are tick_kernels.add_errors' (shared with the compiled walk, which hands its sums over
    through load()); the two products numpy's BLAS computes (the COM error's norm, the squared joint
    error's dot product) are numpy's own here.
    """

    def __init__(self, cfg: ScoreConfig) -> None:
        self.cfg = cfg
        forms = (cfg.pitch_form, cfg.roll_form, cfg.yaw_form, cfg.com_form, cfg.joint_form, cfg.support_form)
        self._square = np.array([f == "square" for f in forms], dtype=np.int64)
        self._sums = np.zeros(len(ERROR_TERMS))
        self.steps = 0

    @property
    def sums(self) -> dict[str, float]:
        """The error sums by term (ERROR_TERMS)."""
        return dict(zip(ERROR_TERMS, self._sums.tolist(), strict=True))

    def add(
        self,
        torso_rpy_rad: tuple[float, float, float],
        com_error_m: float,
        joint_error_rad: npt.NDArray[np.float64],
        support_error_m: float,
    ) -> None:
        """Add one control step's errors: torso attitude, COM off its path, joints off theirs,
        torso COM off the feet centre (horizontal)."""
        roll, pitch, yaw = torso_rpy_rad
        err = np.ascontiguousarray(joint_error_rad, dtype=np.float64)
        joint_sq = float(np.dot(err, err)) if self._square[4] else 0.0
        add_errors(self._sums, self._square, roll, pitch, yaw, com_error_m, err, joint_sq, support_error_m)
        self.steps += 1

    def add_tick(self, torso_rpy_rad: tuple[float, float, float], com: Vec, com0: Vec, com_path: Vec,
                 torso_pos: Vec, feet_centre: Vec, q: Vec, q_path: Vec) -> None:
        """Add one control step as measured (all m, rad): the COM against com0 + com_path (where the
        walk started, its suggested path since), the joints against q_path, the torso position
        against the feet's centre (tick_kernels.tick_errors)."""
        com_off, joint_err = np.empty(3), np.empty(q.shape[0])
        support = tick_errors(com, com0, com_path, torso_pos, feet_centre, q, q_path, com_off, joint_err)
        self.add(torso_rpy_rad, float(np.linalg.norm(com_off)), joint_err, support)

    def load(self, sums: tuple[float, ...], steps: int) -> None:
        """Take over error sums (ERROR_TERMS order) and a step count summed elsewhere, as the
        compiled control tick does (worker/native_loop.py) with the same kernel as add()."""
        if len(sums) != len(ERROR_TERMS):
            raise ValueError(f"{len(sums)} sums for the {len(ERROR_TERMS)} error terms")
        self._sums = np.array([float(v) for v in sums])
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
