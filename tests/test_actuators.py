"""The 12-actuator bank: springs in joint space, the ankle pair, torque mapping, sizing, venting,
snapshots, config validation, and stability on the URDF's inertias with explicit coupling."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from demewalk.common.config import ConfigError, PneumaticConfig, load_config
from demewalk.common.config.pneumatics import (
    ANKLE_GROUP,
    LEVER_GROUPS,
    PEAK_STATIC_LOAD_NM,
    STALL_MARGIN,
    LeverCylinderConfig,
)
from demewalk.common.robot import (
    ACTUATOR_MIRROR_SIGN,
    ACTUATORS,
    JOINT_MIRROR_PERM,
    JOINT_MIRROR_SIGN,
    JOINT_TO_ACTUATOR,
    JOINTS,
    LEG_SIDE,
    LEGS,
    N_JOINTS,
    actuator_index,
    actuators_to_joints,
    joint_index,
    joints_to_actuators,
    mirror_joints,
)
from demewalk.worker.actuators import ActuatorBank, actuator_group, joint_stall_torques_nm

URDF_DIR = Path(__file__).resolve().parents[1] / "urdf"
DT = 0.002
CFG = PneumaticConfig()


def _kind(name: str) -> str:
    return name.split("_", 1)[1]


def bent_pose() -> npt.NDArray[np.float64]:
    """Slightly bent legs, ankles tilted a little in pitch and roll (rad)."""
    q = np.zeros(N_JOINTS)
    for leg in LEGS:
        q[joint_index(f"{leg}_hip_pitch")] = -0.3
        q[joint_index(f"{leg}_knee")] = 0.6
        q[joint_index(f"{leg}_ankle_pitch")] = -0.3
        q[joint_index(f"{leg}_ankle_roll")] = 0.05 * LEG_SIDE[leg]
        q[joint_index(f"{leg}_hip_roll")] = 0.05
    return q


def joint_stiffness(cfg: PneumaticConfig = CFG) -> npt.NDArray[np.float64]:
    """The commanded K_theta of every joint (N·m/rad): its group's, ankle pitch and roll alike."""
    out = np.empty(N_JOINTS)
    for j, name in enumerate(JOINTS):
        kind = _kind(name)
        out[j] = cfg.cylinder(kind if kind in LEVER_GROUPS else ANKLE_GROUP).stiffness_nm_per_rad
    return out


def hold(bank: ActuatorBank, q: npt.NDArray[np.float64], seconds: float) -> npt.NDArray[np.float64]:
    """Hold the joints still at q for a while; the torques of the last step (N·m)."""
    zero = np.zeros(N_JOINTS)
    tau = zero
    for _ in range(round(seconds / bank.physics_dt_s)):
        tau = bank.step(q, zero)
    return tau


def simulate(
    bank: ActuatorBank, q0: npt.NDArray[np.float64], inertia: npt.NDArray[np.float64],
    seconds: float,
) -> npt.NDArray[np.float64]:
    """Joints as independent inertias (kg m^2) driven by the bank, semi-implicit Euler at the
    physics step (the explicit coupling of PyBullet); the joint angle history (n, 12)."""
    q, qd = q0.copy(), np.zeros(N_JOINTS)
    dt = bank.physics_dt_s
    out = np.empty((round(seconds / dt), N_JOINTS))
    for k in range(len(out)):
        qd = qd + dt * bank.step(q, qd) / inertia
        q = q + dt * qd
        out[k] = q
    return out


def test_zero_load_holds_the_nominal_position_and_displacement_meets_the_spring() -> None:
    q0 = bent_pose()
    bank = ActuatorBank(CFG, DT)
    bank.reset(q0)
    assert np.max(np.abs(hold(bank, q0, 1.0))) < 0.05
    for sign in (1.0, -1.0):
        dq = sign * 0.03 * np.ones(N_JOINTS)
        bank.reset(q0)
        tau = hold(bank, q0 + dq, 1.0)
        np.testing.assert_allclose(tau / (-joint_stiffness() * dq), 1.0, atol=0.05)


def test_reset_to_another_nominal_gives_the_spring_force_at_once() -> None:
    q0 = bent_pose()
    dq = 0.02 * np.ones(N_JOINTS)
    bank = ActuatorBank(CFG, DT)
    bank.reset(q0, joints_to_actuators(q0 + dq))
    tau = bank.step(q0, np.zeros(N_JOINTS))
    np.testing.assert_allclose(tau / (joint_stiffness() * dq), 1.0, atol=0.05)


