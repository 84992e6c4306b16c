import numpy as np
import pytest

from demewalk.common.robot import (
    ACTUATORS,
    JOINTS,
    actuator_index,
    actuators_to_joints,
    joint_index,
    joints_to_actuators,
    mirror_actuators,
    mirror_joints,
)


def test_twelve_joints_and_actuators_with_ankle_pair():
    assert len(JOINTS) == 12 and len(ACTUATORS) == 12
    assert "left_ankle_inner" in ACTUATORS and "right_ankle_outer" in ACTUATORS


def test_unknown_names_are_clear_errors():
    with pytest.raises(KeyError, match="unknown joint"):
        joint_index("left_elbow")
    with pytest.raises(KeyError, match="unknown actuator"):
        actuator_index("left_ankle_pitch")


def test_ankle_common_mode_is_pitch_and_difference_is_roll():
    q = np.zeros(12)
    q[joint_index("left_ankle_pitch")] = 0.2
    a = joints_to_actuators(q)
    assert a[actuator_index("left_ankle_inner")] == pytest.approx(0.2)
    assert a[actuator_index("left_ankle_outer")] == pytest.approx(0.2)
    q[:] = 0.0
    q[joint_index("left_ankle_roll")] = 0.1
    a = joints_to_actuators(q)
    assert a[actuator_index("left_ankle_inner")] == pytest.approx(-a[actuator_index("left_ankle_outer")])
    assert a[actuator_index("left_ankle_outer")] != 0.0


def test_joint_actuator_maps_are_inverse():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 12))
    np.testing.assert_allclose(actuators_to_joints(joints_to_actuators(q)), q, atol=1e-12)


def test_mirror_is_an_involution_and_commutes_with_the_actuator_map():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(20, 12))
    np.testing.assert_array_equal(mirror_joints(mirror_joints(q)), q)
    expected = joints_to_actuators(mirror_joints(q))
    np.testing.assert_allclose(mirror_actuators(joints_to_actuators(q)), expected)


def test_mirror_swaps_legs_and_negates_lateral_rotations():
    q = np.zeros(12)
    q[joint_index("left_hip_roll")] = 0.3
    q[joint_index("left_knee")] = 0.5
    m = mirror_joints(q)
    assert m[joint_index("right_hip_roll")] == pytest.approx(-0.3)
    assert m[joint_index("right_knee")] == pytest.approx(0.5)
    assert m[joint_index("left_knee")] == 0.0
