"""The physics loop in compiled code: PyBullet's C API called from numba, without its Python wrappers.

Each physics step of World.step() makes the same C calls, with the same values, as pybullet's Python
functions do (examples/pybullet/pybullet.c): setJointMotorControlArray(TORQUE_CONTROL) is
b3JointControlCommandInit2, one b3JointControlSetDesiredForceTorque per joint at its u-index and a
submit; stepSimulation is b3InitStepSimulationCommand and a submit; getJointStates is
b3RequestActualStateCommandInit, a submit and one b3GetJointState per joint. After the block, the last
step's actual-state request also gives what getBaseVelocity, getBasePositionAndOrientation and
getLinkStates return, and a contact request what getContactPoints(robot, plane) returns: World.step() reads the
base velocity there anyway, and World.measure() reads the rest next, with no simulation command in
between, so these read-only requests return the same numbers. The actuator kernel is called through
its C entry point (pneumatics.bank_step_c), so the loop runs whole blocks of physics steps in one call
from Python and saves the wrappers' argument parsing and tuple building.

The C functions' addresses are found by worker/c_symbols.py and trusted only after the check in
worker/native_binding.py, whose NativeLoop and NativeTick are the Python side of this module. The
compiled functions take every address at run time, so numba caches them across processes.

On top of the physics block, walk_ticks() (through NativeTick) runs a trial's whole walk in one
call: per 10 ms tick what World.measure(), the score, the controller's blend of networks and
World.set_command() do, then the block, with the same floating-point operations in the same order
as the Python tick (numpy's BLAS and pairwise sums included, see com_blas), so that every trial
result is bit-identical. It hands over to the Python tick at any tick it cannot do itself (more
contact points than it reads).

Why one long file: numba's cache notices an edit only to a cached function's own file, and bakes
in the module constants a function reads. Every compiled function here calls others of this file
(and the intrinsics made here), and reads the layouts defined here, so they stay together: a
caller cached in another file would keep running a stale copy of what it calls. What is not
compiled (finding and checking the C API, the classes that pack the arguments) lives elsewhere.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

Vec = npt.NDArray[np.float64]

SENSOR_DOUBLES = 9  # struct b3JointSensorState: position, velocity, force/torque[6], motor torque

# Indices into the function address vector handed to the compiled loop: pybullet's C functions in
# C_FUNCTIONS order (worker/c_symbols.find_c_api looks them up), then clock_gettime.
(F_CAN_SUBMIT, F_CONTROL_INIT, F_SET_TORQUE, F_SUBMIT, F_STEP_INIT, F_STATUS_TYPE, F_STATE_INIT,
 F_JOINT_STATE, F_ACTUAL_STATE, F_LINK_STATE, F_CONTACT_INIT, F_CONTACT_BODY_A, F_CONTACT_BODY_B,
 F_CONTACT_INFO, F_CLOCK) = range(15)
C_FUNCTIONS = (
    "b3CanSubmitCommand", "b3JointControlCommandInit2", "b3JointControlSetDesiredForceTorque",
    "b3SubmitClientCommandAndWaitStatus", "b3InitStepSimulationCommand", "b3GetStatusType",
    "b3RequestActualStateCommandInit", "b3GetJointState", "b3GetStatusActualState", "b3GetLinkState",
    "b3InitRequestContactPointInformation", "b3SetContactFilterBodyA", "b3SetContactFilterBodyB",
    "b3GetContactPointInformation",
)
#: struct b3ContactPointData: five ints (flags, body A, body B, link A, link B), padding, then 19
#: doubles; the validation checks this layout against getContactPoints before it is trusted.
_CONTACT_STRIDE = 176
_CONTACT_LINK_A = 12  # byte offset of m_linkIndexA
_CONTACT_DISTANCE = 96  # byte offset of m_contactDistance
#: Contact points the loop reports; with more, World asks getContactPoints itself.
MAX_CONTACTS = 64
#: struct b3LinkState is 33 doubles in pybullet 3.2; the buffer leaves room for a larger one.
_LINK_STATE_DOUBLES = 64
#: The sensing vector the loop fills after its last step: base position (3, m), orientation
#: (4, quaternion x y z w), linear velocity (3, m/s), angular velocity (3, rad/s), then the world
#: position of each link's centre of mass (3 per link, m).
SENSE_POS, SENSE_ORN, SENSE_VEL, SENSE_LINKS = 0, 3, 7, 13

# Failures of the compiled loop (returned negated).
ERR_NOT_CONNECTED, ERR_STEP, ERR_STATE, ERR_CONTACTS = 1, 2, 3, 4


# -- calling C from numba --------------------------------------------------------------------------
def _c_function(restype: types.Type, *argtypes: types.Type) -> Any:
    """An intrinsic call(address, (args...)) that calls the C function at an int64 address.

    Pointers are int64 (same x86-64 calling convention). Addresses are run-time arguments, not
    constants baked into the code, so the compiled loop can be cached across processes.
    """
    n = len(argtypes)

    @intrinsic
    def call(typingctx: Any, addr: types.Type, args: types.Type) -> Any:
        if not isinstance(addr, types.Integer) or not isinstance(args, types.BaseTuple) or len(args) != n:
            return None

        def codegen(context: Any, builder: Any, sig: Any, llargs: Any) -> Any:
            void = restype is types.void
            ret = ir.VoidType() if void else context.get_value_type(restype)
            fnty = ir.FunctionType(ret, [context.get_value_type(t) for t in argtypes])
            fn = builder.inttoptr(llargs[0], fnty.as_pointer())
            vals = [context.cast(builder, builder.extract_value(llargs[1], i), args[i], argtypes[i])
                    for i in range(n)]
            result = builder.call(fn, vals)
            return context.get_dummy_value() if void else result

        return restype(addr, args), codegen

    return call


def _loader(stored: ir.Type, result: types.Type) -> Any:
    """An intrinsic load(address) -> the value of LLVM type `stored` at an int64 address, as `result`.

    An integer narrower than 64 bits is sign-extended (the C int fields the loop reads).
    """
    @intrinsic
    def load(typingctx: Any, addr: types.Type) -> Any:
        if not isinstance(addr, types.Integer):
            return None

        def codegen(context: Any, builder: Any, sig: Any, llargs: Any) -> Any:
            value = builder.load(builder.inttoptr(llargs[0], stored.as_pointer()))
            if isinstance(stored, ir.IntType) and stored.width < 64:
                value = builder.sext(value, ir.IntType(64))
            return value

        return result(addr), codegen

    return load


_load_i64 = _loader(ir.IntType(64), types.int64)  # the int64 stored at an address
_load_i32 = _loader(ir.IntType(32), types.int64)  # the int32 stored at an address, as an int64
_load_f64 = _loader(ir.DoubleType(), types.float64)  # the double stored at an address

_i64, _i32, _f64 = types.int64, types.int32, types.float64
_call_p = _c_function(_i64, _i64)  # handle f(handle)
_call_i_p = _c_function(_i32, _i64)  # int f(handle)
_call_p_pi = _c_function(_i64, _i64, _i32)  # handle f(handle, int)
_call_p_pii = _c_function(_i64, _i64, _i32, _i32)  # handle f(handle, int, int)
_call_i_pid = _c_function(_i32, _i64, _i32, _f64)  # int f(handle, int, double)
_call_p_pp = _c_function(_i64, _i64, _i64)  # handle f(handle, handle)
_call_i_ppip = _c_function(_i32, _i64, _i64, _i32, _i64)  # int f(handle, handle, int, ptr)
_call_i_pppppppp = _c_function(_i32, _i64, _i64, _i64, _i64, _i64, _i64, _i64, _i64)
_call_i_ip = _c_function(_i32, _i32, _i64)  # clock_gettime(clockid, timespec*)
_call_kernel = _c_function(types.void, *[_i64] * 12, _f64, _i64)  # pn.bank_step_c
_call_v_pi = _c_function(types.void, _i64, _i32)  # void f(handle, int)
_call_v_pp = _c_function(types.void, _i64, _i64)  # void f(handle, ptr)

_CLOCK_MONOTONIC = 1  # what time.perf_counter() reads on Linux


@njit(cache=True)
def _now_ns(fns: npt.NDArray[np.int64], ts: npt.NDArray[np.int64]) -> int:
    """CLOCK_MONOTONIC in ns, into the two-int64 timespec buffer ts."""
    _call_i_ip(fns[F_CLOCK], (_CLOCK_MONOTONIC, ts.ctypes.data))
    return ts[0] * 1_000_000_000 + ts[1]


@njit(cache=True)
def _send_torques(fns: npt.NDArray[np.int64], sm: int, body: int, mode: int, uidx: npt.NDArray[np.int64],
                  tau: Vec) -> None:
    """setJointMotorControlArray(body, joints, TORQUE_CONTROL, forces=tau): one command, then submit."""
    cmd = _call_p_pii(fns[F_CONTROL_INIT], (sm, body, mode))
    for j in range(tau.shape[0]):
        _call_i_pid(fns[F_SET_TORQUE], (cmd, uidx[j], tau[j]))
    _call_p_pp(fns[F_SUBMIT], (sm, cmd))


@njit(cache=True)
def _step(fns: npt.NDArray[np.int64], sm: int, step_ok: int) -> bool:
    """stepSimulation(); False unless the server reports the step completed."""
    status = _call_p_pp(fns[F_SUBMIT], (sm, _call_p(fns[F_STEP_INIT], (sm,))))
    return _call_i_p(fns[F_STATUS_TYPE], (status,)) == step_ok


@njit(cache=True)
def _request_state(fns: npt.NDArray[np.int64], sm: int, body: int, state_ok: int) -> int:
    """Submit an actual-state request for body; its status handle, or 0 if it failed."""
    status = _call_p_pp(fns[F_SUBMIT], (sm, _call_p_pi(fns[F_STATE_INIT], (sm, body))))
    if _call_i_p(fns[F_STATUS_TYPE], (status,)) != state_ok:
        return 0
    return status


@njit(cache=True)
def _read_joints(fns: npt.NDArray[np.int64], sm: int, status: int, sensor: Vec, q: Vec, qdot: Vec) -> bool:
    """getJointStates' positions and velocities of joints 0..len(q)-1 from a state status."""
    addr = sensor.ctypes.data
    for j in range(q.shape[0]):
        if _call_i_ppip(fns[F_JOINT_STATE], (sm, status, j, addr)) == 0:
            return False
        q[j] = sensor[0]
        qdot[j] = sensor[1]
    return True


