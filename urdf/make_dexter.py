"""Write `dexter.urdf`: a 12-DOF pneumatic biped modelled on Anybots' Dexter.

Run `python urdf/make_dexter.py` in the checkout (with the project installed, e.g. the Makefile's
.venv) to regenerate the file and, beside it, its SHA-256 (`dexter.urdf.sha256`): both ship in the
package (common/resources.py), and the digest is the robot the default config names. Every link's
inertia is computed from its primitive shape and mass (solid box or solid cylinder), never typed in.

The robot: 45.0 kg, 1.41 m tall standing straight (sole to top of torso), hips 0.18 m apart,
thigh and shank 0.38 m each, ankle axis 0.08 m above the sole, 0.22 x 0.11 m box feet.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

from demewalk.common.robot import JOINT_KINDS, LEGS, LINK_KINDS, TORSO_LINK

OUT = Path(__file__).with_name("dexter.urdf")
OUT_SHA256 = OUT.with_name(OUT.name + ".sha256")

# Dimensions (m) and masses (kg).
TORSO_SIZE_M = (0.22, 0.32, 0.50)
TORSO_MASS_KG = 21.0
HIP_HALF_SPACING_M = 0.09
HIP_DROP_M = 0.27  # torso COM to hip yaw joint
HIP_YAW_TO_ROLL_M = 0.05
THIGH_LENGTH_M, THIGH_RADIUS_M, THIGH_MASS_KG = 0.38, 0.055, 5.0
SHANK_LENGTH_M, SHANK_RADIUS_M, SHANK_MASS_KG = 0.38, 0.045, 3.6
FOOT_SIZE_M = (0.22, 0.11, 0.04)
FOOT_MASS_KG = 1.6
FOOT_FORWARD_OFFSET_M = 0.03  # foot box centre ahead of the ankle axis
ANKLE_HEIGHT_M = 0.08  # ankle axis above the sole
HIP_YAW_LINK = ("cylinder", (0.04, 0.06), 0.6)
HIP_ROLL_LINK = ("box", (0.08, 0.08, 0.06), 0.8)
ANKLE_LINK = ("box", (0.05, 0.05, 0.05), 0.4)

# Joint limits (rad), per kind; signs as documented in common/robot.py.
LIMITS_RAD = {
    "hip_yaw": (-0.6, 0.6),
    "hip_roll": (-0.5, 0.5),
    "hip_pitch": (-1.8, 0.6),
    "knee": (0.0, 2.3),
    "ankle_pitch": (-0.9, 0.7),
    "ankle_roll": (-0.5, 0.5),
}
AXES = {
    "hip_yaw": "0 0 1",
    "hip_roll": "1 0 0",
    "hip_pitch": "0 1 0",
    "knee": "0 1 0",
    "ankle_pitch": "0 1 0",
    "ankle_roll": "1 0 0",
}


@dataclass(frozen=True)
class Body:
    """A link: primitive shape, its size (m), mass (kg) and the offset of its centre (m)."""

    shape: str
    size: tuple[float, ...]
    mass_kg: float
    centre_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def inertia(self) -> tuple[float, float, float]:
        """Principal moments (kg m^2) about the centre, axes aligned with the link frame."""
        m = self.mass_kg
        if self.shape == "box":
            x, y, z = self.size
            return (m * (y * y + z * z) / 12, m * (x * x + z * z) / 12, m * (x * x + y * y) / 12)
        r, h = self.size
        side = m * (3 * r * r + h * h) / 12
        return (side, side, m * r * r / 2)

    def geometry(self) -> str:
        if self.shape == "box":
            return '<box size="{:.4f} {:.4f} {:.4f}"/>'.format(*self.size)
        return '<cylinder radius="{:.4f}" length="{:.4f}"/>'.format(*self.size)


def _xyz(v: tuple[float, float, float]) -> str:
    return " ".join(f"{c:.4f}" for c in v)


def link_xml(name: str, body: Body, colour: str) -> str:
    ixx, iyy, izz = body.inertia()
    origin = f'<origin xyz="{_xyz(body.centre_m)}" rpy="0 0 0"/>'
    return f"""  <link name="{name}">
    <inertial>{origin}<mass value="{body.mass_kg:.4f}"/>
      <inertia ixx="{ixx:.6g}" ixy="0" ixz="0" iyy="{iyy:.6g}" iyz="0" izz="{izz:.6g}"/></inertial>
    <visual>{origin}<geometry>{body.geometry()}</geometry><material name="{colour}"/></visual>
    <collision>{origin}<geometry>{body.geometry()}</geometry></collision>
  </link>
