"""The physics loop and the walk in compiled code: whole blocks of physics steps, and a trial's whole
walk, in one call from Python each.

packed_block() runs n physics steps of World.step() through pybullet's C API (worker/c_calls.py:
the same C calls, with the same values, as pybullet's Python functions make): the actuator kernel
through its C entry point (pneumatics.bank_step_c), the torques, stepSimulation and the joint read.
After the block the last step's actual-state request also gives what getBaseVelocity,
getBasePositionAndOrientation and getLinkStates return, and a contact request what
getContactPoints(robot, plane) does: World.step() reads the base velocity there anyway, and
World.measure() reads the rest next, with no simulation command in between, so these read-only
requests return the same numbers.

walk_ticks() (through native_binding.NativeTick) runs the walk loop of TrialRunner.run_trial():
per 10 ms tick the sensing, noise, fall test and score terms of worker/tick_kernels.py, the
blend of the networks' forward passes of common/networks.py, the command, then a physics block. It
calls the same kernels the Python tick calls, so the two agree bit for bit by construction; only
numpy's BLAS products are called here directly (worker/c_calls.com_blas, dot_blas), where the
Python path lets numpy call them. It hands over to the Python tick at any tick it cannot do
itself (more contact points than it reads).

numba's cache notices an edit only to a cached function's own file, yet the functions here compile
in those of c_calls.py, tick_kernels.py and common/networks.py. So the two entry points are built
by _keyed(), as closures over a digest of those files: numba keys a cached closure on the values it
closes over, and an edit to any of them compiles the entry points afresh. The addresses of the C
functions are run-time arguments, so the cache holds across processes.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from numba import njit

from demewalk.common import networks
from demewalk.worker import c_calls, tick_kernels
from demewalk.worker.c_calls import (
    ERR_CONTACTS,
    ERR_NOT_CONNECTED,
    ERR_STATE,
    ERR_STEP,
    F_CLOCK,
    LINK_STATE_DOUBLES,
    MAX_CONTACTS,
    SENSE_LINKS,
    SENSE_ORN,
    SENSE_POS,
    SENSE_VEL,
    SENSOR_DOUBLES,
    call_kernel,
    client,
    com_blas,
    dot_blas,
    now_ns,
    read_contacts,
    read_joints,
    read_sensing,
    request_state,
    send_torques,
    step,
)
from demewalk.worker.tick_kernels import (
    N_READING,
    RD_COM,
    RD_FEET,
    RD_INPUTS,
    RD_RPY,
    RD_TILT,
    add_errors,
    add_noise,
    fall_test,
    read_tick,
    reading_bounds,
    tick_errors,
    touches,
)

Vec = npt.NDArray[np.float64]
IntVec = npt.NDArray[np.int64]

#: What the compiled entry points compile in from other files (see the module docstring).
_DEPENDENCIES = hashlib.sha256(b"".join(Path(m.__file__).read_bytes()
                                        for m in (c_calls, tick_kernels, networks) if m.__file__)).hexdigest()


def _keyed(build: Callable[[str], Any]) -> Any:
    """The compiled function build(digest) makes, keyed in numba's cache on _DEPENDENCIES."""
    return build(_DEPENDENCIES)


