"""What the robot senses, and what the controller reads: pure functions of raw physics readings.

The robot has 12 joint angle sensors and a 6-DOF IMU on the torso (paper 2.1): three specific
accelerations (gravity included, torso frame, m/s^2) and three angular rates (torso frame, rad/s).
The networks read processed values (common.robot.CONTROLLER_INPUTS): torso lean about both
horizontal axes, the torso's horizontal velocity in its heading frame, and its yaw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from demewalk.common.robot import CONTROLLER_INPUTS

Vec = npt.NDArray[np.float64]


Rows = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]


def quat_to_rows(q: tuple[float, float, float, float] | Vec) -> Rows:
    """Rotation matrix of a unit quaternion (x, y, z, w), body to world, as three row tuples."""
    x, y, z, w = q
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
        (2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
        (2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)),
    )


def quat_to_matrix(q: tuple[float, float, float, float] | Vec) -> Vec:
    """Rotation matrix (3x3) of a unit quaternion (x, y, z, w), body to world."""
    return np.array(quat_to_rows(q))


def euler_zyx(rot: Vec | Rows) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad of a body-to-world rotation R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r0, r1, r2 = rot.tolist() if isinstance(rot, np.ndarray) else rot
    pitch = math.asin(max(-1.0, min(1.0, -r2[0])))
    return math.atan2(r2[1], r2[2]), pitch, math.atan2(r1[0], r0[0])


def tilt_rad(rot: Vec | Rows) -> float:
    """Angle (rad) between the torso's up axis and the world's up axis."""
    r22 = rot[2, 2] if isinstance(rot, np.ndarray) else rot[2][2]
    return math.acos(max(-1.0, min(1.0, float(r22))))


@dataclass(frozen=True, slots=True)
class Imu:
    """One IMU reading in the torso frame: specific acceleration (m/s^2) and angular rate (rad/s)."""

    accel_m_s2: Vec
    gyro_rad_s: Vec


def imu_reading(
    rot: Vec, accel_world_m_s2: Vec, omega_world_rad_s: Vec, gravity_m_s2: float
) -> Imu:
    """The IMU's reading: what an accelerometer and gyro fixed to the torso would report."""
    specific = np.array(accel_world_m_s2, dtype=np.float64)
    specific[2] += gravity_m_s2
    return Imu(accel_m_s2=specific @ rot, gyro_rad_s=np.asarray(omega_world_rad_s) @ rot)


def controller_inputs(
    rot: Vec | Rows,
    vel_world_m_s: Vec | tuple[float, float, float],
    rpy: tuple[float, float, float] | None = None,
) -> Vec:
    """The networks' inputs in CONTROLLER_INPUTS order from the torso's attitude and velocity.

    Lean is pitch and roll of the torso; velocity is rotated into the heading (yaw) frame so that
    'forward' follows the robot's heading. rpy, if given, is euler_zyx(rot), computed already.
    """
    roll, pitch, yaw = euler_zyx(rot) if rpy is None else rpy
    c, s = math.cos(yaw), math.sin(yaw)
    v_fwd = c * vel_world_m_s[0] + s * vel_world_m_s[1]
    v_lat = -s * vel_world_m_s[0] + c * vel_world_m_s[1]
    return np.array((pitch, roll, v_fwd, v_lat, yaw))


assert len(CONTROLLER_INPUTS) == 5, "controller_inputs() builds exactly these five values"
