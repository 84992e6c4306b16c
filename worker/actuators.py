"""The robot's 12 pneumatic actuators: cylinder geometry and the bank the PyBullet world drives.

Geometry (per actuator, in its actuator coordinate a of common/robot.py):
- hip yaw, hip roll, hip pitch, knee: a planar lever, a = joint angle. The crank (length l_a =
  moment_arm_m) turns with the child link; the cylinder's other end is fixed at l_b = mount_ratio *
  l_a from the axis. L(a) = sqrt(l_a^2 + l_b^2 - 2 l_a l_b cos(phi0 + a)), r(a) = dL/da =
  l_a l_b sin(phi0 + a) / L, and the cylinder is perpendicular to the crank at neutral_rad, where
  r = l_a is largest.
- ankle inner and outer cylinders: linear in their coordinate, L = L0 + r a (a = pitch -/+ side *
  roll), so the roll arm equals the pitch arm.
The config describes the left leg. The right leg's cylinders are its mirror images: where the
mirror negates an actuator coordinate (hip yaw and hip roll, ACTUATOR_MIRROR_SIGN), the right
cylinder works on c = -a, so L_right(a) = L_left(-a) and its moment arm dL/da is negative. The
piston position is x = L - L_zero, with the joint range centred in the stroke. A positive rod force
F extends the cylinder; the generalised force is (dL/da) F, and the joint torques are
tau = JOINT_TO_ACTUATOR.T @ ((dL/da) F).

Each physics step the bank reads q and qdot, advances the gas over the step with L extrapolated
linearly from the mid-step angle, and returns the mean joint torques to apply during the step.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import numpy.typing as npt

from demewalk.common.config.pneumatics import (
    ANKLE_GROUP,
    LEVER_GROUPS,
    AnkleCylinderConfig,
    LeverCylinderConfig,
    PneumaticConfig,
)
from demewalk.common.robot import (
    ACTUATOR_MIRROR_SIGN,
    ACTUATORS,
    JOINT_KINDS,
    JOINT_TO_ACTUATOR,
    JOINTS,
    KNEE_INDICES,
    LEG_SIDE,
    N_ACTUATORS,
    N_JOINTS,
)
from demewalk.worker import pneumatics as pn

#: The controller never divides by a lever's moment arm below this fraction of its crank.
MIN_ARM_FRACTION = 0.1


def actuator_group(i: int) -> str:
    """Config group of actuator i: its kind for a one-cylinder joint, ANKLE_GROUP for a cylinder
    that shares joints with another (its row of JOINT_TO_ACTUATOR has several entries)."""
    if np.count_nonzero(JOINT_TO_ACTUATOR[i]) > 1:
        return ANKLE_GROUP
    kind = ACTUATORS[i].split("_", 1)[1]
    if kind not in LEVER_GROUPS:
        raise KeyError(f"actuator {ACTUATORS[i]!r} has no cylinder group in PneumaticConfig")
    return kind


def _geometry_row(cyl: LeverCylinderConfig | AnkleCylinderConfig) -> npt.NDArray[np.float64]:
    row = np.zeros(pn.N_GEO)
    if isinstance(cyl, LeverCylinderConfig):
        lo, hi = cyl.range_rad
        span = cyl.length_m(hi) - cyl.length_m(lo)
        row[pn.GEO_LEVER] = 1.0
        row[pn.GEO_CRANK] = cyl.moment_arm_m
        row[pn.GEO_MOUNT] = cyl.moment_arm_m * cyl.mount_ratio
        row[pn.GEO_PHASE] = cyl.phase_rad
        row[pn.GEO_ZERO] = cyl.length_m(lo) - 0.5 * (cyl.stroke_m - span)
    else:
        lo, hi = cyl.actuator_range_rad
        span = cyl.moment_arm_m * (hi - lo)
        row[pn.GEO_CRANK] = cyl.moment_arm_m
        row[pn.GEO_ZERO] = cyl.moment_arm_m * lo - 0.5 * (cyl.stroke_m - span)
    return row


def _joint_map() -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    """JOINT_TO_ACTUATOR as at most two (joint index, coefficient) pairs per actuator."""
    idx = np.zeros((N_ACTUATORS, 2), dtype=np.int64)
    coef = np.zeros((N_ACTUATORS, 2))
    for i in range(N_ACTUATORS):
        (cols,) = np.nonzero(JOINT_TO_ACTUATOR[i])
        if not 1 <= len(cols) <= 2:
            raise ValueError(f"actuator {ACTUATORS[i]!r} depends on {len(cols)} joints; 1 or 2 allowed")
        # A one-joint row repeats its joint with coefficient 0, so that a NaN elsewhere in q
        # stays in its own actuator.
        idx[i] = cols[0]
        for k, j in enumerate(cols):
            idx[i, k], coef[i, k] = j, JOINT_TO_ACTUATOR[i, j]
    return idx, coef


def _as_vector(v: npt.ArrayLike, name: str) -> npt.NDArray[np.float64]:
    arr = np.ascontiguousarray(v, dtype=np.float64)
    if arr.shape != (N_JOINTS,):
        raise ValueError(f"{name} must have shape ({N_JOINTS},), got {arr.shape}")
    return arr


class ActuatorBank:
    """The 12 cylinders with their valves and valve controllers, stepped with the physics.

    Commands are nominal positions in actuator coordinates (rad): with no load each joint settles
    there; under load it behaves like the configured joint-space spring until the pressures
    saturate. Deterministic: the same calls give bit-identical results.
    """

    def __init__(self, cfg: PneumaticConfig, physics_dt_s: float) -> None:
        if not (math.isfinite(physics_dt_s) and 0.0 < physics_dt_s <= 0.05):
            raise ValueError(f"physics_dt_s={physics_dt_s} must be in (0, 0.05] s")
        self.cfg = cfg
        self.physics_dt_s = float(physics_dt_s)
        #: Pneumatic sub-steps per physics step.
        self.n_substeps = max(1, math.ceil(physics_dt_s / cfg.max_substep_s - 1e-9))
        self._gas = pn.gas_params(cfg)
        self._idx, self._coef = _joint_map()
        #: +1, or -1 for a cylinder mounted as the mirror image of the left leg's.
        self._orientation = np.array([
            ACTUATOR_MIRROR_SIGN[i] if LEG_SIDE[name.split("_", 1)[0]] < 0 else 1.0
            for i, name in enumerate(ACTUATORS)
        ])
        # The kernels work in each cylinder's own coordinate c = orientation * a.
        self._coef *= self._orientation[:, None]
        self._cyl = np.zeros((N_ACTUATORS, pn.N_CYL))
        self._geo = np.zeros((N_ACTUATORS, pn.N_GEO))
        for i in range(N_ACTUATORS):
            group = actuator_group(i)
            c = cfg.cylinder(group)
            assert isinstance(c, LeverCylinderConfig | AnkleCylinderConfig)
            # The ankle pair shares the joint spring: pitch and roll stiffness are each the sum of
            # the two cylinders' stiffness in their own coordinates.
            share = 0.5 if group == ANKLE_GROUP else 1.0
            lever = isinstance(c, LeverCylinderConfig)
            self._cyl[i] = pn.cylinder_row(
                c.bore_m, c.rod_m, c.stroke_m, cfg.dead_volume_m3, c.valve_cd_area_m2,
                share * c.stiffness_nm_per_rad, share * c.damping_nms_per_rad,
                c.coulomb_friction_n, c.viscous_friction_n_s_per_m,
                (MIN_ARM_FRACTION if lever else 1.0) * c.moment_arm_m,
            )
            self._geo[i] = _geometry_row(c)
        self._state = np.zeros((N_ACTUATORS, pn.N_STATE))
        self._work = np.zeros((5, N_ACTUATORS))
        #: The arrays pn.bank_step() takes before q and qdot, in its order (state, cyl, geo, gas, idx,
        #: coef, work), for compiled callers of the kernel (worker/native_loop.py). The bank only ever
        #: changes them in place, never rebinds them, so their memory stays where the caller saw it.
        self.kernel_arrays: tuple[npt.NDArray[Any], ...] = (
            self._state, self._cyl, self._geo, self._gas, self._idx, self._coef, self._work)
        self.reset(np.zeros(N_JOINTS))

    def reset(self, q: npt.ArrayLike, a_nom: npt.ArrayLike | None = None) -> None:
        """Joints at q (rad): gas at the pressures the controller holds there with zero load for
        nominal positions a_nom (actuator coordinates, rad; default: those of q), valves at rest."""
        qv = _as_vector(q, "q")
        av = qv @ JOINT_TO_ACTUATOR.T if a_nom is None else _as_vector(a_nom, "a_nom")
        av = av * self._orientation
        pn.bank_reset(self._state, self._cyl, self._geo, self._gas, self._idx, self._coef, qv, av)

    @property
    def orientation(self) -> npt.NDArray[np.float64]:
        """(12,) +1, or -1 for a cylinder mounted as the mirror image of the left leg's: set_command()
        stores a_nom * orientation as the kernel state's nominal position."""
        return self._orientation.copy()

    def set_command(self, a_nom: npt.ArrayLike) -> None:
        """Nominal positions (12,) in actuator coordinates (rad), held until changed."""
        self._state[:, pn.S_NOMINAL] = _as_vector(a_nom, "a_nom") * self._orientation

    def step(self, q: npt.NDArray[np.float64], qdot: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Advance one physics step from joint angles q (rad) and rates qdot (rad/s), both (12,)
        float64; returns the (12,) joint torques (N·m), mean over the step, to apply during it."""
        return pn.bank_step(self._state, self._cyl, self._geo, self._gas, self._idx, self._coef,
                          self._work, q, qdot, self.physics_dt_s, self.n_substeps)

    def vent(self) -> None:
        """Actuators off: both chambers to exhaust until reset(); joints go limp."""
        self._state[:, pn.S_MODE] = pn.MODE_VENT

    def get_state(self) -> npt.NDArray[np.float64]:
        """Flat float64 copy of every state variable, gas, valves and commands."""
        return self._state.ravel().copy()

    def set_state(self, state: npt.ArrayLike) -> None:
        """Restore a get_state() snapshot exactly."""
        arr = np.asarray(state, dtype=np.float64)
        if arr.shape != (self._state.size,):
            raise ValueError(f"state must have shape ({self._state.size},), got {arr.shape}")
        self._state[:] = arr.reshape(self._state.shape)

    def pressures_pa(self) -> npt.NDArray[np.float64]:
        """(12, 2) absolute chamber pressures (Pa), cap side then rod side."""
        out = np.empty((N_ACTUATORS, 2))
        pn.chamber_pressures(self._state, self._cyl, self._gas, out)
        return out

    def temperatures_k(self) -> npt.NDArray[np.float64]:
        """(12, 2) chamber gas temperatures (K), cap side then rod side."""
        s = self._state
        m = s[:, [pn.S_MASS1, pn.S_MASS2]]
        return s[:, [pn.S_ENERGY1, pn.S_ENERGY2]] / (m * self._gas[pn.G_CV])

    def rod_forces_n(self) -> npt.NDArray[np.float64]:
        """(12,) mean rod forces (N, + extending) of the last step; its torques were
        JOINT_TO_ACTUATOR.T @ (moment_arms_m(mid-step angles) * forces)."""
        return self._work[4].copy()

    def piston_positions_m(self, q: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """(12,) piston positions x (m from full retraction) at joint angles q (rad)."""
        return pn.positions_arms(self._geo, self._idx, self._coef, _as_vector(q, "q"))[0]

    def moment_arms_m(self, q: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """(12,) moment arms dL/da (m/rad) in actuator coordinates at joint angles q (rad)."""
        arm = pn.positions_arms(self._geo, self._idx, self._coef, _as_vector(q, "q"))[1]
        return arm * self._orientation


def joint_stall_torques_nm(cfg: PneumaticConfig, rod_side: bool = True) -> dict[str, float]:
    """Stall torque (P_s - P_atm) A r at the neutral angle of each joint kind (N·m), on the rod
    side (the weaker direction) or the cap side; a joint driven by several cylinders sums them."""
    dps = cfg.supply_pressure_pa - cfg.atmospheric_pressure_pa
    out: dict[str, float] = {}
    for j, name in enumerate(JOINTS[: len(JOINT_KINDS)]):
        total = 0.0
        for i in np.nonzero(JOINT_TO_ACTUATOR[:, j])[0]:
            c = cfg.cylinder(actuator_group(int(i)))
            area = c.rod_area_m2 if rod_side else c.cap_area_m2
            total += abs(JOINT_TO_ACTUATOR[i, j]) * dps * area * c.moment_arm_m
        out[name.split("_", 1)[1]] = float(total)
    return out


def _bench_trajectory(
    physics_dt_s: float, n_steps: int
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """A walking-like trajectory: every joint swings 0.2 rad at about 1 Hz, knees bent 0.6 rad."""
    t = np.arange(n_steps)[:, None] * physics_dt_s
    pose = np.zeros(N_JOINTS)
    pose[list(KNEE_INDICES)] = 0.6
    freq = 2.0 * math.pi * (0.8 + 0.05 * np.arange(N_JOINTS))
    qs = pose + 0.2 * np.sin(freq * t)
    qdots = 0.2 * freq * np.cos(freq * t)
    return np.ascontiguousarray(qs), np.ascontiguousarray(qdots)


def measure_kernel_us_per_step(
    cfg: PneumaticConfig | None = None, physics_dt_s: float = 0.002, n_steps: int = 20000,
    batch: int = 200,
) -> float:
    """Median cost (µs) of one physics step of the 12-actuator kernel, sub-steps included, timed
    over batches of `batch` steps run from compiled code after a warm-up."""
    bank = ActuatorBank(cfg or PneumaticConfig(), physics_dt_s)
    qs, qdots = _bench_trajectory(physics_dt_s, n_steps)
    bank.reset(qs[0])
    bank.set_command(qs[n_steps // 2] @ JOINT_TO_ACTUATOR.T)
    args = (bank._state, bank._cyl, bank._geo, bank._gas, bank._idx, bank._coef, bank._work,
            qs, qdots)
    pn.run_steps(*args, 0, min(batch, n_steps), physics_dt_s, bank.n_substeps)
    times = []
    for start in range(0, n_steps - batch + 1, batch):
        t0 = time.perf_counter()
        pn.run_steps(*args, start, batch, physics_dt_s, bank.n_substeps)
        times.append((time.perf_counter() - t0) / batch)
    return float(np.median(times) * 1e6)


def measure_bank_step_us(
    cfg: PneumaticConfig | None = None, physics_dt_s: float = 0.002, n_steps: int = 20000
) -> float:
    """Median cost (µs) of one ActuatorBank.step call from Python, dispatch included."""
    bank = ActuatorBank(cfg or PneumaticConfig(), physics_dt_s)
    qs, qdots = _bench_trajectory(physics_dt_s, n_steps)
    bank.reset(qs[0])
    rows = [(qs[k], qdots[k]) for k in range(n_steps)]
    for q, qd in rows[:100]:
        bank.step(q, qd)
    times = np.empty(n_steps)
    clock = time.perf_counter
    for k, (q, qd) in enumerate(rows):
        t0 = clock()
        bank.step(q, qd)
        times[k] = clock() - t0
    return float(np.median(times) * 1e6)
