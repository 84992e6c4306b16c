import math

import numpy as np
import pybullet as pb
import pytest

from demewalk.worker.sensors import attitude, imu_reading, quat_to_matrix


@pytest.mark.parametrize("rpy", [(0.1, -0.2, 0.3), (-0.4, 0.3, -2.0), (0.0, 0.0, 1.0)])
def test_matrix_and_euler_agree_with_pybullet(rpy):
    q = pb.getQuaternionFromEuler(rpy)
    rot = quat_to_matrix(q)
    np.testing.assert_allclose(rot, np.array(pb.getMatrixFromQuaternion(q)).reshape(3, 3), atol=1e-12)
    np.testing.assert_allclose(attitude(q).rpy, rpy, atol=1e-9)


def test_standing_still_imu_reads_gravity_up():
    imu = imu_reading(np.eye(3), np.zeros(3), np.zeros(3), 9.81)
    np.testing.assert_allclose(imu.accel_m_s2, [0, 0, 9.81])
    np.testing.assert_allclose(imu.gyro_rad_s, 0)


def test_forward_lean_is_positive_sagittal_and_velocity_is_in_heading_frame():
    att = attitude(pb.getQuaternionFromEuler((0.0, 0.2, math.pi / 2)), np.array([0.0, 1.0, 0.0]))
    inp = att.inputs  # moving along world +y = heading
    assert inp[0] == pytest.approx(0.2)
    assert inp[2] == pytest.approx(1.0) and inp[3] == pytest.approx(0.0, abs=1e-12)
    assert inp[4] == pytest.approx(math.pi / 2)
    assert att.tilt_rad == pytest.approx(0.2)


def test_mirrored_state_negates_lateral_inputs():
    a = attitude(pb.getQuaternionFromEuler((0.1, 0.2, 0.3)), np.array([0.5, 0.2, 0.0])).inputs
    b = attitude(pb.getQuaternionFromEuler((-0.1, 0.2, -0.3)), np.array([0.5, -0.2, 0.0])).inputs
    np.testing.assert_allclose(b, a * np.array([1, -1, 1, -1, -1]), atol=1e-12)