@njit(cache=True)
def _read_sensing(fns: npt.NDArray[np.int64], sm: int, status: int, ptr: npt.NDArray[np.int64], link_buf: Vec,
                  out: Vec) -> bool:
    """From one state status, what getBasePositionAndOrientation (actual q[0:7]), getBaseVelocity
    (actual qdot[0:6]) and getLinkStates (each link's world COM position) return, into out
    (SENSE_* layout)."""
    _call_i_pppppppp(fns[F_ACTUAL_STATE], (status, 0, 0, 0, 0, ptr.ctypes.data, ptr.ctypes.data + 8, 0))
    for i in range(7):
        out[SENSE_POS + i] = _load_f64(ptr[0] + 8 * i)
    for i in range(6):
        out[SENSE_VEL + i] = _load_f64(ptr[1] + 8 * i)
    addr = link_buf.ctypes.data
    for link in range((out.shape[0] - SENSE_LINKS) // 3):
        if _call_i_ppip(fns[F_LINK_STATE], (sm, status, link, addr)) == 0:
            return False
        for i in range(3):
            out[SENSE_LINKS + 3 * link + i] = link_buf[i]
    return True


@njit(cache=True)
def _read_contacts(fns: npt.NDArray[np.int64], sm: int, body_a: int, body_b: int, contact_ok: int,
                   info: npt.NDArray[np.int64], links: npt.NDArray[np.int64], dist: Vec) -> int:
    """getContactPoints(bodyA=body_a, bodyB=body_b): the number of points (-1 if the request failed),
    each point's link index on A and distance (m) into links and dist, up to their length."""
    cmd = _call_p(fns[F_CONTACT_INIT], (sm,))
    _call_v_pi(fns[F_CONTACT_BODY_A], (cmd, body_a))
    _call_v_pi(fns[F_CONTACT_BODY_B], (cmd, body_b))
    status = _call_p_pp(fns[F_SUBMIT], (sm, cmd))
    if _call_i_p(fns[F_STATUS_TYPE], (status,)) != contact_ok:
        return -1
    _call_v_pp(fns[F_CONTACT_INFO], (sm, info.ctypes.data))
    n = _load_i32(info.ctypes.data)
    base = info[1]
    for k in range(min(n, links.shape[0])):
        rec = base + _CONTACT_STRIDE * k
        links[k] = _load_i32(rec + _CONTACT_LINK_A)
        dist[k] = _load_f64(rec + _CONTACT_DISTANCE)
    return n


@njit(cache=True)
def _physics_block(
    n_steps: int, q_in: Vec, qdot_in: Vec, vx: float, vy: float, vz: float,
    fns: npt.NDArray[np.int64], slot_addr: int, body: int, plane: int, torque_mode: int,
    uidx: npt.NDArray[np.int64], status_ok: npt.NDArray[np.int64], kernel: int,
    arrays: npt.NDArray[np.int64], n_act: int,
    dt: float, n_sub: int, q: Vec, qdot: Vec, tau: Vec, sense: Vec, scratch: Vec, link_buf: Vec,
    ptr: npt.NDArray[np.int64], contact_info: npt.NDArray[np.int64], contact_links: npt.NDArray[np.int64],
    contact_dist: Vec, accel: Vec, timing: npt.NDArray[np.int64],
) -> int:
    """n_steps physics steps of World.step() from joint angles q_in (rad) and rates qdot_in (rad/s):
    kernel (pn.bank_step_c at address `kernel`, on the n_act actuators whose state, cyl, geo, gas,
    idx, coef and work arrays are at the addresses in `arrays`), torques, stepSimulation, joint
    read. Then what World.measure() reads next: base pose, velocity and link COMs into sense
    (SENSE_* layout) from one state request, and the robot's contacts with the plane. Leaves the
    joints in q, qdot, the last torques (N·m) in tau, and in accel the base acceleration (m/s^2)
    over the block from the linear velocity (vx, vy, vz) before it, as World.step() computes it.
    status_ok holds the completion codes of a step, a state request and a contact request.
    timing[0] >= 0 asks for the ns spent in stepSimulation to be added to timing[1], and those spent
    in the physics steps as a whole (kernel, torques, stepSimulation, joint read) to timing[4]. Returns the
    number of contact points, or a negative ERR_* code."""
    sm = _load_i64(slot_addr)
    if sm == 0 or _call_i_p(fns[F_CAN_SUBMIT], (sm,)) == 0:
        return -ERR_NOT_CONNECTED
    q[:] = q_in
    qdot[:] = qdot_in
    timed = timing[0] >= 0
    n_joints = q.shape[0]
    status = 0
    t_block = _now_ns(fns, timing[2:4]) if timed else 0
    for _ in range(n_steps):
        _call_kernel(kernel, (arrays[0], arrays[1], arrays[2], arrays[3], arrays[4], arrays[5], arrays[6],
                              q.ctypes.data, qdot.ctypes.data, tau.ctypes.data, n_act, n_joints, dt, n_sub))
        _send_torques(fns, sm, body, torque_mode, uidx, tau)
        t0 = _now_ns(fns, timing[2:4]) if timed else 0
        ok = _step(fns, sm, status_ok[0])
        if timed:
            timing[1] += _now_ns(fns, timing[2:4]) - t0
        if not ok:
            return -ERR_STEP
        status = _request_state(fns, sm, body, status_ok[1])
        if status == 0 or not _read_joints(fns, sm, status, scratch, q, qdot):
            return -ERR_STATE
    if timed:
        timing[4] += _now_ns(fns, timing[2:4]) - t_block
    # getBaseVelocity at the end of World.step(); the pose, link COMs and contacts that measure()
    # reads next come from requests made here instead, as nothing changes the simulation in between.
    # The last step's joint read is such a request already: its status serves them all.
    if n_steps <= 0:
        status = _request_state(fns, sm, body, status_ok[1])
    if status == 0 or not _read_sensing(fns, sm, status, ptr, link_buf, sense):
        return -ERR_STATE
    n_contacts = _read_contacts(fns, sm, body, plane, status_ok[2], contact_info, contact_links, contact_dist)
    inv = 1.0 / (n_steps * dt)
    accel[0] = (sense[SENSE_VEL] - vx) * inv
    accel[1] = (sense[SENSE_VEL + 1] - vy) * inv
    accel[2] = (sense[SENSE_VEL + 2] - vz) * inv
    return n_contacts if n_contacts >= 0 else -ERR_CONTACTS


# The loop's arguments packed into one int64 and one float64 vector, so that a call from Python
# types two arrays rather than thirty arguments (numba's dispatch costs about 70 ns per argument).
# Compiled code must not bake in constants from other modules (numba's cache would not notice them
# change), so the parts whose length is the number of joints come last, at offsets from layout().
N_FNS = F_CLOCK + 1
(I_SLOT, I_BODY, I_PLANE, I_MODE, I_KERNEL, I_NACT, I_NSUB, I_NJ, I_FOOT_A, I_FOOT_B) = range(N_FNS, N_FNS + 10)
I_OK = N_FNS + 10  # 3 completion codes
I_ARRAYS = I_OK + 3  # 7 kernel array addresses
I_PTR = I_ARRAYS + 7  # 2 pointer slots for b3GetStatusActualState
I_CINFO = I_PTR + 2  # struct b3ContactInformation (16 bytes)
I_TIMING = I_CINFO + 2  # 5, see _physics_block
I_CLINKS = I_TIMING + 5  # MAX_CONTACTS link indices
I_UIDX = I_CLINKS + MAX_CONTACTS  # then one u-index per joint
D_DT = 0
D_FEET = 1  # mean of the two foot COMs (3, m)
D_ACCEL = 4  # base acceleration over the block (3, m/s^2)
D_SCRATCH = 7
D_LINK_BUF = D_SCRATCH + SENSOR_DOUBLES
D_CDIST = D_LINK_BUF + _LINK_STATE_DOUBLES
D_VAR = D_CDIST + MAX_CONTACTS  # then q, qdot, tau (n each) and the summary, sense last
#: The summary after a block, read from Python with one tolist(): the largest |q|, |qdot|, |base
#: position| (inf if any is NaN or infinite), the largest |qdot| (rad/s), whether foot A, foot B,
#: any other link touches the plane (1.0 or 0.0; all 0.0 with more than MAX_CONTACTS points, see
#: native_binding.NativeLoop.steps), then the sensing vector (SENSE_* layout).
SUM_BOUND, SUM_QDOT_MAX, SUM_TOUCH, SUM_SENSE = 0, 1, 2, 5


@njit(cache=True)
def layout(n: int) -> tuple[int, int, int, int, int, int]:
    """Sizes and offsets that depend on the number of joints n: (len(ints), offset of q, of qdot,
    of tau, of the summary, len(flt)); sense is the summary from SUM_SENSE on."""
    d_q = D_VAR
    d_summary = d_q + 3 * n
    return I_UIDX + n, d_q, d_q + n, d_q + 2 * n, d_summary, d_summary + SUM_SENSE + SENSE_LINKS + 3 * n


@njit(cache=True)
def packed_block(n_steps: int, q_in: Vec, qdot_in: Vec, vx: float, vy: float, vz: float,
                  ints: npt.NDArray[np.int64], flt: Vec) -> int:
    """_physics_block() with its arguments unpacked from the I_* and D_* layouts of ints and flt,
    then the extras measure() uses (the summary's first entries, D_FEET)."""
    n = ints[I_NJ]
    _, d_q, d_qdot, d_tau, d_summary, d_end = layout(n)
    q, qdot, summary = flt[d_q:d_q + n], flt[d_qdot:d_qdot + n], flt[d_summary:d_end]
    sense = summary[SUM_SENSE:]
    rc = _physics_block(
        n_steps, q_in, qdot_in, vx, vy, vz, ints[:N_FNS], ints[I_SLOT], ints[I_BODY], ints[I_PLANE],
        ints[I_MODE], ints[I_UIDX:I_UIDX + n], ints[I_OK:I_OK + 3], ints[I_KERNEL], ints[I_ARRAYS:I_ARRAYS + 7],
        ints[I_NACT], flt[D_DT], ints[I_NSUB], q, qdot, flt[d_tau:d_tau + n], sense,
        flt[D_SCRATCH:D_LINK_BUF], flt[D_LINK_BUF:D_CDIST], ints[I_PTR:I_PTR + 2], ints[I_CINFO:I_CINFO + 2],
        ints[I_CLINKS:I_CLINKS + MAX_CONTACTS], flt[D_CDIST:D_CDIST + MAX_CONTACTS], flt[D_ACCEL:D_ACCEL + 3],
        ints[I_TIMING:I_TIMING + 5])
    if rc < 0:
        return rc
    # Written with `not (x <= bound)` so that a NaN makes the bound infinite.
    bound, qdot_max = 0.0, 0.0
    for j in range(n):
        a, b = abs(q[j]), abs(qdot[j])
        if not a <= bound:
            bound = a if a == a else np.inf
        if not b <= bound:
            bound = b if b == b else np.inf
        if not b <= qdot_max:
            qdot_max = b if b == b else np.inf
    for i in range(3):
        a = abs(sense[SENSE_POS + i])
        if not a <= bound:
            bound = a if a == a else np.inf
    summary[SUM_BOUND], summary[SUM_QDOT_MAX] = bound, qdot_max
    # 0.5 * (a + b) per coordinate, the operations World.measure() does on the two foot COMs.
    foot_a, foot_b = ints[I_FOOT_A], ints[I_FOOT_B]
    for i in range(3):
        flt[D_FEET + i] = 0.5 * (sense[SENSE_LINKS + 3 * foot_a + i] + sense[SENSE_LINKS + 3 * foot_b + i])
    has_a = has_b = other = 0.0
    if rc <= MAX_CONTACTS:
        for k in range(rc):
            link = ints[I_CLINKS + k]
            if link == foot_a:
                has_a = 1.0
            elif link == foot_b:
                has_b = 1.0
            else:
                other = 1.0
    summary[SUM_TOUCH], summary[SUM_TOUCH + 1], summary[SUM_TOUCH + 2] = has_a, has_b, other
    return rc


@njit(cache=True)
def read_probe(fns: npt.NDArray[np.int64], slot_addr: int, body: int, q: Vec, qdot: Vec, scratch: Vec) -> int:
    """Validation, read-only: the joints of `body` through the handle at slot_addr; returns the
    state request's status type, or -1 if there is no handle or the read failed."""
    sm = _load_i64(slot_addr)
    if sm == 0 or _call_i_p(fns[F_CAN_SUBMIT], (sm,)) == 0:
        return -1
    status = _call_p_pp(fns[F_SUBMIT], (sm, _call_p_pi(fns[F_STATE_INIT], (sm, body))))
    status_type = _call_i_p(fns[F_STATUS_TYPE], (status,))
    return status_type if _read_joints(fns, sm, status, scratch, q, qdot) else -1


@njit(cache=True)
def probe(
    fns: npt.NDArray[np.int64], slot_addr: int, body: int, plane: int, torque_mode: int,
    uidx: npt.NDArray[np.int64], torques: Vec, q: Vec, qdot: Vec, status_types: npt.NDArray[np.int64],
    scratch: Vec, sense: Vec, contact_links: npt.NDArray[np.int64], contact_dist: Vec,
) -> int:
    """Validation with the loop's own helpers: read the joints, then per row of torques send them,
    step and read the joints again, then the sensing vector and the contacts. Records the status
    types of the first read, the first step and the contact request; returns the number of
    contacts, or -1 on a failure."""
    sm = _load_i64(slot_addr)
    if sm == 0 or _call_i_p(fns[F_CAN_SUBMIT], (sm,)) == 0:
        return -1
    status = _call_p_pp(fns[F_SUBMIT], (sm, _call_p_pi(fns[F_STATE_INIT], (sm, body))))
    status_types[1] = _call_i_p(fns[F_STATUS_TYPE], (status,))
    if not _read_joints(fns, sm, status, scratch, q[0], qdot[0]):
        return -1
    for k in range(torques.shape[0]):
        _send_torques(fns, sm, body, torque_mode, uidx, torques[k])
        status = _call_p_pp(fns[F_SUBMIT], (sm, _call_p(fns[F_STEP_INIT], (sm,))))
        if k == 0:
            status_types[0] = _call_i_p(fns[F_STATUS_TYPE], (status,))
        status = _request_state(fns, sm, body, status_types[1])
        if status == 0 or not _read_joints(fns, sm, status, scratch, q[k + 1], qdot[k + 1]):
            return -1
    status = _request_state(fns, sm, body, status_types[1])
    if status == 0 or not _read_sensing(fns, sm, status, np.zeros(2, dtype=np.int64),
                                        np.zeros(_LINK_STATE_DOUBLES), sense):
        return -1
    cmd = _call_p(fns[F_CONTACT_INIT], (sm,))
    _call_v_pi(fns[F_CONTACT_BODY_A], (cmd, body))
    _call_v_pi(fns[F_CONTACT_BODY_B], (cmd, plane))
    status = _call_p_pp(fns[F_SUBMIT], (sm, cmd))
    status_types[2] = _call_i_p(fns[F_STATUS_TYPE], (status,))
    return _read_contacts(fns, sm, body, plane, status_types[2], np.zeros(2, dtype=np.int64), contact_links,
                          contact_dist)


# -- the whole control tick in compiled code -------------------------------------------------------
# World.measure(), the controller and the score make a few numpy calls whose results depend on how
# numpy computes them: `masses[1:] @ link_com` and the dot product inside np.linalg.norm go to its
# BLAS (OpenBLAS, whose kernels sum in their own order and fuse multiplies and adds), and np.sum uses
# pairwise summation. The compiled tick calls the very BLAS functions numpy loaded, with the arguments
# numpy passes, and sums as numpy's pairwise code does for these sizes; the BLAS calls are checked
# against numpy once per process (native_binding.blas_api()) and tests hold every piece to numpy bit for bit.
_CBLAS_ROW_MAJOR, _CBLAS_TRANS = 101, 112
_call_dgemv = _c_function(types.void, _i32, _i32, _i64, _i64, _f64, _i64, _i64, _i64, _i64, _f64, _i64, _i64)
_call_ddot = _c_function(_f64, _i64, _i64, _i64, _i64, _i64)
#: Indices into the BLAS address vector (worker/native_binding.blas_api): BLAS_FUNCTIONS' order.
B_DGEMV, B_DDOT = 0, 1
BLAS_FUNCTIONS = ("scipy_cblas_dgemv64_", "scipy_cblas_ddot64_")


@njit(cache=True)
def com_blas(fns: npt.NDArray[np.int64], masses: Vec, link_com_addr: int, y: Vec) -> None:
    """y = masses[1:] @ link_com as numpy's matmul computes it: one dgemv of the (n, 3) row-major
    link COMs at link_com_addr, transposed, against the link masses (masses[0] is the torso's)."""
    y[:] = 0.0
    _call_dgemv(fns[B_DGEMV], (_CBLAS_ROW_MAJOR, _CBLAS_TRANS, masses.shape[0] - 1, 3, 1.0, link_com_addr, 3,
                               masses.ctypes.data + 8, 1, 0.0, y.ctypes.data, 1))


@njit(cache=True)
def dot_blas(fns: npt.NDArray[np.int64], x: Vec) -> float:
    """np.dot(x, x) of a contiguous float64 vector: numpy's ddot."""
    return _call_ddot(fns[B_DDOT], (x.shape[0], x.ctypes.data, 1, x.ctypes.data, 1))


@njit(cache=True)
def _pairwise_sum(a: Vec) -> float:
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


@njit(cache=True)
def _clip_unit(x: float) -> float:
    """max(-1.0, min(1.0, x)) with Python's builtins' rules (the first argument wins a tie or a NaN)."""
    m = 1.0
    if x < m:
        m = x
    r = -1.0
    if m > r:
        r = m
    return r


@njit(cache=True)
def _forward(w: npt.NDArray[Any], x: Vec, in_idx: npt.NDArray[np.int64], in_sign: Vec, n_in: int, n_hidden: int,
             n_out: int, conn: npt.NDArray[np.int64], conn_sign: Vec, n_conn: int, scale: float, dev: Vec) -> None:
    """demewalk.common.networks' forward pass with the same operations in the same order, into dev (12,):
    hidden tanh layer, bounded outputs scattered onto the actuators. A test holds the two equal."""
    row1 = n_in + 1
    hidden = np.empty(n_hidden)
    for j in range(n_hidden):
        base = j * row1
        s = np.float64(w[base + n_in])
        for i in range(n_in):
            s += np.float64(w[base + i]) * (in_sign[i] * x[in_idx[i]])
        hidden[j] = np.tanh(s)
    off = n_hidden * row1
    row2 = n_hidden + 1
    out = np.empty(n_out)
    for k in range(n_out):
        base = off + k * row2
        s = np.float64(w[base + n_hidden])
        for j in range(n_hidden):
            s += np.float64(w[base + j]) * hidden[j]
        out[k] = scale * np.tanh(s)
    dev[:] = 0.0
    for c in range(n_conn):
        dev[conn[c, 1]] += conn_sign[c] * out[conn[c, 0]]


# Tick plan columns (int64): walk-table row, number of blend parts, then (chromosome, topology) per
# part; float64: walk time t (s), then the weight of each part. A chromosome of -1 is the balancer.
PI_ROW, PI_NPARTS, PI_PARTS = 0, 1, 2
PF_T, PF_WEIGHTS = 0, 1
MAX_PARTS = 2
# Topology table columns: number of inputs, hidden neurons, outputs, output connections.
TT_NIN, TT_NHID, TT_NOUT, TT_NCONN = 0, 1, 2, 3
# Parameters (float64): fall height (m), fall tilt (rad), max joint speed (rad/s), the three noise
# sizes, the five inputs' noise factors, physics dt (s), time at the start (s).
(P_FALL_H, P_FALL_TILT, P_MAX_QDOT, P_NOISE_ACC, P_NOISE_GYRO, P_NOISE_Q) = range(6)
P_INPUT_NOISE = 6
P_DT = 11
P_TIME = 12
N_PARAMS = 13
# Settings (int64): steps per control tick, noisy, the nominal column of the kernel state, the six
# error forms (1 = square, 0 = abs) in scoring.ERROR_TERMS order, foot links A and B, the most
# contact points the tick reads itself, and a tick at which to hand over to Python regardless (-1:
# none; tests use it to check that a hand-over mid-walk changes nothing).
(Q_STEPS, Q_NOISY, Q_NOMINAL) = range(3)
Q_FORMS = 3
Q_FOOT_A, Q_FOOT_B, Q_MAX_CONTACTS, Q_HANDOFF_TICK = 9, 10, 11, 12
N_SETTINGS = 13
# Results (int64): the tick reached, how the block ended (W_*), diverged (at the fall), com0 known,
# contacts after the last physics block, blocks run, whether any tick's reading diverged; (float64)
# the six error sums, com0 (3), the world's time (s) at the end.
R_TICK, R_STATUS, R_DIVERGED, R_HAVE_COM0, R_CONTACTS, R_BLOCKS, R_SAW_DIVERGED = range(7)
N_RESULTS_I = 7
RF_SUMS, RF_COM0, RF_TIME = 0, 6, 9
N_RESULTS_F = 10
#: How a compiled walk ended: the test's end, a fall, or a hand-over to the Python tick at R_TICK
#: (with more contact points than the loop reports, measure() must ask getContactPoints itself).
W_END, W_FELL, W_HANDOFF = 0, 1, 2
_SAFE_BOUND_C = 1e300  # World._SAFE_BOUND


@njit(cache=True)
def walk_ticks(
    first_tick: int, n_ticks: int, ints: npt.NDArray[np.int64], flt: Vec, state: Vec,
    plan_i: npt.NDArray[np.int64], plan_f: Vec, genome: npt.NDArray[np.float32], balancer: Vec,
    offsets: npt.NDArray[np.int64], topo_dims: npt.NDArray[np.int64], topo_in: npt.NDArray[np.int64],
    topo_sign: Vec, topo_conn: npt.NDArray[np.int64], topo_conn_sign: Vec, topo_scale: Vec,
    masses: Vec, inv_mass: float, walk_q: Vec, walk_a: Vec, walk_com: Vec, orientation: Vec,
    blas: npt.NDArray[np.int64], params: Vec, settings: npt.NDArray[np.int64], noise: Any,
    res_i: npt.NDArray[np.int64], res_f: Vec,
) -> int:
    """The walk loop of TrialRunner.run_trial() from a freshly restored world, ticks first_tick..n_ticks:
    per tick what World.measure(), the score, Controller.command(), World.set_command() and
    World.step_control() do, with the same operations in the same order. Returns 0 or a negative
    ERR_* code; the outcome is in res_i and res_f (R_*, RF_* layouts)."""
    n = ints[I_NJ]
    _, d_q, d_qdot, _, d_summary, d_end = layout(n)
    q, qdot, summary = flt[d_q:d_q + n], flt[d_qdot:d_qdot + n], flt[d_summary:d_end]
    sense = summary[SUM_SENSE:]
    fns = ints[:N_FNS]
    foot_a, foot_b = settings[Q_FOOT_A], settings[Q_FOOT_B]
    n_steps, noisy, nominal = settings[Q_STEPS], settings[Q_NOISY] != 0, settings[Q_NOMINAL]
    link_com_addr = sense.ctypes.data + 8 * SENSE_LINKS
    la, lb = SENSE_LINKS + 3 * foot_a, SENSE_LINKS + 3 * foot_b
    com, mv, feet = np.empty(3), np.empty(3), np.empty(3)
    qm, err, diff3 = np.empty(n), np.empty(n), np.empty(3)
    inputs, dev, total, cmd = np.empty(5), np.empty(12), np.empty(12), np.empty(12)
    com0 = res_f[RF_COM0:RF_COM0 + 3]
    sums = res_f[RF_SUMS:RF_SUMS + 6]
    time_s = params[P_TIME]
    res_i[R_BLOCKS] = 0
    # The first measure() after a restore reads everything itself: joints, base, links, contacts.
    sm = _load_i64(ints[I_SLOT])
    if sm == 0 or _call_i_p(fns[F_CAN_SUBMIT], (sm,)) == 0:
        return -ERR_NOT_CONNECTED
    status = _request_state(fns, sm, ints[I_BODY], ints[I_OK + 1])
    if status == 0 or not _read_joints(fns, sm, status, flt[D_SCRATCH:D_LINK_BUF], q, qdot):
        return -ERR_STATE
    if not _read_sensing(fns, sm, status, ints[I_PTR:I_PTR + 2], flt[D_LINK_BUF:D_CDIST], sense):
        return -ERR_STATE
    rc = _read_contacts(fns, sm, ints[I_BODY], ints[I_PLANE], ints[I_OK + 2], ints[I_CINFO:I_CINFO + 2],
                        ints[I_CLINKS:I_CLINKS + MAX_CONTACTS], flt[D_CDIST:D_CDIST + MAX_CONTACTS])
    if rc < 0:
        return -ERR_CONTACTS
    res_i[R_CONTACTS] = rc
    have_bounds = False
    for i in range(first_tick, n_ticks + 1):
        res_i[R_TICK] = i
        n_contacts = res_i[R_CONTACTS]
        if n_contacts > settings[Q_MAX_CONTACTS] or i == settings[Q_HANDOFF_TICK]:
            res_i[R_STATUS] = W_HANDOFF
            res_f[RF_TIME] = time_s
            return 0
        # A link other than the feet on the plane is a fall (which foot touches, nothing here reads).
        other = False
        for k in range(n_contacts):
            link = ints[I_CLINKS + k]
            if link != foot_a and link != foot_b:
                other = True
        # -- World.measure()
        com_blas(blas, masses, link_com_addr, mv)
        m0 = masses[0]
        for j in range(3):
            com[j] = (m0 * sense[SENSE_POS + j] + mv[j]) * inv_mass
            feet[j] = 0.5 * (sense[la + j] + sense[lb + j])
        x, y, z, w = sense[SENSE_ORN], sense[SENSE_ORN + 1], sense[SENSE_ORN + 2], sense[SENSE_ORN + 3]
        r00 = 1 - 2 * (y * y + z * z)
        r10 = 2 * (x * y + z * w)
        r20 = 2 * (x * z - y * w)
        r21 = 2 * (y * z + x * w)
        r22 = 1 - 2 * (x * x + y * y)
        pitch = math.asin(_clip_unit(-r20))
        roll, yaw = math.atan2(r21, r22), math.atan2(r10, r00)
        c, s = math.cos(yaw), math.sin(yaw)
        v0, v1 = sense[SENSE_VEL], sense[SENSE_VEL + 1]
        inputs[0], inputs[1] = pitch, roll
        inputs[2] = c * v0 + s * v1
        inputs[3] = -s * v0 + c * v1
        inputs[4] = yaw
        qm[:] = q
        if noisy:
            # The IMU's accelerometer and gyro draws come first; nothing in a trial reads the IMU.
            for _ in range(3):
                noise.normal(0.0, params[P_NOISE_ACC])
            for _ in range(3):
                noise.normal(0.0, params[P_NOISE_GYRO])
            for j in range(n):
                qm[j] = q[j] + noise.normal(0.0, params[P_NOISE_Q])
            for j in range(5):
                inputs[j] = inputs[j] + noise.normal(0.0, 1.0) * params[P_INPUT_NOISE + j]
        if have_bounds and not noisy and summary[SUM_BOUND] < _SAFE_BOUND_C:
            finite = True
            diverged = summary[SUM_QDOT_MAX] > params[P_MAX_QDOT]
        else:
            for j in range(3):
                diff3[j] = sense[SENSE_POS + j]
            finite = math.isfinite(_pairwise_sum(qdot) + _pairwise_sum(qm) + _pairwise_sum(diff3))
            big = False
            for j in range(n):
                if abs(qdot[j]) > params[P_MAX_QDOT]:
                    big = True
            diverged = (not finite) or big
        if diverged:
            res_i[R_SAW_DIVERGED] = 1
        fallen = (diverged or sense[SENSE_POS + 2] < params[P_FALL_H]
                  or math.acos(_clip_unit(r22)) > params[P_FALL_TILT] or other)
        # -- TrialRunner.run_trial()
        t = plan_f[i, PF_T]
        row = plan_i[i, PI_ROW]
        if t >= -1e-9:
            if res_i[R_HAVE_COM0] == 0:
                for j in range(3):
                    com0[j] = com[j] - walk_com[0, j]
                res_i[R_HAVE_COM0] = 1
            if fallen:
                res_i[R_STATUS] = W_FELL
                res_i[R_DIVERGED] = 1 if diverged else 0
                res_f[RF_TIME] = time_s
                return 0
            if i == n_ticks:
                break
            for j in range(3):
                diff3[j] = com[j] - (com0[j] + walk_com[row, j])
            com_err = math.sqrt(dot_blas(blas, diff3))
            support = math.hypot(sense[SENSE_POS] - feet[0], sense[SENSE_POS + 1] - feet[1])
            for j in range(n):
                err[j] = qm[j] - walk_q[row, j]
            # ScoreAccumulator.add(): pitch, roll, yaw, com, joints, support.
            sums[0] += pitch * pitch if settings[Q_FORMS] else abs(pitch)
            sums[1] += roll * roll if settings[Q_FORMS + 1] else abs(roll)
            sums[2] += yaw * yaw if settings[Q_FORMS + 2] else abs(yaw)
            sums[3] += com_err * com_err if settings[Q_FORMS + 3] else abs(com_err)
            if settings[Q_FORMS + 4]:
                sums[4] += dot_blas(blas, err)
            else:
                for j in range(n):
                    err[j] = abs(err[j])
                sums[4] += _pairwise_sum(err)
            sums[5] += support * support if settings[Q_FORMS + 5] else abs(support)
        # -- Controller.command(): the blended deviations on the suggested actuator coordinates.
        total[:] = 0.0
        for p in range(plan_i[i, PI_NPARTS]):
            chrom, topo = plan_i[i, PI_PARTS + 2 * p], plan_i[i, PI_PARTS + 2 * p + 1]
            dims = topo_dims[topo]
            if chrom < 0:
                _forward(balancer, inputs, topo_in[topo], topo_sign[topo], dims[TT_NIN], dims[TT_NHID],
                         dims[TT_NOUT], topo_conn[topo], topo_conn_sign[topo], dims[TT_NCONN], topo_scale[topo], dev)
            else:
                off = offsets[chrom]
                _forward(genome[off:offsets[chrom + 1]], inputs, topo_in[topo], topo_sign[topo], dims[TT_NIN],
                         dims[TT_NHID], dims[TT_NOUT], topo_conn[topo], topo_conn_sign[topo], dims[TT_NCONN],
                         topo_scale[topo], dev)
            wgt = plan_f[i, PF_WEIGHTS + p]
            for j in range(12):
                total[j] += wgt * dev[j]
        for j in range(12):
            cmd[j] = walk_a[row, j] + total[j]
            state[j, nominal] = cmd[j] * orientation[j]
        # -- World.step_control() through the physics block.
        rc = packed_block(n_steps, q, qdot, sense[SENSE_VEL], sense[SENSE_VEL + 1], sense[SENSE_VEL + 2], ints, flt)
        if rc < 0:
            return rc
        time_s += n_steps * params[P_DT]
        res_i[R_CONTACTS] = rc
        res_i[R_BLOCKS] += 1
        have_bounds = True
    res_i[R_STATUS] = W_END
    res_f[RF_TIME] = time_s
    return 0


