"""Suggested trajectories of the walk (paper 2.3): joint angles, centre of mass, torso attitude.

The walk is generated in Cartesian space from sine-based profiles and turned into joint angles by
leg inverse kinematics, so that the joint suggestion and the COM suggestion describe one motion:

* the pelvis (the midpoint of the hip joints) carries the torso upright at a constant height, the
  height of the standing pose; its forward speed ramps up as (1 - cos) over the first half step,
  coasts at step_length / step_s through the full steps and ramps down over the last half step;
* its lateral position sways with half-cosine transitions: during the step-off it moves sway_m
  to the left (over the left foot, so the right foot can lift); during every swing it moves from
  over the stance foot to over the landing foot; the last half step brings it back to the centre;
* each swing ankle follows a cycloid forward (zero velocity and acceleration at lift-off and
  landing) and a (1 - cos 2 pi tau) / 2 lift of swing_clearance_m; a stance foot does not move;
* every foot stays flat and parallel to the ground, hip yaw stays zero.

The steps: a right half step (the right foot lands step_length ahead), then full steps left,
right, left (each foot lands step_length ahead of the other) and a right half step that closes
the feet. With l the step length and n middle steps the body advances (n + 1) l: 4 x 0.3 = 1.2 m.

Every profile is C1 (most are C2) and starts and ends at rest, so joint angles and velocities are
continuous at every phase boundary and at the hand-over from and back to standing.

Times are seconds relative to the start of the walk (the first step-off slice). Every 10 ms
control time of the walk is tabulated at construction (a lookup, about 1 us); other times are
evaluated exactly (about 0.5 ms). A walk that leaves a URDF joint limit, straightens a knee or
cannot reach a foot position is refused at construction (TrajectoryConfig checks the walk with
no width offset; SuggestedWalk checks its own width offset).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Final

import numpy as np
import numpy.typing as npt

from demewalk.common.kinematics import KinematicsError, kinematics, leg_ik, leg_length_m
from demewalk.common.robot import JOINT_KINDS, JOINTS, LEG_SIDE, LEGS, N_JOINTS, joints_to_actuators

if TYPE_CHECKING:
    # Annotations only: TrajectoryConfig checks its walk with check_walk() as it is validated, so
    # common.config imports this module, which therefore imports nothing of it at run time.
    from demewalk.common.config.controller import TrajectoryConfig

FloatArray = npt.NDArray[np.float64]

#: The suggested torso attitude (roll, pitch, yaw) in rad throughout: upright, facing forward.
TORSO_TARGET_RPY: Final = (0.0, 0.0, 0.0)
#: Control period at which the walk is tabulated (s); other times are evaluated exactly.
CONTROL_DT_S: Final = 0.01
#: The knee never straightens further than this (rad): a straight leg is a kinematic singularity.
MIN_KNEE_RAD: Final = 0.05
#: Feet closer than this (inner edge to inner edge, m) would touch when the stance is narrowed.
MIN_FOOT_GAP_M: Final = 0.01
#: Resolution of the joint-limit check at construction (s).
_CHECK_DT_S: Final = 0.001


class TrajectoryError(KinematicsError):
    """A walk that cannot be produced: out of reach or outside a joint limit."""


def _smooth_step(tau: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(1 - cos pi tau) / 2 on [0, 1], 0 before, 1 after, and its slope d/dtau: C1, flat ends."""
    inside = (tau > 0.0) & (tau < 1.0)
    tau = np.clip(tau, 0.0, 1.0)
    return 0.5 * (1.0 - np.cos(np.pi * tau)), np.where(inside, 0.5 * np.pi * np.sin(np.pi * tau), 0.0)


def _cycloid(tau: FloatArray) -> tuple[FloatArray, FloatArray]:
    """tau - sin(2 pi tau) / 2 pi on [0, 1] and its slope: zero velocity and acceleration at ends."""
    inside = (tau > 0.0) & (tau < 1.0)
    tau = np.clip(tau, 0.0, 1.0)
    value = tau - np.sin(2.0 * np.pi * tau) / (2.0 * np.pi)
    return value, np.where(inside, 1.0 - np.cos(2.0 * np.pi * tau), 0.0)


