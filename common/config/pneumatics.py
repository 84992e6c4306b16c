"""Config of the pneumatic actuators (owned by the actuator model; see worker/pneumatics.py).

Every number is a physically plausible default, not a measured value of Dexter (see
/work/shared/notes/pneumatics.md); they are meant to be tuned. Units are in the field names.

Sizing of the defaults
----------------------
Each cylinder is sized so that its rod-side (weaker) stall torque (P_s - P_atm) * A2 * r at the
neutral angle is at least 1.5x the peak static load below. The loads are estimated from the URDF
(urdf/make_dexter.py: 45 kg; torso 21 kg, each leg 12 kg = hip links 0.6 + 0.8, thigh 5.0, shank 3.6,
ankle link 0.4, foot 1.6; thigh = shank = 0.38 m; torso COM 0.32 m above the hip pitch/roll axes;
hips 0.18 m apart; toe 0.14 m ahead of the ankle axis, foot 0.11 m wide), in single-leg support,
in a pose harsher than walking:

- knee: the 39.4 kg above the stance knee stand over the ankle, shank 0.6 rad from vertical:
  39.4 * 9.81 * 0.38 * sin(0.6) = 82.9 N·m.
- hip pitch: trunk leaning 0.5 rad, swing leg (10.6 kg below the hip axis, COM 0.436 m below it)
  held 0.8 rad forward: 9.81 * (21 * 0.32 * sin 0.5 + 10.6 * 0.436 * sin 0.8) = 64.1 N·m.
- hip roll: 33.6 kg above the stance hip roll, COM 0.121 m to the swing side of the hip when the
  trunk is upright; plus the swing leg abducted 0.3 rad and the trunk leaning 0.2 rad to the swing
  side: 9.81 * (33.6 * 0.121 + 10.6 * 0.436 * sin 0.3 + 21 * 0.32 * sin 0.2) = 66.2 N·m.
- hip yaw: gravity only loads the yaw axis when it tilts; 0.4 rad of trunk lean with the 33 kg above
  it 0.123 m to the side: 33 * 9.81 * 0.123 * sin 0.4 = 15.5 N·m.
- ankle pitch: the 43 kg above the ankle with their COM 0.12 m ahead of it (near the toe):
  43 * 9.81 * 0.12 = 50.6 N·m; ankle roll: COM 0.035 m to the side: 43 * 9.81 * 0.035 = 14.8 N·m.
  Both ankle cylinders share these (pitch is their common mode, roll their difference), so one
  cylinder carries at most (50.6 + 14.8) / 2 = 32.7 N·m in its own actuator coordinate.

With 7 bar absolute supply (5.99 bar gauge), stall torques at the neutral angle, cap / rod side:

| kind       | bore/rod mm | arm m | stall N·m   | load N·m | needed (1.5x) |
|------------|-------------|-------|-------------|----------|---------------|
| hip yaw    | 32 / 12     | 0.060 | 28.9 / 24.8 | 15.5     | 23.2          |
| hip roll   | 63 / 16     | 0.060 | 112 / 105   | 66.2     | 99.3          |
| hip pitch  | 63 / 16     | 0.060 | 112 / 105   | 64.1     | 96.2          |
| knee       | 63 / 16     | 0.075 | 140 / 131   | 82.9     | 124.4         |
| ankle, one | 50 / 12     | 0.050 | 58.8 / 55.4 | 32.7     | 49.1          |

(The ankle's joint stall torques are twice one cylinder's: 111 N·m in pitch and in roll.) Away from
the neutral angle a lever's moment arm, and so its stall torque, is smaller.

Stiffness and stability
-----------------------
The commanded spring is joint-space: K_theta (N·m/rad) and B_theta (N·m·s/rad) per kind; the valve
controller uses K_x = K_theta / r^2 and B_x = B_theta / r^2 at the current moment arm r, so the
joint stiffness is K_theta at every angle. The ankle's values are those of the ankle pitch joint
and, equally, of the ankle roll joint (roll arm = pitch arm); each ankle cylinder carries half.

The PyBullet coupling is explicit. The smallest effective joint inertias of the URDF (legs hanging,
other joints free: 1 / diag(M^-1)) are 0.005 kg m^2 for ankle roll, 0.010 ankle pitch, 0.045 hip
yaw, 0.12 knee, 0.6 hip pitch, 1.3 hip roll. With the defaults, omega = sqrt((K_theta + k_air r^2)
/ I) gives omega * dt at 2 ms of 0.67 (ankle roll), 0.46 (ankle pitch), <= 0.15 elsewhere, and the
rod friction's slope c = (b + F_c / v_s) r^2 gives c * dt / I <= 0.8; halve both at 1 kHz.
The valve loop lags, so controller damping can destabilise a light link: on the swing foot at 2 ms
keep the ankle's B_theta at about 5 N·m·s/rad (0.1 rad steps limit-cycle from about 8), and the
others within about 1.3x their defaults (1.5x limit-cycles the knee and hip yaw). The fast swing
modes are damped by the rod's viscous friction b instead, which is why b is large here.
The defaults are well damped on the swing inertias and under-damped on stance-like ones (a foot
on the ground rings at a few Hz): damping for stance must come from elsewhere (the balance
network, or an implicit damper in PyBullet). tests/test_actuators.py checks that the defaults
settle on the URDF's swing inertias at 500 Hz and 1 kHz.
"""

