"""The suggested walk: timing, travel, continuity, kinematic consistency, limits, mirror symmetry."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from demewalk.common.config.controller import TrajectoryConfig
from demewalk.common.kinematics import joint_limits_rad, kinematics
from demewalk.common.robot import JOINTS, LEGS, joint_index, joints_to_actuators, mirror_joints
from demewalk.common.trajectories import TORSO_TARGET_RPY, SuggestedWalk, TrajectoryError, standing_pose

CFG = TrajectoryConfig()
WALK = SuggestedWalk(CFG)
KIN = kinematics()
# Step-off end, then every lift-off / landing; 0 and the end are the hand-overs with standing.
BOUNDARIES = (0.0, 0.4, 1.0, 1.6, 2.2, 2.8, 3.4)


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _ankle_from_hip(q: np.ndarray, leg: str) -> np.ndarray:
    """Forward kinematics (independent of the module's IK): ankle position from the hip (m)."""
    yaw, roll, pitch, knee = (q[joint_index(f"{leg}_{k}")]
                              for k in ("hip_yaw", "hip_roll", "hip_pitch", "knee"))
    assert yaw == 0.0
    r_thigh = _rot_x(roll) @ _rot_y(pitch)
    r_shank = r_thigh @ _rot_y(knee)
    down = np.array([0.0, 0.0, -1.0])
    return r_thigh @ (KIN.thigh_m * down) + r_shank @ (KIN.shank_m * down)


def _foot_rotation(q: np.ndarray, leg: str) -> np.ndarray:
    ang = {k: q[joint_index(f"{leg}_{k}")] for k in
           ("hip_roll", "hip_pitch", "knee", "ankle_pitch", "ankle_roll")}
    return (_rot_x(ang["hip_roll"]) @ _rot_y(ang["hip_pitch"] + ang["knee"] + ang["ankle_pitch"])
            @ _rot_x(ang["ankle_roll"]))


def _ankle_world(walk: SuggestedWalk, t: float, leg: str) -> np.ndarray:
    """Ankle position relative to the standing pelvis, with the pelvis following com(t)."""
    side = 1.0 if leg == "left" else -1.0
    hip = walk.com(t) + np.array([0.0, side * KIN.hip_half_spacing_m, 0.0])
    return hip + _ankle_from_hip(walk.joints(t), leg)


def test_default_timing_and_travel():
    assert WALK.duration_s == pytest.approx(3.4)
    assert CFG.forward_distance_m == pytest.approx(1.2)
    np.testing.assert_allclose(WALK.com(0.0), 0.0, atol=1e-12)
    np.testing.assert_allclose(WALK.com(3.4), [1.2, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(WALK.com(5.0), [1.2, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(WALK.com(-1.0), 0.0, atol=1e-12)


def test_com_accelerates_coasts_and_decelerates():
    t = np.arange(0.0, 3.4001, 0.001)
    x = WALK.com_at(t)[:, 0]
    v = np.gradient(x, t)
    assert np.all(np.diff(x) >= -1e-12)  # never moves backwards
    coast = (t > 1.0) & (t < 2.8)
    np.testing.assert_allclose(v[coast], 0.3 / 0.6, rtol=1e-3)
    assert np.abs(v[t < 0.4]).max() < 1e-9  # the step-off only leans sideways
    accel = (t > 0.4) & (t < 1.0)
    assert np.all(np.diff(v[accel]) > 0)
    decel = (t > 2.8) & (t < 3.4)
    assert np.all(np.diff(v[decel]) < 0)
    # At each double support the body is midway between the feet.
    np.testing.assert_allclose(WALK.com_at([1.0, 1.6, 2.2, 2.8])[:, 0],
                               [0.15, 0.45, 0.75, 1.05], atol=1e-12)


def test_step_off_leans_left_before_the_right_foot_lifts():
    assert WALK.com(0.4)[1] == pytest.approx(CFG.sway_m)
    for t in np.arange(0.0, 0.41, 0.01):
        for leg in LEGS:
            assert _ankle_world(WALK, t, leg)[2] == pytest.approx(_ankle_world(WALK, 0.0, leg)[2],
                                                                  abs=1e-9)
    # Then the right ankle lifts by the clearance, and the left one stays down.
    z0 = _ankle_world(WALK, 0.0, "right")[2]
    assert _ankle_world(WALK, 0.7, "right")[2] - z0 == pytest.approx(CFG.swing_clearance_m)
    assert _ankle_world(WALK, 0.7, "left")[2] == pytest.approx(z0, abs=1e-9)


def test_feet_land_one_step_length_apart_and_close_at_the_end():
    x = {leg: [float(_ankle_world(WALK, t, leg)[0]) for t in BOUNDARIES] for leg in LEGS}
    np.testing.assert_allclose(x["right"], [0, 0, 0.3, 0.3, 0.9, 0.9, 1.2], atol=1e-9)
    np.testing.assert_allclose(x["left"], [0, 0, 0, 0.6, 0.6, 1.2, 1.2], atol=1e-9)


def test_stance_foot_is_fixed_and_every_foot_is_flat():
    """The joint suggestion and the COM suggestion describe one motion: a planted foot stays put."""
    stance = {"left": [(0.4, 1.0), (1.6, 2.2), (2.8, 3.4)], "right": [(1.0, 1.6), (2.2, 2.8)]}
    for leg, spans in stance.items():
        for a, b in spans:
            ts = np.linspace(a, b, 25)
            pos = np.array([_ankle_world(WALK, t, leg) for t in ts])
            np.testing.assert_allclose(pos - pos[0], 0.0, atol=1e-9)
    for t in np.linspace(0.0, 3.4, 69):
        q = WALK.joints(t)
        for leg in LEGS:
            np.testing.assert_allclose(_foot_rotation(q, leg), np.eye(3), atol=1e-9)


def test_joint_positions_and_velocities_are_continuous_at_every_boundary():
    eps = 1e-7
    delta = 1e-5
    for b in BOUNDARIES:
        before, after = WALK.joints_at([b - eps, b + eps])
        np.testing.assert_allclose(after, before, atol=1e-5)
        # One-sided difference quotients: a velocity jump would show as a gap far above delta * accel.
        q = WALK.joints_at([b - delta, b, b + delta])
        v_left = (q[1] - q[0]) / delta
        v_right = (q[2] - q[1]) / delta
        np.testing.assert_allclose(v_left, v_right, atol=5e-3)
        v = WALK.joint_velocities_at([b - eps, b + eps])
        np.testing.assert_allclose(v[0], v[1], atol=1e-4)


def test_hand_over_from_and_back_to_standing():
    stand = standing_pose(CFG)
    for t in (-1.0, -1e-9, 0.0, 3.4, 3.4 + 1e-9, 10.0):
        np.testing.assert_allclose(WALK.joints(t), stand, atol=1e-9)
    for t in (-1.0, 0.0, 3.4, 10.0):
        np.testing.assert_allclose(WALK.joint_velocities(t), 0.0, atol=1e-12)
    np.testing.assert_allclose(WALK.actuators(-0.5), joints_to_actuators(stand), atol=1e-12)


def test_velocities_are_the_derivative_of_positions():
    rng = np.random.default_rng(3)
    ts = rng.uniform(0.0, 3.4, 40)
    h = 1e-5
    fd = (WALK.joints_at(ts + h) - WALK.joints_at(ts - h)) / (2 * h)
    np.testing.assert_allclose(WALK.joint_velocities_at(ts), fd, atol=1e-5)
    np.testing.assert_allclose(WALK.joint_velocities(float(ts[0])), fd[0], atol=1e-5)
    grid = np.arange(0.0, 3.4, 0.01) + 0.005  # also the tabulated values, against the positions
    fd = (WALK.joints_at(grid + h) - WALK.joints_at(grid - h)) / (2 * h)
    np.testing.assert_allclose(WALK.joint_velocities_at(grid), fd, atol=1e-5)
    for t in (0.5, 1.37, 3.0):
        fd1 = (WALK.joints_at(t + h) - WALK.joints_at(t - h))[0] / (2 * h)
        np.testing.assert_allclose(WALK.joint_velocities(t), fd1, atol=1e-5)


def test_table_and_exact_evaluation_agree():
    for t in (0.0, 0.37, 1.23, 2.5, 3.4):  # on the 10 ms table
        np.testing.assert_allclose(WALK.joints(t), WALK.joints_at(t)[0], atol=1e-12)
        np.testing.assert_allclose(WALK.com(t), WALK.com_at(t)[0], atol=1e-12)
        np.testing.assert_allclose(WALK.actuators(t), joints_to_actuators(WALK.joints(t)))
    for t in (0.3712, 1.23456):  # off the table
        np.testing.assert_allclose(WALK.joints(t), WALK.joints_at(t)[0], atol=1e-12)
        np.testing.assert_allclose(WALK.actuators(t), joints_to_actuators(WALK.joints(t)))


def test_standing_pose_bent_knees_flat_feet():
    q = standing_pose(CFG)
    for leg in LEGS:
        hip, knee, ankle = (q[joint_index(f"{leg}_{k}")] for k in ("hip_pitch", "knee", "ankle_pitch"))
        assert hip < 0 < knee
        assert hip + knee + ankle == pytest.approx(0.0, abs=1e-12)
        assert knee == pytest.approx(CFG.stand_knee_rad)
        # The ankle is straight under the hip.
        assert _ankle_from_hip(q, leg)[0] == pytest.approx(0.0, abs=1e-12)
        assert _ankle_from_hip(q, leg)[1] == pytest.approx(0.0, abs=1e-12)


def test_width_offset_widens_the_stance_by_hip_and_ankle_roll():
    w = 0.04
    base, wide = standing_pose(CFG), standing_pose(CFG, width_offset_m=w)
    for leg in LEGS:
        side = 1.0 if leg == "left" else -1.0
        roll = wide[joint_index(f"{leg}_hip_roll")]
        assert side * roll > 0  # each foot moves outwards
        assert wide[joint_index(f"{leg}_ankle_roll")] == pytest.approx(-roll)
        for k in ("hip_pitch", "knee", "ankle_pitch"):
            assert wide[joint_index(f"{leg}_{k}")] == pytest.approx(base[joint_index(f"{leg}_{k}")])
        assert _ankle_from_hip(wide, leg)[1] == pytest.approx(side * w / 2)
    walk = SuggestedWalk(CFG, width_offset_m=w)
    np.testing.assert_allclose(walk.joints(0.0), wide, atol=1e-9)
    np.testing.assert_allclose(walk.joints(3.4), wide, atol=1e-9)
    spread = _ankle_world(walk, 0.0, "left")[1] - _ankle_world(walk, 0.0, "right")[1]
    assert spread == pytest.approx(2 * KIN.hip_half_spacing_m + w)


def test_narrowing_until_the_feet_touch_is_refused():
    with pytest.raises(TrajectoryError, match="between the feet"):
        SuggestedWalk(CFG, width_offset_m=-0.07)


def test_middle_steps_mirror_each_other():
    ts = np.linspace(1.0, 1.6, 31)  # the left full step; the right one follows 0.6 s later
    np.testing.assert_allclose(WALK.joints_at(ts + 0.6), mirror_joints(WALK.joints_at(ts)),
                               atol=1e-9)
    np.testing.assert_allclose(WALK.com_at(ts + 0.6)[:, 1], -WALK.com_at(ts)[:, 1], atol=1e-12)


def test_joint_limits_come_from_the_urdf_and_are_respected():
    limits = joint_limits_rad()
    assert limits.shape == (12, 2)
    assert tuple(limits[joint_index("left_knee")]) == (0.0, 2.3)
    for w in (-0.04, 0.0, 0.06):
        q = SuggestedWalk(CFG, width_offset_m=w).joints_at(np.arange(0.0, 3.4, 0.002))
        assert np.all(q >= limits[:, 0]) and np.all(q <= limits[:, 1])
    assert len(JOINTS) == q.shape[1]


def test_config_outside_the_limits_is_an_error_naming_the_joint():
    with pytest.raises(ValidationError, match=r"ankle_pitch.*outside its URDF limit"):
        TrajectoryConfig(stand_knee_rad=1.5)
    with pytest.raises(ValidationError, match="step_length_m"):
        TrajectoryConfig(step_length_m=0.55)


def test_config_rules_name_their_field():
    with pytest.raises(ValidationError, match="n_middle_steps=4 must be odd"):
        TrajectoryConfig(n_middle_steps=4)
    with pytest.raises(ValidationError, match=r"step_s=0\.65 is not a whole number of slices"):
        TrajectoryConfig(step_s=0.65)
    with pytest.raises(ValidationError, match="crossfade_s"):
        TrajectoryConfig(crossfade_s=0.2)


def test_longer_middle_walks_further_and_stays_continuous():
    cfg = TrajectoryConfig(n_middle_steps=5)
    walk = SuggestedWalk(cfg)
    assert walk.duration_s == pytest.approx(4.6)
    np.testing.assert_allclose(walk.com(4.6), [1.8, 0.0, 0.0], atol=1e-12)
    for b in np.arange(0.4, 4.61, 0.6):
        q = walk.joints_at([b - 1e-5, b, b + 1e-5])
        np.testing.assert_allclose((q[1] - q[0]) / 1e-5, (q[2] - q[1]) / 1e-5, atol=5e-3)
    np.testing.assert_allclose(walk.joints(4.6), standing_pose(cfg), atol=1e-9)


def test_torso_target_is_upright():
    assert TORSO_TARGET_RPY == (0.0, 0.0, 0.0)