# The loop's arguments packed into one int64 and one float64 vector, so that a call from Python
# types two arrays rather than thirty arguments (numba's dispatch costs about 70 ns per argument).
# The parts whose length is the number of joints come last, at offsets from layout().
N_FNS = F_CLOCK + 1
(I_SLOT, I_BODY, I_PLANE, I_MODE, I_KERNEL, I_NACT, I_NSUB, I_NJ, I_FOOT_A, I_FOOT_B) = range(N_FNS, N_FNS + 10)
I_OK = N_FNS + 10  # 3 completion codes: a step, an actual-state request, a contact request
I_ARRAYS = I_OK + 3  # 7 kernel array addresses: state, cyl, geo, gas, idx, coef, work
I_PTR = I_ARRAYS + 7  # 2 pointer slots for b3GetStatusActualState
I_CINFO = I_PTR + 2  # struct b3ContactInformation (16 bytes)
I_TIMING = I_CINFO + 2  # 5, see packed_block
I_CLINKS = I_TIMING + 5  # MAX_CONTACTS link indices
I_UIDX = I_CLINKS + MAX_CONTACTS  # then one u-index per joint
D_DT = 0
D_ACCEL = 1  # base acceleration over the block (3, m/s^2)
D_SCRATCH = 4
D_LINK_BUF = D_SCRATCH + SENSOR_DOUBLES
D_CDIST = D_LINK_BUF + LINK_STATE_DOUBLES
D_VAR = D_CDIST + MAX_CONTACTS  # then q, qdot, tau (n each) and the summary, sense last
#: The summary after a block, read from Python with one tolist(): tick_kernels.reading_bounds() of
#: the readings, whether foot A, foot B, any other link touches the plane (1.0 or 0.0; all 0.0 with
#: more than MAX_CONTACTS points, see native_binding.NativeLoop.steps), then the sensing vector
#: (c_calls.SENSE_* layout).
SUM_BOUND, SUM_QDOT_MAX, SUM_TOUCH, SUM_SENSE = 0, 1, 2, 5


@njit(cache=True)
def layout(n: int) -> tuple[int, int, int, int, int, int]:
    """Sizes and offsets that depend on the number of joints n: (len(ints), offset of q, of qdot,
    of tau, of the summary, len(flt)); sense is the summary from SUM_SENSE on."""
    d_q = D_VAR
    d_summary = d_q + 3 * n
    return I_UIDX + n, d_q, d_q + n, d_q + 2 * n, d_summary, d_summary + SUM_SENSE + SENSE_LINKS + 3 * n


@njit(cache=True)
def _read_after(sm: int, status: int, ints: IntVec, flt: Vec) -> int:
    """From a state status: the sensing vector, then the robot's contacts with the plane and the
    summary (SUM_* layout). Returns the number of contact points, or a negative ERR_* code."""
    n = ints[I_NJ]
    _, d_q, d_qdot, _, d_summary, d_end = layout(n)
    q, qdot, summary = flt[d_q:d_q + n], flt[d_qdot:d_qdot + n], flt[d_summary:d_end]
    sense = summary[SUM_SENSE:]
    if status == 0 or not read_sensing(ints[:N_FNS], sm, status, ints[I_PTR:I_PTR + 2], flt[D_LINK_BUF:D_CDIST],
                                       sense):
        return -ERR_STATE
    rc = read_contacts(ints[:N_FNS], sm, ints[I_BODY], ints[I_PLANE], ints[I_OK + 2], ints[I_CINFO:I_CINFO + 2],
                       ints[I_CLINKS:I_CLINKS + MAX_CONTACTS], flt[D_CDIST:D_CDIST + MAX_CONTACTS])
    if rc < 0:
        return -ERR_CONTACTS
    summary[SUM_BOUND], summary[SUM_QDOT_MAX] = reading_bounds(q, qdot, sense[SENSE_POS:SENSE_POS + 3])
    has_a = has_b = other = False
    if rc <= MAX_CONTACTS:
        has_a, has_b, other = touches(ints[I_CLINKS:I_CLINKS + rc], ints[I_FOOT_A], ints[I_FOOT_B])
    summary[SUM_TOUCH], summary[SUM_TOUCH + 1], summary[SUM_TOUCH + 2] = has_a, has_b, other
    return rc


