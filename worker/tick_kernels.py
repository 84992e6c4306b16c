"""The control tick's arithmetic, written once: sensing, the network inputs, sensor noise, the fall
test and the score terms, as small compiled kernels.

Both ways of running a tick call these: the Python one (World.measure(), ScoreAccumulator, so the
hooks, the GUI and the renderers) and the compiled walk (worker/native_loop.walk_ticks). Their
results must stay bit for bit those of the Python code they replaced, on which every run archive
rests, so each kernel does the operations that code did, in its order:

- scalar arithmetic as Python's floats do it (numba compiles without fast-math, so no reordering and
  no fused multiply-adds); min and max with Python's rules (clip_unit);
- np.sum of a short vector as numpy's pairwise summation does it (pairwise_sum);
- numpy's BLAS products (`masses[1:] @ link_com`, the dot products of np.linalg.norm and of the
  squared joint error) are not done here: the caller hands in their results, from numpy on the
  Python path and from the same BLAS functions called directly on the compiled one
  (worker/c_calls.com_blas, dot_blas), so no kernel depends on which BLAS is trusted.

The kernels read plain arrays (no layout of another module), so numba's cache of each stays valid
on its own; worker/native_loop.py, which calls them from its compiled walk, keys its cache on this
file. tests/test_native_tick.py holds the numpy-reproducing pieces to numpy.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from numba import njit

Vec = npt.NDArray[np.float64]

#: A tick's reading (read_tick): whole-body COM (3, m, world frame), mean of the two foot COMs (3, m),
#: the torso's rotation body to world as three rows (9), roll, pitch, yaw (3, rad), the controller
#: inputs in common.robot.CONTROLLER_INPUTS order (5), the torso's tilt from upright (rad).
RD_COM, RD_FEET, RD_ROWS, RD_RPY, RD_INPUTS, RD_TILT = 0, 3, 6, 15, 18, 23
N_READING = 24
#: Fall limits (fall_test): torso height (m), tilt (rad), joint speed (rad/s).
LIM_HEIGHT, LIM_TILT, LIM_QDOT = 0, 1, 2
#: Below this bound on |q|, |qdot| and |torso position| no sum in the finiteness check can
#: overflow: 27 terms stay far below the largest double.
SAFE_BOUND = 1e300


@njit(cache=True)
def clip_unit(x: float) -> float:
    """max(-1.0, min(1.0, x)) with Python's builtins' rules (the first argument wins a tie or a NaN)."""
    m = 1.0
    if x < m:
        m = x
    r = -1.0
    if m > r:
        r = m
    return r


@njit(cache=True)
def pairwise_sum(a: Vec) -> float:
    """np.sum of a contiguous float64 vector of up to 128 entries, in numpy's order: one running
    sum below 8 entries, else 8 running sums combined pairwise, then the remainder in turn."""
    n = a.shape[0]
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[i]
        return res
    r0, r1, r2, r3, r4, r5, r6, r7 = a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7]
    i = 8
    while i < n - (n % 8):
        r0 += a[i]
        r1 += a[i + 1]
        r2 += a[i + 2]
        r3 += a[i + 3]
        r4 += a[i + 4]
        r5 += a[i + 5]
        r6 += a[i + 6]
        r7 += a[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[i]
        i += 1
    return res


# -- sensing -----------------------------------------------------------------------------------------
@njit(cache=True)
def read_attitude(orn: Vec, vel: Vec, out: Vec) -> None:
    """From the torso's orientation (quaternion x y z w) and COM velocity (m/s, world frame): its
    rotation rows, roll/pitch/yaw (R = Rz(yaw) Ry(pitch) Rx(roll)), the controller inputs (lean is
    pitch and roll; velocity in the heading frame, so that 'forward' follows the robot; yaw) and its
    tilt from upright, into out (RD_* layout)."""
    x, y, z, w = orn[0], orn[1], orn[2], orn[3]
    r = out[RD_ROWS:RD_ROWS + 9]
    r[0], r[1], r[2] = 1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)
    r[3], r[4], r[5] = 2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)
    r[6], r[7], r[8] = 2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)
    roll, pitch, yaw = math.atan2(r[7], r[8]), math.asin(clip_unit(-r[6])), math.atan2(r[3], r[0])
    out[RD_RPY], out[RD_RPY + 1], out[RD_RPY + 2] = roll, pitch, yaw
    c, s = math.cos(yaw), math.sin(yaw)
    out[RD_INPUTS], out[RD_INPUTS + 1] = pitch, roll
    out[RD_INPUTS + 2] = c * vel[0] + s * vel[1]
    out[RD_INPUTS + 3] = -s * vel[0] + c * vel[1]
    out[RD_INPUTS + 4] = yaw
    out[RD_TILT] = math.acos(clip_unit(r[8]))


@njit(cache=True)
def read_tick(pos: Vec, orn: Vec, vel: Vec, mv: Vec, m0: float, inv_mass: float, foot_a: Vec, foot_b: Vec,
              out: Vec) -> None:
    """What World.measure() computes from the raw readings, into out (RD_* layout): the whole-body
    COM from the torso's position pos (m) and mass m0 (kg) and mv, the links' masses times their COMs
    (kg m, numpy's `masses[1:] @ link_com`), over the total mass (1/kg); the mean of the feet's COMs
    foot_a and foot_b (m); read_attitude() of orn and vel."""
    for j in range(3):
        out[RD_COM + j] = (m0 * pos[j] + mv[j]) * inv_mass
        out[RD_FEET + j] = 0.5 * (foot_a[j] + foot_b[j])
    read_attitude(orn, vel, out)


@njit(cache=True)
def add_noise(noise: np.random.Generator, sd: Vec, input_sd: Vec, q: Vec, inputs: Vec, imu: Vec) -> None:
    """Sensor noise of one tick, drawn in World.measure()'s order: the IMU's accelerometer (sd[0],
    m/s^2) and gyro (sd[1], rad/s) into imu (6,), each joint angle's (sd[2], rad) added to q, and
    one tick's integrated IMU error (input_sd, CONTROLLER_INPUTS order) added to the inputs."""
    for j in range(3):
        imu[j] = noise.normal(0.0, sd[0])
    for j in range(3):
        imu[3 + j] = noise.normal(0.0, sd[1])
    for j in range(q.shape[0]):
        q[j] = q[j] + noise.normal(0.0, sd[2])
    for j in range(inputs.shape[0]):
        inputs[j] = inputs[j] + noise.normal(0.0, 1.0) * input_sd[j]


@njit(cache=True)
def reading_bounds(q: Vec, qdot: Vec, pos: Vec) -> tuple[float, float]:
    """(the largest |q|, |qdot| and |pos|, the largest |qdot|), each inf if a value is NaN or infinite:
    with the first below SAFE_BOUND, fall_test() knows every sum is finite without summing."""
    # Written with `not (x <= bound)` so that a NaN makes the bound infinite.
    bound, qdot_max = 0.0, 0.0
    for j in range(q.shape[0]):
        a, b = abs(q[j]), abs(qdot[j])
        if not a <= bound:
            bound = a if a == a else np.inf
        if not b <= bound:
            bound = b if b == b else np.inf
        if not b <= qdot_max:
            qdot_max = b if b == b else np.inf
    for i in range(3):
        a = abs(pos[i])
        if not a <= bound:
            bound = a if a == a else np.inf
    return bound, qdot_max


@njit(cache=True)
def fall_test(q: Vec, qdot: Vec, pos: Vec, tilt: float, other_touch: bool, bound: float, qdot_max: float,
              limits: Vec) -> tuple[bool, bool, bool]:
    """(finite, diverged, fallen) of a tick: joint angles q as measured (rad), rates qdot (rad/s),
    torso position pos (m), tilt (rad), whether a link other than the feet touches the ground, and
    limits (LIM_* layout). bound and qdot_max are reading_bounds() of these readings, or inf where
    not known (or the noise makes q another reading); below SAFE_BOUND no sum is needed."""
    if bound < SAFE_BOUND:
        finite = True
        diverged = qdot_max > limits[LIM_QDOT]
    else:
        finite = math.isfinite(pairwise_sum(qdot) + pairwise_sum(q) + pairwise_sum(pos))
        big = False
        for j in range(qdot.shape[0]):
            if abs(qdot[j]) > limits[LIM_QDOT]:
                big = True
        diverged = (not finite) or big
    fallen = diverged or pos[2] < limits[LIM_HEIGHT] or tilt > limits[LIM_TILT] or other_touch
    return finite, diverged, fallen


# -- the score's terms (worker/scoring.py) ----------------------------------------------------------
@njit(cache=True)
def tick_errors(com: Vec, com0: Vec, com_path: Vec, pos: Vec, feet: Vec, q: Vec, q_path: Vec, com_off: Vec,
                joint_err: Vec) -> float:
    """A tick's offsets from the suggested walk: com_off (3, m) = com - (com0 + com_path), the COM
    against its path from where the walk started; joint_err (rad) = q - q_path. Returns the support
    error (m): the horizontal distance of the torso position pos from the feet's centre."""
    for j in range(3):
        com_off[j] = com[j] - (com0[j] + com_path[j])
    for j in range(q.shape[0]):
        joint_err[j] = q[j] - q_path[j]
    return math.hypot(pos[0] - feet[0], pos[1] - feet[1])


@njit(cache=True)
def add_errors(sums: Vec, square: npt.NDArray[np.int64], roll: float, pitch: float, yaw: float, com_err: float,
               joint_err: Vec, joint_sq: float, support: float) -> None:
    """Add one tick's error terms to sums (scoring.ERROR_TERMS order: pitch, roll, yaw, com, joints,
    support), each squared where square is 1, else its absolute value: torso attitude (rad), COM
    error (m), joint errors (rad; squared: their sum of squares joint_sq, numpy's dot), support (m)."""
    sums[0] += pitch * pitch if square[0] else abs(pitch)
    sums[1] += roll * roll if square[1] else abs(roll)
    sums[2] += yaw * yaw if square[2] else abs(yaw)
    sums[3] += com_err * com_err if square[3] else abs(com_err)
    sums[4] += joint_sq if square[4] else pairwise_sum(np.abs(joint_err))
    sums[5] += support * support if square[5] else abs(support)


@njit(cache=True)
def touches(links: npt.NDArray[np.int64], foot_a: int, foot_b: int) -> tuple[bool, bool, bool]:
    """Which of the robot's links the contact points' links (on the robot's side) are: (foot A
    touches the ground, foot B does, another link does, which is a fall)."""
    a = b = other = False
    for k in range(links.shape[0]):
        if links[k] == foot_a:
            a = True
        elif links[k] == foot_b:
            b = True
        else:
            other = True
    return a, b, other