def _ankle_indices(leg: str) -> tuple[int, int, int, int]:
    return (joint_index(f"{leg}_ankle_pitch"), joint_index(f"{leg}_ankle_roll"),
            actuator_index(f"{leg}_ankle_inner"), actuator_index(f"{leg}_ankle_outer"))


@pytest.mark.parametrize("leg", LEGS)
def test_ankle_common_mode_moves_pitch_and_differential_moves_roll(leg: str) -> None:
    pitch, roll, inner, outer = _ankle_indices(leg)
    q0 = bent_pose()
    inertia = _swing_inertias()
    delta = 0.1
    for differential in (False, True):
        a_nom = joints_to_actuators(q0)
        a_nom[outer] += delta
        a_nom[inner] += -delta if differential else delta
        bank = ActuatorBank(CFG, DT)
        bank.reset(q0)
        bank.set_command(a_nom)
        moved = simulate(bank, q0, inertia, 1.0)[-1] - q0
        if differential:
            assert moved[roll] == pytest.approx(LEG_SIDE[leg] * delta, rel=0.02)
            assert abs(moved[pitch]) < 0.02 * delta
        else:
            assert moved[pitch] == pytest.approx(delta, rel=0.02)
            assert abs(moved[roll]) < 0.02 * delta
        others = np.delete(moved, [pitch, roll])
        assert np.max(np.abs(others)) < 2e-3 * delta  # the servo's leakage offsets
        np.testing.assert_allclose(actuators_to_joints(a_nom), q0 + moved, atol=0.02 * delta)


def test_joint_torques_are_the_jacobian_transpose_of_rod_forces() -> None:
    q0 = bent_pose()
    bank = ActuatorBank(CFG, DT)
    bank.reset(q0, joints_to_actuators(q0) + np.linspace(-0.1, 0.1, N_JOINTS))
    tau = hold(bank, q0, 0.05)
    gen = bank.moment_arms_m(q0) * bank.rod_forces_n()
    np.testing.assert_allclose(tau, JOINT_TO_ACTUATOR.T @ gen, rtol=1e-12, atol=1e-12)
    pitch, roll, inner, outer = _ankle_indices("left")
    assert tau[pitch] == pytest.approx(gen[inner] + gen[outer])
    assert tau[roll] == pytest.approx(gen[outer] - gen[inner])


def test_moment_arms_are_the_derivative_of_piston_position() -> None:
    q0 = bent_pose()
    bank = ActuatorBank(CFG, DT)
    h = 1e-6
    jac = np.empty((N_JOINTS, N_JOINTS))
    for j in range(N_JOINTS):
        e = np.zeros(N_JOINTS)
        e[j] = h
        jac[:, j] = (bank.piston_positions_m(q0 + e) - bank.piston_positions_m(q0 - e)) / (2 * h)
    expected = bank.moment_arms_m(q0)[:, None] * JOINT_TO_ACTUATOR
    np.testing.assert_allclose(jac, expected, atol=1e-8)


def test_pistons_stay_inside_the_stroke_over_the_joint_ranges() -> None:
    bank = ActuatorBank(CFG, DT)
    for i, name in enumerate(ACTUATORS):
        c = CFG.cylinder(actuator_group(i))
        j = int(np.nonzero(JOINT_TO_ACTUATOR[i])[0][0])
        if isinstance(c, LeverCylinderConfig):
            # The right leg's mirrored cylinders see the mirrored range; the limits are symmetric.
            qs = np.zeros((101, N_JOINTS))
            qs[:, j] = np.linspace(*c.range_rad, 101)
            xs = np.array([bank.piston_positions_m(q)[i] for q in qs])
            arms = np.array([bank.moment_arms_m(q)[i] for q in qs])
            assert xs.min() >= 0.0 and xs.max() <= c.stroke_m, name
            assert np.all(arms > 0) or np.all(arms < 0), name  # no toggle point in range
            assert np.all(np.diff(xs) * np.sign(arms[0]) > 0), name
            assert np.max(np.abs(arms)) == pytest.approx(c.moment_arm_m, rel=1e-3), name
        else:
            lo, hi = c.actuator_range_rad
            for a in (lo, hi):
                q = np.zeros(N_JOINTS)
                q[:] = 0.5 * a * JOINT_TO_ACTUATOR[i]  # pitch and roll that give a_i = a
                assert joints_to_actuators(q)[i] == pytest.approx(a)
                x = bank.piston_positions_m(q)[i]
                assert -1e-12 <= x <= c.stroke_m + 1e-12, name
            assert bank.moment_arms_m(np.zeros(N_JOINTS))[i] == pytest.approx(c.moment_arm_m)


