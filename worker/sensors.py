"""What the robot senses, and what the controller reads: pure functions of raw physics readings.

The arithmetic of a tick's sensing is tick_kernels.read_tick (shared with the compiled walk); this
module gives it a Python face for callers outside the tick, and adds the IMU, which no trial reads.

The robot has 12 joint angle sensors and a 6-DOF IMU on the torso (paper 2.1): three specific
accelerations (gravity included, torso frame, m/s^2) and three angular rates (torso frame, rad/s).
The networks read processed values (common.robot.CONTROLLER_INPUTS): torso lean about both
horizontal axes, the torso's horizontal velocity in its heading frame, and its yaw.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from demewalk.common.robot import CONTROLLER_INPUTS
from demewalk.worker.tick_kernels import N_READING, RD_INPUTS, RD_ROWS, RD_RPY, RD_TILT, read_attitude

Vec = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Attitude:
    """The torso's attitude and what the networks read of it (tick_kernels.read_attitude)."""

    rot: Vec  # rotation body to world (3, 3)
    rpy: tuple[float, float, float]  # roll, pitch, yaw (rad), R = Rz(yaw) Ry(pitch) Rx(roll)
    inputs: Vec  # controller inputs, CONTROLLER_INPUTS order
    tilt_rad: float  # angle between the torso's up axis and the world's


def attitude(orn: tuple[float, float, float, float] | Vec, vel_world_m_s: tuple[float, ...] | Vec = (0.0, 0.0, 0.0),
             ) -> Attitude:
    """The attitude of a torso of orientation orn (unit quaternion x y z w) moving at vel_world_m_s:
    lean is pitch and roll of the torso; velocity is rotated into the heading (yaw) frame so that
    'forward' follows the robot's heading. The same kernel as World.measure()'s."""
    out = np.empty(N_READING)
    read_attitude(np.asarray(orn, dtype=np.float64), np.asarray(vel_world_m_s, dtype=np.float64), out)
    rpy = out[RD_RPY:RD_RPY + 3].tolist()
    return Attitude(out[RD_ROWS:RD_ROWS + 9].reshape(3, 3), (rpy[0], rpy[1], rpy[2]),
                    out[RD_INPUTS:RD_INPUTS + 5].copy(), float(out[RD_TILT]))


def quat_to_matrix(q: tuple[float, float, float, float] | Vec) -> Vec:
    """Rotation matrix (3x3) of a unit quaternion (x, y, z, w), body to world."""
    return attitude(q).rot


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


assert len(CONTROLLER_INPUTS) == 5, "read_attitude() builds exactly these five values"