"""


def joint_xml(name: str, kind: str, parent: str, child: str, xyz: tuple[float, float, float]) -> str:
    lo, hi = LIMITS_RAD[kind]
    return f"""  <joint name="{name}" type="revolute">
    <parent link="{parent}"/><child link="{child}"/>
    <origin xyz="{_xyz(xyz)}" rpy="0 0 0"/><axis xyz="{AXES[kind]}"/>
    <limit lower="{lo}" upper="{hi}" effort="2000" velocity="30"/>
    <dynamics damping="0" friction="0"/>
  </joint>
"""


def leg_bodies() -> dict[str, Body]:
    """The six links of one leg, by link kind."""
    return {
        "hip_yaw_link": Body(HIP_YAW_LINK[0], HIP_YAW_LINK[1], HIP_YAW_LINK[2], (0, 0, -0.02)),
        "hip_roll_link": Body(HIP_ROLL_LINK[0], HIP_ROLL_LINK[1], HIP_ROLL_LINK[2]),
        "thigh": Body("cylinder", (THIGH_RADIUS_M, THIGH_LENGTH_M), THIGH_MASS_KG,
                      (0, 0, -THIGH_LENGTH_M / 2)),
        "shank": Body("cylinder", (SHANK_RADIUS_M, SHANK_LENGTH_M), SHANK_MASS_KG,
                      (0, 0, -SHANK_LENGTH_M / 2)),
        "ankle_link": Body(ANKLE_LINK[0], ANKLE_LINK[1], ANKLE_LINK[2]),
        "foot": Body("box", FOOT_SIZE_M, FOOT_MASS_KG,
                     (FOOT_FORWARD_OFFSET_M, 0, -ANKLE_HEIGHT_M + FOOT_SIZE_M[2] / 2)),
    }


def joint_offsets(leg: str) -> list[tuple[float, float, float]]:
    """Origin of each joint in its parent link's frame (m), in JOINT_KINDS order."""
    side = 1.0 if leg == "left" else -1.0
    return [
        (0.0, side * HIP_HALF_SPACING_M, -HIP_DROP_M),
        (0.0, 0.0, -HIP_YAW_TO_ROLL_M),
        (0.0, 0.0, 0.0),
        (0.0, 0.0, -THIGH_LENGTH_M),
        (0.0, 0.0, -SHANK_LENGTH_M),
        (0.0, 0.0, 0.0),
    ]


def total_mass_kg() -> float:
    return TORSO_MASS_KG + len(LEGS) * sum(b.mass_kg for b in leg_bodies().values())


def standing_height_m() -> float:
    """Sole to top of torso with all joints at zero (m)."""
    return (ANKLE_HEIGHT_M + SHANK_LENGTH_M + THIGH_LENGTH_M + HIP_YAW_TO_ROLL_M + HIP_DROP_M
            + TORSO_SIZE_M[2] / 2)


def urdf_text() -> str:
    parts = [
        '<?xml version="1.0"?>\n',
        f"<!-- Generated by urdf/make_dexter.py: {total_mass_kg():.1f} kg, "
        f"{standing_height_m():.2f} m. Do not edit by hand. -->\n",
        '<robot name="dexter">\n',
        '  <material name="body"><color rgba="0.75 0.75 0.8 1"/></material>\n',
        '  <material name="left"><color rgba="0.2 0.45 0.85 1"/></material>\n',
        '  <material name="right"><color rgba="0.85 0.35 0.2 1"/></material>\n',
        link_xml(TORSO_LINK, Body("box", TORSO_SIZE_M, TORSO_MASS_KG), "body"),
    ]
    bodies = leg_bodies()
    for leg in LEGS:
        parent = TORSO_LINK
        for kind, link_kind, xyz in zip(JOINT_KINDS, LINK_KINDS, joint_offsets(leg), strict=True):
            child = f"{leg}_{link_kind}"
            parts.append(joint_xml(f"{leg}_{kind}", kind, parent, child, xyz))
            parts.append(link_xml(child, bodies[link_kind], leg))
            parent = child
    parts.append("</robot>\n")
    return "".join(parts)


def sha256_text(text: str) -> str:
    """The digest file's line for a robot description: `sha256sum` format, so `sha256sum -c` checks it."""
    return f"{hashlib.sha256(text.encode()).hexdigest()}  {OUT.name}\n"


if __name__ == "__main__":
    text = urdf_text()
    OUT.write_bytes(text.encode())
    OUT_SHA256.write_text(sha256_text(text))
    print(f"wrote {OUT} ({total_mass_kg():.1f} kg, {standing_height_m():.2f} m) and {OUT_SHA256.name}")