def test_stall_torques_cover_the_peak_static_loads_with_margin() -> None:
    stall = joint_stall_torques_nm(CFG, rod_side=True)
    for kind, load in PEAK_STATIC_LOAD_NM.items():
        assert stall[kind] >= STALL_MARGIN * load, kind
    # One ankle cylinder may carry half the pitch and half the roll load at once.
    c = CFG.ankle
    one = (CFG.supply_pressure_pa - CFG.atmospheric_pressure_pa) * c.rod_area_m2 * c.moment_arm_m
    both = PEAK_STATIC_LOAD_NM["ankle_pitch"] + PEAK_STATIC_LOAD_NM["ankle_roll"]
    assert one >= STALL_MARGIN * both / 2


def neutral_pose() -> npt.NDArray[np.float64]:
    """Every lever at its neutral angle (largest moment arm; mirrored on the right), ankles at 0."""
    q = np.zeros(N_JOINTS)
    for j, name in enumerate(JOINTS):
        c = CFG.cylinder(actuator_group(j))
        if isinstance(c, LeverCylinderConfig):
            right = LEG_SIDE[name.split("_", 1)[0]] < 0
            q[j] = c.neutral_rad * (ACTUATOR_MIRROR_SIGN[j] if right else 1.0)
    return q


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_the_simulated_joints_reach_their_stall_torques(direction: float) -> None:
    q = neutral_pose()
    stall = joint_stall_torques_nm(CFG, rod_side=True)
    rolls = [joint_index(f"{leg}_ankle_roll") for leg in LEGS]
    for joints in (np.setdiff1d(np.arange(N_JOINTS), rolls), np.array(rolls)):
        # A joint-space command 1 rad away: far beyond saturation. Rolls apart from pitches,
        # since the ankle pair saturates in either its common or its differential mode.
        q_nom = q.copy()
        q_nom[joints] += direction
        bank = ActuatorBank(CFG, DT)
        bank.reset(q, joints_to_actuators(q_nom))
        tau = hold(bank, q, 1.0)
        for j in joints:
            kind = _kind(JOINTS[j])
            assert direction * tau[j] >= 0.97 * stall[kind], JOINTS[j]
            assert direction * tau[j] >= STALL_MARGIN * PEAK_STATIC_LOAD_NM[kind], JOINTS[j]


def test_vent_makes_the_joints_limp_until_reset() -> None:
    q0 = bent_pose()
    bank = ActuatorBank(CFG, DT)
    bank.reset(q0)
    bank.vent()
    bank.set_command(joints_to_actuators(q0) + 0.3)  # ignored while vented
    tau = hold(bank, q0 + 0.1, 0.5)
    assert np.max(np.abs(tau)) < 0.05
    np.testing.assert_allclose(bank.pressures_pa(), CFG.atmospheric_pressure_pa, rtol=0.01)
    bank.reset(q0)
    assert np.max(np.abs(hold(bank, q0 + 0.05, 0.5))) > 5.0


def test_state_snapshot_round_trip_is_bit_exact() -> None:
    q0 = bent_pose()
    rng = np.random.default_rng(7)
    qs = q0 + 0.05 * rng.standard_normal((300, N_JOINTS))
    qds = rng.standard_normal((300, N_JOINTS))
    bank = ActuatorBank(CFG, DT)
    bank.reset(q0)
    bank.set_command(joints_to_actuators(q0) + 0.1)
    for k in range(150):
        bank.step(qs[k], qds[k])
    snap = bank.get_state()
    first = [bank.step(qs[k], qds[k]) for k in range(150, 300)]
    end = bank.get_state()
    other = ActuatorBank(CFG, DT)
    other.set_state(snap)
    again = [other.step(qs[k], qds[k]) for k in range(150, 300)]
    assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))
    assert np.array_equal(end, other.get_state())
    snap[0] = -1.0
    assert not np.array_equal(snap, other.get_state())  # get_state returned a copy
    with pytest.raises(ValueError, match="shape"):
        other.set_state(snap[:-1])