from __future__ import annotations

import math

from pydantic import Field, model_validator

from demewalk.common.config.base import Section

#: Config groups of the one-cylinder joints (named like their actuator kinds) and of the ankle pair.
LEVER_GROUPS: tuple[str, ...] = ("hip_yaw", "hip_roll", "hip_pitch", "knee")
ANKLE_GROUP = "ankle"


def critical_pressure_ratio(gamma: float) -> float:
    """Downstream/upstream pressure ratio below which orifice flow is choked (-):
    (2 / (gamma + 1))^(gamma / (gamma - 1)), 0.528 for air."""
    return (2.0 / (gamma + 1.0)) ** (gamma / (gamma - 1.0))


#: Peak static loads (N·m) by joint kind, derived in the module docstring.
PEAK_STATIC_LOAD_NM: dict[str, float] = {
    "hip_yaw": 15.5,
    "hip_roll": 66.2,
    "hip_pitch": 64.1,
    "knee": 82.9,
    "ankle_pitch": 50.6,
    "ankle_roll": 14.8,
}

#: Stall torque required of each joint, as a multiple of its peak static load.
STALL_MARGIN = 1.5

#: Smallest angle (rad) kept between a lever and its toggle point (moment arm zero) over its range.
LEVER_TOGGLE_MARGIN_RAD = 0.02


class CylinderConfig(Section):
    """One kind of double-acting cylinder, its valve and the spring commanded of its joint."""

    bore_m: float = Field(gt=0.0, le=0.3, description="piston diameter")
    rod_m: float = Field(ge=0.0, description="piston rod diameter (rod side is chamber 2)")
    stroke_m: float = Field(gt=0.0, le=1.0)
    moment_arm_m: float = Field(gt=0.0, le=0.5, description="dL/dangle at the neutral angle")
    stiffness_nm_per_rad: float = Field(ge=0.0, description="commanded joint-space spring K_theta")
    damping_nms_per_rad: float = Field(ge=0.0, description="commanded joint-space damping B_theta")
    valve_cd_area_m2: float = Field(gt=0.0, le=1e-3, description="discharge coeff. x full valve area")
    coulomb_friction_n: float = Field(ge=0.0, description="seal friction F_c tanh(v / v_s)")
    viscous_friction_n_s_per_m: float = Field(ge=0.0, description="b: instantaneous damping of the rod")

    @model_validator(mode="after")
    def _rod_fits(self) -> CylinderConfig:
        if self.rod_m >= self.bore_m:
            raise ValueError(f"rod_m={self.rod_m} must be smaller than bore_m={self.bore_m}")
        return self

    @property
    def cap_area_m2(self) -> float:
        """Piston area on the cap side, chamber 1 (m^2)."""
        return math.pi * self.bore_m**2 / 4.0

    @property
    def rod_area_m2(self) -> float:
        """Annular piston area on the rod side, chamber 2 (m^2)."""
        return math.pi * (self.bore_m**2 - self.rod_m**2) / 4.0