def _bump(tau: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(1 - cos 2 pi tau) / 2 on [0, 1], zero outside, and its slope: the swing foot's lift."""
    inside = (tau > 0.0) & (tau < 1.0)
    tau = np.clip(tau, 0.0, 1.0)
    value = np.where(inside, 0.5 * (1.0 - np.cos(2.0 * np.pi * tau)), 0.0)
    return value, np.where(inside, np.pi * np.sin(2.0 * np.pi * tau), 0.0)


@dataclass(frozen=True)
class _Swing:
    leg: str
    t0_s: float
    advance_m: float


class SuggestedWalk:
    """The suggested joint angles and COM of one walk, with an optional stance width offset.

    width_offset_m widens the stance symmetrically: each foot moves width_offset_m / 2 outwards
    (negative narrows), reached by hip roll with ankle roll keeping the feet flat.
    """

    def __init__(
        self,
        traj_cfg: TrajectoryConfig,
        width_offset_m: float = 0.0,
        *,
        urdf_path: str | Path | None = None,
    ) -> None:
        self.cfg = traj_cfg
        self.width_offset_m = float(width_offset_m)
        self.kin = kinematics(urdf_path)
        kin = self.kin
        gap = 2 * kin.hip_half_spacing_m + self.width_offset_m - kin.foot_width_m
        if gap < MIN_FOOT_GAP_M:
            raise TrajectoryError(
                f"width_offset_m={self.width_offset_m} leaves {gap * 100:.1f} cm between the feet "
                f"(at least {MIN_FOOT_GAP_M * 100:.0f} cm needed)"
            )
        self.duration_s: float = traj_cfg.duration_s
        self._t_step_off = traj_cfg.step_off_slices * traj_cfg.slice_s
        self._t_step = traj_cfg.step_slices * traj_cfg.slice_s
        self._speed_m_s = traj_cfg.step_length_m / self._t_step
        n = traj_cfg.n_steps
        # Both half steps are of the right leg and the middle alternates from the left.
        legs = ["right" if i % 2 == 0 else "left" for i in range(n)]
        l_m = traj_cfg.step_length_m
        self._swings = tuple(
            _Swing(leg, self._t_step_off + i * self._t_step, l_m if i in (0, n - 1) else 2 * l_m)
            for i, leg in enumerate(legs)
        )
        # Lateral sway: (start time, duration, change) of each half-cosine transition.
        s = traj_cfg.sway_m
        targets = [-s if leg == "right" else s for leg in legs[:-1]] + [0.0]
        sway = [(0.0, self._t_step_off, s)]
        previous = s
        for swing, target in zip(self._swings, targets, strict=True):
            sway.append((swing.t0_s, self._t_step, target - previous))
            previous = target
        self._sway = tuple(sway)

        stand = leg_length_m(kin, traj_cfg.stand_knee_rad)
        # The pelvis is lowered so that the wider stance keeps the standing knee bend exactly.
        self._pelvis_height_m = float(np.sqrt(stand * stand - (self.width_offset_m / 2) ** 2))
        self._foot_y_m = {
            leg: LEG_SIDE[leg] * (kin.hip_half_spacing_m + self.width_offset_m / 2) for leg in LEGS
        }
        self._check()

        n_table = round(self.duration_s / CONTROL_DT_S)
        t_table = np.arange(n_table + 1) * CONTROL_DT_S
        self._table_q, self._table_qd = self._evaluate(t_table)
        self._table_a = joints_to_actuators(self._table_q)
        self._table_com = self.com_at(t_table)
        for arr in (self._table_q, self._table_qd, self._table_a, self._table_com):
            arr.setflags(write=False)
        self.standing_q: FloatArray = self._table_q[0].copy()
        self._n_table = n_table

    # --- Cartesian plan -------------------------------------------------------------------

    def _pelvis_x(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Forward position (m) and speed (m/s) of the pelvis."""
        t_acc, T, v = self._t_step_off, self._t_step, self._speed_m_s
        n_mid = self.cfg.n_middle_steps
        t_dec = t_acc + (n_mid + 1) * T
        tau_acc = np.clip((t - t_acc) / T, 0.0, 1.0)
        coast = np.clip(t - (t_acc + T), 0.0, n_mid * T)
        tau_dec = np.clip((t - t_dec) / T, 0.0, 1.0)
        # Speed ramps v (1 - cos pi tau) / 2 up and v (1 + cos pi tau) / 2 down, and their integrals.
        up = T * (tau_acc / 2 - np.sin(np.pi * tau_acc) / (2 * np.pi))
        down = T * (tau_dec / 2 + np.sin(np.pi * tau_dec) / (2 * np.pi))
        speed = np.where(
            t < t_acc + T,
            0.5 * (1.0 - np.cos(np.pi * tau_acc)),
            np.where(t < t_dec, 1.0, 0.5 * (1.0 + np.cos(np.pi * tau_dec))),
        )
        speed = np.where((t <= t_acc) | (t >= t_dec + T), 0.0, speed)
        return v * (up + coast + down), v * speed

    def _pelvis_y(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Lateral position (m) and velocity (m/s) of the pelvis: the sway."""
        y = np.zeros_like(t)
        vy = np.zeros_like(t)
        for t0, dur, dy in self._sway:
            value, slope = _smooth_step((t - t0) / dur)
            y += dy * value
            vy += dy * slope / dur
        return y, vy

    def _ankle(self, leg: str, t: FloatArray) -> tuple[FloatArray, ...]:
        """Forward position, lift (m) and their rates (m/s) of a leg's ankle from where it stood."""
        x, z, vx, vz = (np.zeros_like(t) for _ in range(4))
        for sw in self._swings:
            if sw.leg == leg:
                tau = (t - sw.t0_s) / self._t_step
                cx, cv = _cycloid(tau)
                bz, bv = _bump(tau)
                x += sw.advance_m * cx
                vx += sw.advance_m * cv / self._t_step
                z += self.cfg.swing_clearance_m * bz
                vz += self.cfg.swing_clearance_m * bv / self._t_step
        return x, z, vx, vz

    def _evaluate(self, ts: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """(n, 12) joint angles (rad) and velocities (rad/s) at times ts (s)."""
        t = np.atleast_1d(np.asarray(ts, dtype=np.float64))
        px, pvx = self._pelvis_x(t)
        py, pvy = self._pelvis_y(t)
        q = np.empty((t.size, N_JOINTS))
        qd = np.empty((t.size, N_JOINTS))
        for leg in LEGS:
            ax, az, avx, avz = self._ankle(leg, t)
            hip_y = py + LEG_SIDE[leg] * self.kin.hip_half_spacing_m
            d = (ax - px, self._foot_y_m[leg] - hip_y, az - self._pelvis_height_m)
            angles, rates = leg_ik(d, (avx - pvx, -pvy, avz), self.kin)
            for kind, value, rate in zip(JOINT_KINDS, angles, rates, strict=True):
                q[:, JOINTS.index(f"{leg}_{kind}")] = value
                qd[:, JOINTS.index(f"{leg}_{kind}")] = rate
        return q, qd

    # --- public evaluation -----------------------------------------------------------------

    def joints_at(self, ts: npt.ArrayLike) -> FloatArray:
        """(n, 12) suggested joint angles (rad) at times ts (s); standing outside the walk."""
        return self._evaluate(ts)[0]

    def joint_velocities_at(self, ts: npt.ArrayLike) -> FloatArray:
        """(n, 12) suggested joint velocities (rad/s) at times ts (s); zero outside the walk."""
        return self._evaluate(ts)[1]

    def com_at(self, ts: npt.ArrayLike) -> FloatArray:
        """(n, 3) suggested COM displacement (m) from its standing position at the walk's start.

        x forward, y left, z up (always 0: the pelvis keeps its height). It is the displacement
        of the pelvis that the joint suggestion produces, lateral sway included; the legs'
        own motion moves the true COM a little differently, which the networks must absorb.
        """
        t = np.atleast_1d(np.asarray(ts, dtype=np.float64))
        return np.stack([self._pelvis_x(t)[0], self._pelvis_y(t)[0], np.zeros_like(t)], axis=1)

    def _table_row(self, t_s: float) -> int | None:
        """Index into the control-time table if t_s is on it (or clamps outside the walk)."""
        k = t_s / CONTROL_DT_S
        kr = round(k)
        # Within 10 ns of a control time counts as on it: t = i * dt - start carries float noise.
        if abs(k - kr) > 1e-6:
            return None
        return min(max(kr, 0), self._n_table)

    def table_row(self, t_s: float) -> int | None:
        """The row of control_tables() that joints(), actuators() and com() return at t_s (s), or
        None if t_s is off the 10 ms control grid (they are then evaluated exactly)."""
        return self._table_row(t_s)

    def control_tables(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The read-only tables of every 10 ms control time of the walk: joint angles (n, 12) rad,
        actuator coordinates (n, 12) rad and COM displacement (n, 3) m, indexed by table_row()."""
        return self._table_q, self._table_a, self._table_com

    def joints(self, t_s: float) -> FloatArray:
        """(12,) suggested joint angles (rad) at t_s (s); the standing pose before and after."""
        k = self._table_row(t_s)
        return self._table_q[k].copy() if k is not None else self.joints_at(t_s)[0]

    def joint_velocities(self, t_s: float) -> FloatArray:
        """(12,) suggested joint velocities (rad/s) at t_s (s); zero before and after."""
        k = self._table_row(t_s)
        return self._table_qd[k].copy() if k is not None else self.joint_velocities_at(t_s)[0]

    def actuators(self, t_s: float) -> FloatArray:
        """(12,) suggested actuator coordinates (rad) at t_s (s): what networks deviate from."""
        k = self._table_row(t_s)
        if k is not None:
            return self._table_a[k].copy()
        return joints_to_actuators(self.joints_at(t_s)[0])

    def com(self, t_s: float) -> FloatArray:
        """(3,) suggested COM displacement (m) at t_s (s); see com_at."""
        k = self._table_row(t_s)
        return self._table_com[k].copy() if k is not None else self.com_at(t_s)[0]

    # --- validation ------------------------------------------------------------------------

    def _check(self) -> None:
        t = np.arange(0.0, self.duration_s + _CHECK_DT_S / 2, _CHECK_DT_S)
        q = self.joints_at(t)
        if not np.all(np.isfinite(q)):
            i = int(np.argwhere(~np.isfinite(q))[0, 0])
            raise TrajectoryError(
                f"the leg cannot reach the suggested foot position at t={t[i]:.3f} s: "
                f"step_length_m={self.cfg.step_length_m} is too long for "
                f"stand_knee_rad={self.cfg.stand_knee_rad}"
            )
        knees = [JOINTS.index(f"{leg}_knee") for leg in LEGS]
        k_min = float(q[:, knees].min())
        if k_min < MIN_KNEE_RAD:
            raise TrajectoryError(
                f"the suggested knee straightens to {k_min:.3f} rad (< {MIN_KNEE_RAD} rad): "
                f"step_length_m={self.cfg.step_length_m} is too long for "
                f"stand_knee_rad={self.cfg.stand_knee_rad}"
            )
        lo, hi = self.kin.limits_rad[:, 0], self.kin.limits_rad[:, 1]
        bad = (q < lo) | (q > hi)
        if bad.any():
            i, j = (int(v) for v in np.argwhere(bad)[0])
            raise TrajectoryError(
                f"the suggested {JOINTS[j]} reaches {q[i, j]:.4f} rad at t={t[i]:.3f} s, outside "
                f"its URDF limit [{lo[j]}, {hi[j]}] rad; change step_length_m, "
                f"swing_clearance_m, sway_m or stand_knee_rad"
            )


def check_walk(
    traj_cfg: TrajectoryConfig,
    width_offset_m: float = 0.0,
    urdf_path: str | Path | None = None,
) -> None:
    """Raise TrajectoryError if the walk is out of reach or leaves a joint limit."""
    SuggestedWalk(traj_cfg, width_offset_m, urdf_path=urdf_path)


def standing_pose(traj_cfg: TrajectoryConfig, width_offset_m: float = 0.0) -> FloatArray:
    """(12,) joint angles (rad) of the standing pose: knees bent, torso upright, feet flat."""
    kin = kinematics()
    stand = leg_length_m(kin, traj_cfg.stand_knee_rad)
    half = width_offset_m / 2
    q = np.empty(N_JOINTS)
    one = np.ones(1)
    for leg in LEGS:
        d = (0.0 * one, LEG_SIDE[leg] * half * one, -np.sqrt(stand * stand - half * half) * one)
        angles, _ = leg_ik(d, (0.0 * one, 0.0 * one, 0.0 * one), kin)
        for kind, value in zip(JOINT_KINDS, angles, strict=True):
            q[JOINTS.index(f"{leg}_{kind}")] = value[0]
    return q