def _build_block(digest: str) -> Any:
    @njit(cache=True)
    def packed_block(n_steps: int, q_in: Vec, qdot_in: Vec, vx: float, vy: float, vz: float, ints: IntVec,
                     flt: Vec) -> int:
        """n_steps >= 1 physics steps of World.step() from joint angles q_in (rad) and rates qdot_in
        (rad/s), on the client, robot, plane and actuator kernel packed in ints and flt (I_*, D_*
        layouts): kernel, torques, stepSimulation, joint read. Then what World.measure() reads next
        (_read_after). Leaves the joints in q, qdot, the last torques (N·m) in tau, and at D_ACCEL the
        base acceleration (m/s^2) over the block from the linear velocity (vx, vy, vz) before it, as
        World.step() computes it. ints[I_TIMING] >= 0 asks for the ns spent in stepSimulation to be
        added to ints[I_TIMING + 1], and those in whole physics steps to ints[I_TIMING + 4]. Returns
        the number of contact points, or a negative ERR_* code."""
        if not digest:  # never: the digest is here for numba's cache key
            return -ERR_STATE
        fns, n = ints[:N_FNS], ints[I_NJ]
        _, d_q, d_qdot, d_tau, d_summary, d_end = layout(n)
        q, qdot, tau = flt[d_q:d_q + n], flt[d_qdot:d_qdot + n], flt[d_tau:d_tau + n]
        sense = flt[d_summary + SUM_SENSE:d_end]
        arrays, timing, uidx = ints[I_ARRAYS:I_ARRAYS + 7], ints[I_TIMING:I_TIMING + 5], ints[I_UIDX:I_UIDX + n]
        sm = client(fns, ints[I_SLOT])
        if sm == 0:
            return -ERR_NOT_CONNECTED
        q[:] = q_in
        qdot[:] = qdot_in
        timed = timing[0] >= 0
        status = 0
        t_block = now_ns(fns, timing[2:4]) if timed else 0
        for _ in range(n_steps):
            call_kernel(ints[I_KERNEL], (arrays[0], arrays[1], arrays[2], arrays[3], arrays[4], arrays[5], arrays[6],
                                         q.ctypes.data, qdot.ctypes.data, tau.ctypes.data, ints[I_NACT], n,
                                         flt[D_DT], ints[I_NSUB]))
            send_torques(fns, sm, ints[I_BODY], ints[I_MODE], uidx, tau)
            t0 = now_ns(fns, timing[2:4]) if timed else 0
            ok = step(fns, sm, ints[I_OK])
            if timed:
                timing[1] += now_ns(fns, timing[2:4]) - t0
            if not ok:
                return -ERR_STEP
            status = request_state(fns, sm, ints[I_BODY], ints[I_OK + 1])
            if status == 0 or not read_joints(fns, sm, status, flt[D_SCRATCH:D_LINK_BUF], q, qdot):
                return -ERR_STATE
        if timed:
            timing[4] += now_ns(fns, timing[2:4]) - t_block
        # The last step's joint read is an actual-state request already: its status serves them all.
        rc = _read_after(sm, status, ints, flt)
        inv = 1.0 / (n_steps * flt[D_DT])
        flt[D_ACCEL] = (sense[SENSE_VEL] - vx) * inv
        flt[D_ACCEL + 1] = (sense[SENSE_VEL + 1] - vy) * inv
        flt[D_ACCEL + 2] = (sense[SENSE_VEL + 2] - vz) * inv
        return rc

    return packed_block


packed_block = _keyed(_build_block)