class LeverCylinderConfig(CylinderConfig):
    """A cylinder on a planar lever: crank of length moment_arm_m on the joint's child link, the
    cylinder's fixed end mount_ratio times as far from the axis, the cylinder perpendicular to the
    crank at neutral_rad (so that the moment arm there is moment_arm_m, its maximum). Angles are
    the left leg's; the right leg's cylinder is its mirror image (see worker/actuators.py)."""

    mount_ratio: float = Field(gt=1.0, le=50.0, description="fixed-mount distance / crank length")
    neutral_rad: float = Field(ge=-math.pi, le=math.pi)
    range_rad: tuple[float, float] = Field(description="joint range the stroke must cover")

    @model_validator(mode="after")
    def _lever_covers_range(self) -> LeverCylinderConfig:
        lo, hi = self.range_rad
        if not lo < hi:
            raise ValueError(f"range_rad={self.range_rad} must be increasing")
        if not lo <= self.neutral_rad <= hi:
            raise ValueError(f"neutral_rad={self.neutral_rad} lies outside range_rad={self.range_rad}")
        phi_n = math.acos(1.0 / self.mount_ratio)
        phi_lo, phi_hi = phi_n + lo - self.neutral_rad, phi_n + hi - self.neutral_rad
        m = LEVER_TOGGLE_MARGIN_RAD
        if phi_lo < m or phi_hi > math.pi - m:
            raise ValueError(
                f"mount_ratio={self.mount_ratio} with neutral_rad={self.neutral_rad} passes the "
                f"lever's toggle point (zero moment arm) within range_rad={self.range_rad}"
            )
        span = self.length_m(hi) - self.length_m(lo)
        if span > self.stroke_m:
            raise ValueError(
                f"stroke_m={self.stroke_m} is shorter than the {span:.4f} m the lever travels over "
                f"range_rad={self.range_rad}"
            )
        return self

    @property
    def phase_rad(self) -> float:
        """phi0: the crank-to-mount angle is phi0 + joint angle (rad)."""
        return math.acos(1.0 / self.mount_ratio) - self.neutral_rad

    def length_m(self, angle_rad: float) -> float:
        """Mount-to-mount cylinder length L at a joint angle (m)."""
        la = self.moment_arm_m
        lb = la * self.mount_ratio
        return math.sqrt(la * la + lb * lb - 2.0 * la * lb * math.cos(self.phase_rad + angle_rad))


class AnkleCylinderConfig(CylinderConfig):
    """The inner and outer ankle cylinders: L = L0 + moment_arm_m * a in their actuator
    coordinate a (common/robot.py), so the roll arm equals the pitch arm. Stiffness and damping
    are those of the ankle pitch joint and equally of the ankle roll joint; each cylinder gives half."""

    pitch_range_rad: tuple[float, float]
    roll_range_rad: tuple[float, float]

    @model_validator(mode="after")
    def _stroke_covers_range(self) -> AnkleCylinderConfig:
        for name, (lo, hi) in (("pitch_range_rad", self.pitch_range_rad),
                               ("roll_range_rad", self.roll_range_rad)):
            if not lo < hi:
                raise ValueError(f"{name}=({lo}, {hi}) must be increasing")
        lo, hi = self.actuator_range_rad
        span = self.moment_arm_m * (hi - lo)
        if span > self.stroke_m:
            raise ValueError(
                f"stroke_m={self.stroke_m} is shorter than the {span:.4f} m the cylinder travels "
                f"over its actuator range ({lo}, {hi}) rad"
            )
        return self

    @property
    def actuator_range_rad(self) -> tuple[float, float]:
        """Range of a_inner and of a_outer = pitch -/+ roll, for either leg (rad)."""
        roll = max(abs(self.roll_range_rad[0]), abs(self.roll_range_rad[1]))
        return self.pitch_range_rad[0] - roll, self.pitch_range_rad[1] + roll


