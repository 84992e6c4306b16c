"""The robot's names, once: joints, links, actuators, legs, the left-right mirror, and its description file.

Nothing else in the project spells a joint or actuator name; it imports them from here.

Frame convention (world and torso): x forward, y to the robot's left, z up.
Joint axes: yaw about +z, roll about +x, pitch about +y. With the leg hanging down, a positive hip
pitch swings the foot backward (so hip flexion is negative), a positive knee angle bends the shank
backward (knee flexion is positive), and a positive roll moves the foot towards +y.

Actuator coordinates (radians) are the space the controller commands. Hip yaw, hip roll, hip pitch
and knee are one cylinder per joint, so their coordinate is the joint angle. The ankle is driven by
an inner (medial) and an outer (lateral) cylinder together: their coordinates are
    a_inner = pitch - side * roll,   a_outer = pitch + side * roll,
with side = +1 for the left leg and -1 for the right, so that the common mode is pitch, the
difference is roll, and the mirror image of a left-leg command is the same command on the right leg.
"""

from __future__ import annotations

from typing import Final

import numpy as np
import numpy.typing as npt

from demewalk.common.resources import ROBOT_FILE

#: The shipped robot description (urdf/make_dexter.py writes it): the one the suggested walk is
#: checked against, and the world's robot unless world.urdf_path names another.
DEFAULT_URDF: Final = ROBOT_FILE

LEGS: Final = ("left", "right")
LEG_SIDE: Final = {"left": 1.0, "right": -1.0}

JOINT_KINDS: Final = ("hip_yaw", "hip_roll", "hip_pitch", "knee", "ankle_pitch", "ankle_roll")
ACTUATOR_KINDS: Final = ("hip_yaw", "hip_roll", "hip_pitch", "knee", "ankle_inner", "ankle_outer")

#: Joints in PyBullet index order: the URDF lists the left chain, then the right chain.
JOINTS: Final = tuple(f"{leg}_{kind}" for leg in LEGS for kind in JOINT_KINDS)
ACTUATORS: Final = tuple(f"{leg}_{kind}" for leg in LEGS for kind in ACTUATOR_KINDS)
N_JOINTS: Final = len(JOINTS)
N_ACTUATORS: Final = len(ACTUATORS)

TORSO_LINK: Final = "torso"
#: Child link of each joint, same order as JOINTS (PyBullet link index = joint index).
LINK_KINDS: Final = ("hip_yaw_link", "hip_roll_link", "thigh", "shank", "ankle_link", "foot")
LINKS: Final = tuple(f"{leg}_{kind}" for leg in LEGS for kind in LINK_KINDS)
FOOT_LINKS: Final = ("left_foot", "right_foot")


def joint_index(name: str) -> int:
    """PyBullet joint (and child link) index of a joint by name."""
    try:
        return JOINTS.index(name)
    except ValueError:
        raise KeyError(f"unknown joint {name!r}; joints are {', '.join(JOINTS)}") from None


def actuator_index(name: str) -> int:
    """Index of an actuator by name."""
    try:
        return ACTUATORS.index(name)
    except ValueError:
        raise KeyError(f"unknown actuator {name!r}; actuators are {', '.join(ACTUATORS)}") from None


def link_index(name: str) -> int:
    """PyBullet link index (-1 for the torso, which is the base)."""
    if name == TORSO_LINK:
        return -1
    try:
        return LINKS.index(name)
    except ValueError:
        raise KeyError(f"unknown link {name!r}; links are torso, {', '.join(LINKS)}") from None


FOOT_LINK_INDICES: Final = tuple(link_index(n) for n in FOOT_LINKS)
KNEE_INDICES: Final = tuple(joint_index(f"{leg}_knee") for leg in LEGS)

# Joint space <-> actuator space. Both maps are linear; A maps joint angles to actuator coordinates.
_A = np.eye(N_JOINTS)
for _leg in LEGS:
    _s = LEG_SIDE[_leg]
    _p, _r = joint_index(f"{_leg}_ankle_pitch"), joint_index(f"{_leg}_ankle_roll")
    _i, _o = actuator_index(f"{_leg}_ankle_inner"), actuator_index(f"{_leg}_ankle_outer")
    _A[_i, :] = 0.0
    _A[_o, :] = 0.0
    _A[_i, _p], _A[_i, _r] = 1.0, -_s
    _A[_o, _p], _A[_o, _r] = 1.0, +_s
JOINT_TO_ACTUATOR: Final[npt.NDArray[np.float64]] = _A
ACTUATOR_TO_JOINT: Final[npt.NDArray[np.float64]] = np.linalg.inv(_A)
JOINT_TO_ACTUATOR.setflags(write=False)
ACTUATOR_TO_JOINT.setflags(write=False)


def joints_to_actuators(q: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Actuator coordinates (rad) of joint angles q (rad); works on (..., 12) arrays."""
    return np.asarray(q, dtype=np.float64) @ JOINT_TO_ACTUATOR.T


def actuators_to_joints(a: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Joint angles (rad) of actuator coordinates a (rad); works on (..., 12) arrays."""
    return np.asarray(a, dtype=np.float64) @ ACTUATOR_TO_JOINT.T


def _mirror_tables(names: tuple[str, ...], negated_kinds: tuple[str, ...]):
    perm = np.empty(len(names), dtype=np.int64)
    sign = np.ones(len(names))
    for i, name in enumerate(names):
        leg, kind = name.split("_", 1)
        other = "right" if leg == "left" else "left"
        perm[i] = names.index(f"{other}_{kind}")
        if kind in negated_kinds:
            sign[i] = -1.0
    perm.setflags(write=False)
    sign.setflags(write=False)
    return perm, sign


# Reflection in the sagittal (x-z) plane: legs swap, rotations about x and z change sign.
JOINT_MIRROR_PERM, JOINT_MIRROR_SIGN = _mirror_tables(JOINTS, ("hip_yaw", "hip_roll", "ankle_roll"))
ACTUATOR_MIRROR_PERM, ACTUATOR_MIRROR_SIGN = _mirror_tables(ACTUATORS, ("hip_yaw", "hip_roll"))


def mirror_joints(q: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Joint angles of the robot reflected left-right; works on (..., 12) arrays."""
    q = np.asarray(q, dtype=np.float64)
    return q[..., JOINT_MIRROR_PERM] * JOINT_MIRROR_SIGN


def mirror_actuators(a: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Actuator coordinates of the robot reflected left-right; works on (..., 12) arrays."""
    a = np.asarray(a, dtype=np.float64)
    return a[..., ACTUATOR_MIRROR_PERM] * ACTUATOR_MIRROR_SIGN


#: The processed sensor values a network can read (paper 2.5), in the heading frame of the torso:
#: lean_sagittal is torso pitch (rad, + leaning forward), lean_lateral torso roll (rad, + leaning
#: right, i.e. rotated about +x), vel_forward / vel_lateral the torso COM velocity along the heading's
#: x and y (m/s), yaw the torso heading (rad). The mirror negates lean_lateral, vel_lateral and yaw.
CONTROLLER_INPUTS: Final = ("lean_sagittal", "lean_lateral", "vel_forward", "vel_lateral", "yaw")
INPUT_MIRROR_SIGN: Final = np.array([1.0, -1.0, 1.0, -1.0, -1.0])
INPUT_MIRROR_SIGN.setflags(write=False)