# Tick plan columns (int64): walk-table row, number of blend parts, then (chromosome, topology) per
# part (a row of the tables of networks.topology_tables); float64: walk time t (s), then the weight
# of each part. A chromosome of -1 is the balancer.
PI_ROW, PI_NPARTS, PI_PARTS = 0, 1, 2
PF_T, PF_WEIGHTS = 0, 1
MAX_PARTS = 2
# Parameters (float64): the fall limits (tick_kernels.LIM_* layout: height m, tilt rad, joint speed
# rad/s), the three sensor noise sizes and the five inputs' (tick_kernels.add_noise), physics dt (s),
# time at the start (s); masses (kg, torso first), then the actuators' orientation signs, follow.
P_LIMITS, P_NOISE, P_INPUT_NOISE, P_DT, P_TIME, P_INV_MASS, P_MASSES = 0, 3, 6, 11, 12, 13, 14
N_PARAMS = P_MASSES
# Settings (int64): steps per control tick, noisy, the nominal column of the kernel state, the six
# error forms (1 = square, 0 = abs) in scoring.ERROR_TERMS order, foot links A and B, the most
# contact points the tick reads itself, and a tick at which to hand over to Python regardless (-1:
# none; tests use it to check that a hand-over mid-walk changes nothing).
(Q_STEPS, Q_NOISY, Q_NOMINAL) = range(3)
Q_FORMS = 3
Q_FOOT_A, Q_FOOT_B, Q_MAX_CONTACTS, Q_HANDOFF_TICK = 9, 10, 11, 12
N_SETTINGS = 13
# Results (int64): the tick reached, how the walk ended (W_*), diverged (at the fall), com0 known,
# contacts after the last physics block, blocks run, whether any tick's reading diverged; (float64)
# the six error sums, com0 (3), the world's time (s) at the end.
R_TICK, R_STATUS, R_DIVERGED, R_HAVE_COM0, R_CONTACTS, R_BLOCKS, R_SAW_DIVERGED = range(7)
N_RESULTS_I = 7
RF_SUMS, RF_COM0, RF_TIME = 0, 6, 9
N_RESULTS_F = 10
#: How a compiled walk ended: the test's end, a fall, or a hand-over to the Python tick at R_TICK
#: (with more contact points than the loop reports, measure() must ask getContactPoints itself).
W_END, W_FELL, W_HANDOFF = 0, 1, 2