class PneumaticConfig(Section):
    """Cylinders, valves, air and the nominal-position valve controller (pneumatics.md 1-5)."""

    # Air and supply.
    supply_pressure_pa: float = Field(default=7.0e5, le=5.0e6, description="absolute")
    atmospheric_pressure_pa: float = Field(default=1.013e5, gt=1.0e4, le=2.0e5)
    supply_temperature_k: float = Field(default=293.0, gt=150.0, le=500.0)
    ambient_temperature_k: float = Field(default=293.0, gt=150.0, le=500.0,
                                         description="cylinder walls and the exhaust")
    gas_constant_j_per_kg_k: float = Field(default=287.05, gt=0.0)
    heat_capacity_ratio: float = Field(default=1.4, gt=1.0, le=5.0 / 3.0)
    heat_transfer_w_per_m2_k: float = Field(default=30.0, ge=0.0, le=1000.0)
    dead_volume_m3: float = Field(default=2.0e-6, gt=0.0, le=1e-3, description="each chamber")
    # Valves (one proportional 3/3 valve per chamber).
    valve_time_constant_s: float = Field(default=0.002, gt=0.0, le=0.1)
    valve_leakage_fraction: float = Field(default=0.005, ge=0.0, lt=0.5)
    laminar_pressure_ratio: float = Field(default=0.995, lt=1.0,
                                          description="above it flow falls linearly to 0 at r=1")
    # Friction F_c tanh(v / v_s) + b v on the rod (F_c and b per kind).
    friction_velocity_m_per_s: float = Field(default=0.05, gt=0.0,
                                             description="v_s; keep F_c/v_s*r^2*dt/I < 1")
    # Valve controller: impedance through a pressure servo.
    mean_pressure_fraction: float = Field(default=0.5, gt=0.0, lt=1.0,
                                          description="beta: mean gauge pressure / supply gauge")
    pressure_servo_gain: float = Field(default=4.0, gt=0.0, le=1000.0, description="K_pv")
    # Integration.
    max_substep_s: float = Field(default=0.0005, gt=0.0, le=0.005,
                                 description="pneumatic sub-steps per physics step: ceil(dt/this)")
    # Cylinders by kind.
    hip_yaw: LeverCylinderConfig = LeverCylinderConfig(
        bore_m=0.032, rod_m=0.012, stroke_m=0.080, moment_arm_m=0.060, mount_ratio=4.0,
        neutral_rad=0.0, range_rad=(-0.6, 0.6),
        stiffness_nm_per_rad=100.0, damping_nms_per_rad=6.0, valve_cd_area_m2=7.0e-6,
        coulomb_friction_n=10.0, viscous_friction_n_s_per_m=60.0)
    hip_roll: LeverCylinderConfig = LeverCylinderConfig(
        bore_m=0.063, rod_m=0.016, stroke_m=0.070, moment_arm_m=0.060, mount_ratio=4.0,
        neutral_rad=0.0, range_rad=(-0.5, 0.5),
        stiffness_nm_per_rad=500.0, damping_nms_per_rad=30.0, valve_cd_area_m2=15.0e-6,
        coulomb_friction_n=20.0, viscous_friction_n_s_per_m=200.0)
    hip_pitch: LeverCylinderConfig = LeverCylinderConfig(
        bore_m=0.063, rod_m=0.016, stroke_m=0.125, moment_arm_m=0.060, mount_ratio=4.0,
        neutral_rad=-0.6, range_rad=(-1.8, 0.6),
        stiffness_nm_per_rad=400.0, damping_nms_per_rad=25.0, valve_cd_area_m2=20.0e-6,
        coulomb_friction_n=20.0, viscous_friction_n_s_per_m=200.0)
    knee: LeverCylinderConfig = LeverCylinderConfig(
        bore_m=0.063, rod_m=0.016, stroke_m=0.145, moment_arm_m=0.075, mount_ratio=4.0,
        neutral_rad=0.8, range_rad=(0.0, 2.3),
        stiffness_nm_per_rad=400.0, damping_nms_per_rad=22.0, valve_cd_area_m2=20.0e-6,
        coulomb_friction_n=20.0, viscous_friction_n_s_per_m=200.0)
    ankle: AnkleCylinderConfig = AnkleCylinderConfig(
        bore_m=0.050, rod_m=0.012, stroke_m=0.140, moment_arm_m=0.050,
        pitch_range_rad=(-0.9, 0.7), roll_range_rad=(-0.5, 0.5),
        stiffness_nm_per_rad=400.0, damping_nms_per_rad=4.0, valve_cd_area_m2=15.0e-6,
        coulomb_friction_n=10.0, viscous_friction_n_s_per_m=200.0)

    @model_validator(mode="after")
    def _physical(self) -> PneumaticConfig:
        if self.supply_pressure_pa <= self.atmospheric_pressure_pa:
            raise ValueError(
                f"supply_pressure_pa={self.supply_pressure_pa} must exceed "
                f"atmospheric_pressure_pa={self.atmospheric_pressure_pa}"
            )
        r_crit = critical_pressure_ratio(self.heat_capacity_ratio)
        if self.laminar_pressure_ratio <= r_crit:
            raise ValueError(
                f"laminar_pressure_ratio={self.laminar_pressure_ratio} must lie between the "
                f"critical ratio {r_crit:.4f} and 1"
            )
        return self

    def cylinder(self, group: str) -> CylinderConfig:
        """The cylinder config of a group: hip_yaw, hip_roll, hip_pitch, knee or ankle."""
        if group not in (*LEVER_GROUPS, ANKLE_GROUP):
            raise KeyError(f"unknown cylinder group {group!r}")
        return getattr(self, group)