def test_mirrored_inputs_give_mirrored_torques() -> None:
    q0 = bent_pose()
    rng = np.random.default_rng(3)
    a_nom = joints_to_actuators(q0 + 0.1 * rng.standard_normal(N_JOINTS))
    left, right = ActuatorBank(CFG, DT), ActuatorBank(CFG, DT)
    left.reset(q0)
    right.reset(mirror_joints(q0))
    left.set_command(a_nom)
    right.set_command(joints_to_actuators(mirror_joints(actuators_to_joints(a_nom))))
    for _ in range(50):
        qd = rng.standard_normal(N_JOINTS)
        tau_l = left.step(q0, qd)
        tau_r = right.step(mirror_joints(q0), mirror_joints(qd))
        np.testing.assert_allclose(tau_r, tau_l[JOINT_MIRROR_PERM] * JOINT_MIRROR_SIGN,
                                   rtol=1e-9, atol=1e-9)


def test_non_finite_joint_state_does_not_raise_and_reset_recovers() -> None:
    q0 = bent_pose()
    bank = ActuatorBank(CFG, DT)
    bank.reset(q0)
    bad = q0.copy()
    knee = joint_index("left_knee")
    bad[knee] = math.nan
    tau = bank.step(bad, np.zeros(N_JOINTS))
    assert np.isnan(tau[knee]) and np.all(np.isfinite(np.delete(tau, knee)))  # stays local
    bank.step(bad, np.full(N_JOINTS, math.inf))
    bank.reset(q0)
    assert np.all(np.isfinite(hold(bank, q0, 0.02)))


def test_bank_rejects_bad_steps_and_shapes() -> None:
    for dt in (0.0, -0.001, math.nan, 1.0):
        with pytest.raises(ValueError, match="physics_dt_s"):
            ActuatorBank(CFG, dt)
    bank = ActuatorBank(CFG, 0.001)
    assert bank.n_substeps == 2
    assert ActuatorBank(CFG, DT).n_substeps == 4
    with pytest.raises(ValueError, match="q must"):
        bank.reset(np.zeros(11))
    with pytest.raises(ValueError, match="a_nom"):
        bank.set_command(np.zeros((2, 6)))


def _swing_inertias() -> npt.NDArray[np.float64]:
    """Effective joint inertias of the URDF's legs hanging from a fixed torso, the other joints
    free: 1 / diag(M^-1) at the bent pose (kg m^2). The smallest the controller ever drives."""
    pybullet = pytest.importorskip("pybullet")
    client = pybullet.connect(pybullet.DIRECT)
    try:
        robot = pybullet.loadURDF(str(URDF_DIR / "dexter.urdf"), useFixedBase=True,
                                  physicsClientId=client)
        mass = np.array(pybullet.calculateMassMatrix(robot, list(bent_pose()),
                                                     physicsClientId=client))
    finally:
        pybullet.disconnect(client)
    return 1.0 / np.diag(np.linalg.inv(mass))


@pytest.mark.parametrize("dt", [0.002, 0.001])
def test_default_springs_are_stable_on_the_urdf_swing_inertias(dt: float) -> None:
    inertia = _swing_inertias()
    assert inertia.min() < 0.01  # the feet: the hardest case for explicit coupling
    q0 = bent_pose()
    bank = ActuatorBank(CFG, dt)
    bank.reset(q0)
    bank.set_command(joints_to_actuators(q0 + 0.1))
    history = simulate(bank, q0, inertia, 1.0)
    np.testing.assert_allclose(history[-1], q0 + 0.1, atol=2e-3)
    late = history[-round(0.1 / dt):]
    assert np.max(np.ptp(late, axis=0)) < 1e-4