def _build_walk(digest: str) -> Any:
    @njit(cache=True)
    def walk_ticks(first_tick: int, n_ticks: int, ints: IntVec, flt: Vec, state: Vec, plan_i: IntVec, plan_f: Vec,
                   genome: npt.NDArray[np.float32], balancer: Vec, offsets: IntVec, topo_i: IntVec, topo_f: Vec,
                   walk_q: Vec, walk_a: Vec, walk_com: Vec, blas: IntVec, params: Vec, settings: IntVec, noise: Any,
                   res_i: IntVec, res_f: Vec) -> int:
        """The walk loop of TrialRunner.run_trial() from a freshly restored world, ticks first_tick..n_ticks,
        on the world packed in ints and flt (its actuator kernel state `state`): per tick what
        World.measure(), the score, Controller.command(), World.set_command() and World.step_control()
        do, with the same kernels. Returns 0 or a negative ERR_* code; the outcome is in res_i and res_f
        (R_*, RF_* layouts)."""
        if not digest:  # never: the digest is here for numba's cache key
            return -ERR_STATE
        n = ints[I_NJ]
        _, d_q, d_qdot, _, d_summary, d_end = layout(n)
        q, qdot, summary = flt[d_q:d_q + n], flt[d_qdot:d_qdot + n], flt[d_summary:d_end]
        sense = summary[SUM_SENSE:]
        pos, orn, vel = sense[SENSE_POS:SENSE_POS + 3], sense[SENSE_ORN:SENSE_ORN + 4], sense[SENSE_VEL:SENSE_VEL + 3]
        link_com = sense[SENSE_LINKS:]
        fa, fb = 3 * ints[I_FOOT_A], 3 * ints[I_FOOT_B]
        foot_a, foot_b = link_com[fa:fa + 3], link_com[fb:fb + 3]
        n_steps, noisy, nominal = settings[Q_STEPS], settings[Q_NOISY] != 0, settings[Q_NOMINAL]
        masses, orientation = params[P_MASSES:P_MASSES + n + 1], params[P_MASSES + n + 1:]
        limits, square = params[P_LIMITS:P_LIMITS + 3], settings[Q_FORMS:Q_FORMS + 6]
        rd, mv, imu = np.empty(N_READING), np.empty(3), np.empty(6)
        qm, err, com_off, total = np.empty(n), np.empty(n), np.empty(3), np.empty(12)
        com0, sums = res_f[RF_COM0:RF_COM0 + 3], res_f[RF_SUMS:RF_SUMS + 6]
        time_s = params[P_TIME]
        res_i[R_BLOCKS] = 0
        # The first measure() after a restore reads everything itself: joints, base, links, contacts.
        sm = client(ints[:N_FNS], ints[I_SLOT])
        if sm == 0:
            return -ERR_NOT_CONNECTED
        status = request_state(ints[:N_FNS], sm, ints[I_BODY], ints[I_OK + 1])
        if status == 0 or not read_joints(ints[:N_FNS], sm, status, flt[D_SCRATCH:D_LINK_BUF], q, qdot):
            return -ERR_STATE
        rc = _read_after(sm, status, ints, flt)
        if rc < 0:
            return rc
        res_i[R_CONTACTS] = rc
        have_bounds = False
        for i in range(first_tick, n_ticks + 1):
            res_i[R_TICK] = i
            if res_i[R_CONTACTS] > settings[Q_MAX_CONTACTS] or i == settings[Q_HANDOFF_TICK]:
                res_i[R_STATUS] = W_HANDOFF
                res_f[RF_TIME] = time_s
                return 0
            # -- World.measure()
            com_blas(blas, masses, link_com.ctypes.data, mv)
            read_tick(pos, orn, vel, mv, masses[0], params[P_INV_MASS], foot_a, foot_b, rd)
            inputs = rd[RD_INPUTS:RD_INPUTS + 5]
            qm[:] = q
            if noisy:
                add_noise(noise, params[P_NOISE:P_NOISE + 3], params[P_INPUT_NOISE:P_INPUT_NOISE + 5], qm, inputs, imu)
            fast = have_bounds and not noisy
            _, diverged, fallen = fall_test(qm, qdot, pos, rd[RD_TILT], summary[SUM_TOUCH + 2] > 0.0,
                                            summary[SUM_BOUND] if fast else np.inf, summary[SUM_QDOT_MAX], limits)
            if diverged:
                res_i[R_SAW_DIVERGED] = 1
            # -- TrialRunner.run_trial()
            t, row = plan_f[i, PF_T], plan_i[i, PI_ROW]
            if t >= -1e-9:
                if res_i[R_HAVE_COM0] == 0:
                    for j in range(3):
                        com0[j] = rd[RD_COM + j] - walk_com[0, j]
                    res_i[R_HAVE_COM0] = 1
                if fallen:
                    res_i[R_STATUS] = W_FELL
                    res_i[R_DIVERGED] = 1 if diverged else 0
                    res_f[RF_TIME] = time_s
                    return 0
                if i == n_ticks:
                    break
                support = tick_errors(rd[RD_COM:RD_COM + 3], com0, walk_com[row], pos, rd[RD_FEET:RD_FEET + 3], qm,
                                      walk_q[row], com_off, err)
                add_errors(sums, square, rd[RD_RPY], rd[RD_RPY + 1], rd[RD_RPY + 2], math.sqrt(dot_blas(blas, com_off)),
                           err, dot_blas(blas, err) if square[4] else 0.0, support)
            # -- Controller.command() and World.set_command(), then World.step_control().
            n_parts = plan_i[i, PI_NPARTS]
            networks.blend(genome, offsets, balancer, topo_i, topo_f, plan_i[i, PI_PARTS:PI_PARTS + 2 * n_parts:2],
                           plan_i[i, PI_PARTS + 1:PI_PARTS + 2 * n_parts:2], plan_f[i, PF_WEIGHTS:PF_WEIGHTS + n_parts],
                           inputs, total)
            for j in range(12):
                state[j, nominal] = (walk_a[row, j] + total[j]) * orientation[j]
            rc = packed_block(n_steps, q, qdot, vel[0], vel[1], vel[2], ints, flt)
            if rc < 0:
                return rc
            time_s += n_steps * params[P_DT]
            res_i[R_CONTACTS] = rc
            res_i[R_BLOCKS] += 1
            have_bounds = True
        res_i[R_STATUS] = W_END
        res_f[RF_TIME] = time_s
        return 0

    return walk_ticks


walk_ticks = _keyed(_build_walk)
