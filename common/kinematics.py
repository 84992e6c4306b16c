"""Leg kinematics of the robot, read from its URDF: segment lengths, hip spacing, foot width, joint limits.

Both legs are the same chain: hip yaw, hip roll and hip pitch meeting at the hip, the knee, ankle
pitch and roll meeting at the ankle (the URDF is refused if the roll and pitch axes are offset).
leg_ik() turns an ankle position relative to its hip, with its rate, into the six joint angles
and rates that put the sole flat under an upright torso; common/trajectories.py builds the
suggested walk on it. Lengths in m, angles in rad, rates per second.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import numpy.typing as npt

from demewalk.common.robot import DEFAULT_URDF, JOINTS, N_JOINTS

FloatArray = npt.NDArray[np.float64]


class KinematicsError(ValueError):
    """A robot description the leg kinematics cannot use: a joint, limit or origin missing or offset."""


@dataclass(frozen=True)
class Kinematics:
    """What the inverse kinematics needs from the URDF (lengths in m, limits in rad)."""

    thigh_m: float
    shank_m: float
    hip_half_spacing_m: float
    foot_width_m: float
    limits_rad: FloatArray  # (12, 2) lower, upper in JOINTS order


def _floats(text: str | None, what: str) -> tuple[float, ...]:
    if text is None:
        raise KinematicsError(f"URDF: {what} is missing")
    return tuple(float(v) for v in text.split())


@lru_cache(maxsize=8)
def _parse_urdf(path: str) -> Kinematics:
    root = ET.parse(path).getroot()
    joints = {j.get("name"): j for j in root.iter("joint")}
    limits = np.empty((N_JOINTS, 2))
    for i, name in enumerate(JOINTS):
        j = joints.get(name)
        if j is None or j.find("limit") is None:
            raise KinematicsError(f"URDF {path}: joint {name!r} or its <limit> is missing")
        lim = j.find("limit")
        assert lim is not None
        limits[i] = float(lim.get("lower", "nan")), float(lim.get("upper", "nan"))
    limits.setflags(write=False)

    def origin(name: str) -> tuple[float, ...]:
        o = joints[name].find("origin")
        return _floats(None if o is None else o.get("xyz"), f"origin of {name}")

    # The IK below assumes hip roll and pitch axes meet, as do ankle pitch and roll.
    for name in ("left_hip_pitch", "left_ankle_roll"):
        if any(abs(c) > 1e-9 for c in origin(name)):
            raise KinematicsError(f"URDF {path}: {name} is offset from its parent joint")
    foot = root.find("./link[@name='left_foot']/collision/geometry/box")
    return Kinematics(
        thigh_m=-origin("left_knee")[2],
        shank_m=-origin("left_ankle_pitch")[2],
        hip_half_spacing_m=abs(origin("left_hip_yaw")[1]),
        foot_width_m=_floats(None if foot is None else foot.get("size"), "left_foot box")[1],
        limits_rad=limits,
    )


def kinematics(urdf_path: str | Path | None = None) -> Kinematics:
    """Leg lengths, hip spacing, foot width and joint limits read from the URDF (cached)."""
    return _parse_urdf(str(Path(urdf_path) if urdf_path else DEFAULT_URDF))


def joint_limits_rad(urdf_path: str | Path | None = None) -> FloatArray:
    """(12, 2) lower and upper joint limits (rad) in JOINTS order, parsed from the URDF."""
    return kinematics(urdf_path).limits_rad


def leg_length_m(kin: Kinematics, knee_rad: float) -> float:
    """Hip-to-ankle distance (m) of a leg whose knee is bent by knee_rad (rad)."""
    a, b = kin.thigh_m, kin.shank_m
    return float(np.sqrt(a * a + b * b + 2 * a * b * np.cos(knee_rad)))


def leg_ik(
    d: tuple[FloatArray, FloatArray, FloatArray],
    rate: tuple[FloatArray, FloatArray, FloatArray],
    kin: Kinematics,
) -> tuple[list[FloatArray], list[FloatArray]]:
    """Joint angles (rad) and rates (rad/s) of one leg, ankle at d (m) from the hip moving at rate.

    Roll first tilts the leg plane so it contains the ankle; in that plane a two-link chain
    (thigh, shank) reaches it; ankle pitch and roll undo the leg's pitch and roll so the sole
    stays parallel to the (upright) torso's horizontal plane. The rates are the exact time
    derivatives of these formulas. NaN where out of reach. Returns JOINT_KINDS order.
    """
    dx, dy, dz = d
    vx, vy, vz = rate
    a, b = kin.thigh_m, kin.shank_m
    roll = np.arctan2(dy, -dz)  # positive roll moves the foot towards +y
    down = np.hypot(dy, dz)  # ankle's distance below the hip within the leg plane
    reach = np.hypot(dx, down)
    roll_rate = (dy * vz - dz * vy) / (down * down)
    down_rate = (dy * vy + dz * vz) / down
    reach_rate = (dx * vx + down * down_rate) / reach
    with np.errstate(invalid="ignore", divide="ignore"):
        c_knee = (reach * reach - a * a - b * b) / (2 * a * b)
        knee = np.arccos(c_knee)
        knee_rate = -(reach * reach_rate / (a * b)) / np.sqrt(1.0 - c_knee * c_knee)
        # Angle between the hip-ankle line and the thigh (law of cosines).
        c_beta = (a * a + reach * reach - b * b) / (2 * a * reach)
        beta = np.arccos(c_beta)
        c_beta_rate = reach_rate * (1.0 - (a * a - b * b) / (reach * reach)) / (2 * a)
        beta_rate = -c_beta_rate / np.sqrt(1.0 - c_beta * c_beta)
    line = np.arctan2(-dx, down)  # positive: ankle behind the hip, as positive hip pitch swings it
    line_rate = (dx * down_rate - down * vx) / (reach * reach)
    hip_pitch = line - beta  # the thigh leans forward of the line so the knee points forward
    hip_rate = line_rate - beta_rate
    zero = np.zeros_like(dx)
    angles = [zero, roll, hip_pitch, knee, -(hip_pitch + knee), -roll]
    rates = [zero, roll_rate, hip_rate, knee_rate, -(hip_rate + knee_rate), -roll_rate]
    return angles, rates
