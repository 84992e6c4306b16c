"""The simulated robot in a real PyBullet world: standing, falling, snapshots, divergence."""

import numpy as np
import pytest

from demewalk.common.config import RunConfig, apply_overrides
from demewalk.common.robot import joints_to_actuators
from demewalk.common.trajectories import standing_pose
from demewalk.worker.world import World

CFG = RunConfig()
Q0 = standing_pose(CFG.trajectory)


def _stand(world: World, seconds: float) -> list:
    world.place(Q0, height_m=0.02)
    world.set_command(joints_to_actuators(Q0))
    world.lower(0.2)
    out = []
    for _ in range(round(seconds / CFG.world.control_dt_s)):
        world.step_control()
        out.append(world.measure())
    return out


@pytest.fixture(scope="module")
def world():
    w = World(CFG.world, CFG.pneumatics)
    yield w
    w.close()


def test_lowered_robot_with_fixed_pose_stands_for_five_seconds(world):
    ms = _stand(world, 5.0)
    assert not world.lowering, "the crane let go"
    assert not any(m.fallen for m in ms)
    last = ms[-1]
    assert last.foot_contacts == (True, True)
    assert last.torso_pos[2] > 1.0
    assert abs(last.torso_rpy[1]) < 0.15
    # Only the feet carry the robot, and it carries its own weight: the crane is gone.
    assert np.linalg.norm(last.com[:2] - last.feet_centre[:2]) < 0.12


def _falls_within(world: World, seconds: float) -> bool:
    for _ in range(round(seconds / CFG.world.control_dt_s)):
        world.step_control()
        if world.measure().fallen:
            return True
    return False


def test_large_push_knocks_it_over(world):
    ms = _stand(world, 1.0)
    assert not ms[-1].fallen
    world.push(np.array([0.0, 400.0, 0.0]), 0.1)  # 40 N s sideways
    assert _falls_within(world, 3.0)


def test_vented_actuators_let_it_collapse(world):
    ms = _stand(world, 1.0)
    assert not ms[-1].fallen
    world.vent_actuators()
    assert _falls_within(world, 3.0)


def test_standing_imu_reads_gravity_and_inputs_are_small(world):
    ms = _stand(world, 2.0)
    m = ms[-1]
    assert m.imu.accel_m_s2[2] == pytest.approx(9.81, abs=1.0)
    assert np.abs(m.imu.gyro_rad_s).max() < 0.5
    assert np.all(np.isfinite(m.inputs)) and abs(m.inputs[0]) < 0.15


def test_snapshot_restore_is_bit_reproducible(tmp_path):
    a = World(CFG.world, CFG.pneumatics)
    _stand(a, 1.0)
    a.push(np.array([60.0, 20.0, 0.0]), 0.1)
    a.step_control()
    snap = tmp_path / "s.bullet"
    a.save_snapshot(snap)
    runs = []
    for world in (a, World(CFG.world, CFG.pneumatics)):
        for _ in range(2):
            world.restore_snapshot(snap)
            for _ in range(80):
                world.step_control()
            m = world.measure()
            runs.append(np.concatenate([m.q, m.qdot, m.torso_pos, world.actuators.get_state()]))
    for r in runs[1:]:
        np.testing.assert_array_equal(r, runs[0])


def test_divergence_is_reported_not_raised(world):
    _stand(world, 0.5)
    state = world.actuators.get_state()
    state[:] = np.nan
    world.actuators.set_state(state)
    world.step_control()
    m = world.measure()
    assert m.diverged and m.fallen


def test_thousand_hz_physics_stands_too():
    cfg = apply_overrides(CFG, ["world.physics_hz=1000"])
    w = World(cfg.world, cfg.pneumatics)
    try:
        w.place(Q0, height_m=0.02)
        w.set_command(joints_to_actuators(Q0))
        w.lower(0.2)
        for _ in range(200):
            w.step_control()
        assert not w.measure().fallen
    finally:
        w.close()


def test_missing_urdf_is_a_clear_error(tmp_path):
    with pytest.raises(Exception, match="urdf_path"):
        apply_overrides(CFG, [f"world.urdf_path={tmp_path / 'none.urdf'}"])


def test_the_robot_description_is_named_by_the_config(tmp_path):
    import shutil

    robot = tmp_path / "robot.urdf"
    shutil.copy(CFG.world.urdf, robot)
    cfg = apply_overrides(CFG, [f"world.urdf_path={robot}"])
    assert cfg.world.urdf_sha256 == CFG.world.urdf_sha256  # same robot, same hash
    robot.write_text(robot.read_text().replace('value="21.0000"', 'value="22.0000"'))
    changed = apply_overrides(RunConfig(), [f"world.urdf_path={robot}"])
    assert changed.world.urdf_sha256 != CFG.world.urdf_sha256 and changed.digest() != cfg.digest()
    with pytest.raises(ValueError, match="not the one this config was made with"):
        World(cfg.world, cfg.pneumatics)  # the file changed after the config was made