def test_banks_are_deterministic() -> None:
    def run() -> npt.NDArray[np.float64]:
        bank = ActuatorBank(CFG, DT)
        q0 = bent_pose()
        bank.reset(q0)
        bank.set_command(joints_to_actuators(q0) - 0.1)
        return simulate(bank, q0, np.full(N_JOINTS, 0.1), 0.3)

    assert np.array_equal(run(), run())


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ("pneumatics.knee.bore_m=-0.01", "knee.bore_m"),
        ("pneumatics.knee.rod_m=0.07", "rod_m"),
        ("pneumatics.supply_pressure_pa=90000", "supply_pressure_pa"),
        ("pneumatics.hip_pitch.stiffness_nm_per_rad=-1", "hip_pitch.stiffness_nm_per_rad"),
        ("pneumatics.ankle.damping_nms_per_rad=-1", "ankle.damping_nms_per_rad"),
        ("pneumatics.knee.stroke_m=0.05", "stroke_m"),
        ("pneumatics.ankle.stroke_m=0.05", "stroke_m"),
        ("pneumatics.hip_yaw.mount_ratio=0.9", "hip_yaw.mount_ratio"),
        ("pneumatics.hip_pitch.mount_ratio=1.5", "mount_ratio"),
        ("pneumatics.knee.neutral_rad=3.0", "neutral_rad"),
        ("pneumatics.ankle.pitch_range_rad=[0.5,-0.5]", "pitch_range_rad"),
        ("pneumatics.laminar_pressure_ratio=0.3", "laminar_pressure_ratio"),
        ("pneumatics.valve_time_constant_s=0", "valve_time_constant_s"),
        ("pneumatics.dead_volume_m3=0", "dead_volume_m3"),
        ("pneumatics.heat_capacity_ratio=0.9", "heat_capacity_ratio"),
        ("pneumatics.knee.valve_cd_area_m2=0", "knee.valve_cd_area_m2"),
    ],
)
def test_unphysical_config_is_rejected_naming_the_field(override: str, field: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_config(overrides=[override])
    assert field in str(err.value)


def test_cylinder_groups_follow_the_robot_names() -> None:
    groups = {actuator_group(i) for i in range(len(ACTUATORS))}
    assert groups == {*LEVER_GROUPS, ANKLE_GROUP}
    for i, name in enumerate(ACTUATORS):
        if actuator_group(i) != ANKLE_GROUP:
            assert _kind(name) == actuator_group(i)
    assert set(PEAK_STATIC_LOAD_NM) == {_kind(n) for n in JOINTS}


def _generator():
    spec = importlib.util.spec_from_file_location("make_dexter", URDF_DIR / "make_dexter.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["make_dexter"] = mod  # dataclasses look their module up here
    spec.loader.exec_module(mod)
    return mod


def test_ranges_match_the_urdf_joint_limits() -> None:
    limits = _generator().LIMITS_RAD
    for group in LEVER_GROUPS:
        assert CFG.cylinder(group).range_rad == pytest.approx(limits[group]), group
    assert CFG.ankle.pitch_range_rad == pytest.approx(limits["ankle_pitch"])
    assert CFG.ankle.roll_range_rad == pytest.approx(limits["ankle_roll"])


def test_documented_loads_follow_from_the_urdf() -> None:
    """Recompute the peak static loads of common/config/pneumatics.py from the URDF's figures."""
    gen = _generator()
    g = 9.81
    bodies = gen.leg_bodies()
    leg = sum(b.mass_kg for b in bodies.values())
    total = gen.total_mass_kg()
    hip_links = bodies["hip_yaw_link"].mass_kg + bodies["hip_roll_link"].mass_kg
    below_knee = bodies["shank"].mass_kg + bodies["ankle_link"].mass_kg + bodies["foot"].mass_kg
    below_ankle = bodies["ankle_link"].mass_kg + bodies["foot"].mass_kg
    thigh, shank = gen.THIGH_LENGTH_M, gen.SHANK_LENGTH_M
    torso_arm = gen.HIP_DROP_M + gen.HIP_YAW_TO_ROLL_M
    swing = leg - hip_links
    ankle_drop = gen.ANKLE_HEIGHT_M - gen.FOOT_SIZE_M[2] / 2
    swing_com = (bodies["thigh"].mass_kg * thigh / 2
                 + bodies["shank"].mass_kg * (thigh + shank / 2)
                 + bodies["ankle_link"].mass_kg * (thigh + shank)
                 + bodies["foot"].mass_kg * (thigh + shank + ankle_drop)) / swing
    above_roll = total - leg + bodies["hip_yaw_link"].mass_kg
    side = (gen.TORSO_MASS_KG * gen.HIP_HALF_SPACING_M + leg * 2 * gen.HIP_HALF_SPACING_M)
    above_yaw = total - leg
    loads = {
        "knee": (total - below_knee) * g * shank * math.sin(0.6),
        "hip_pitch": g * (gen.TORSO_MASS_KG * torso_arm * math.sin(0.5)
                          + swing * swing_com * math.sin(0.8)),
        "hip_roll": g * (side + swing * swing_com * math.sin(0.3)
                         + gen.TORSO_MASS_KG * torso_arm * math.sin(0.2)),
        "hip_yaw": g * side * math.sin(0.4),
        "ankle_pitch": (total - below_ankle) * g * 0.12,
        "ankle_roll": (total - below_ankle) * g * 0.035,
    }
    assert above_roll * 0.121 == pytest.approx(side, rel=0.01)
    assert above_yaw * 0.123 == pytest.approx(side, rel=0.01)
    for kind, load in loads.items():
        assert PEAK_STATIC_LOAD_NM[kind] == pytest.approx(load, abs=0.2), kind
