"""Calling C from numba: pybullet's C API and numpy's BLAS, without their Python wrappers.

The intrinsics here call a C function at an int64 address and load a value from one; the
functions built on them make the same C calls, with the same values, as pybullet's Python
functions do (examples/pybullet/pybullet.c): setJointMotorControlArray(TORQUE_CONTROL) is
b3JointControlCommandInit2, one b3JointControlSetDesiredForceTorque per joint at its u-index and a
submit; stepSimulation is b3InitStepSimulationCommand and a submit; getJointStates is
b3RequestActualStateCommandInit, a submit and one b3GetJointState per joint; getContactPoints is a
contact request filtered on both bodies. Struct offsets are those of pybullet 3.2, and are trusted
only after worker/native_binding.py has held every reading to pybullet's own functions.

The BLAS pair is numpy's own arithmetic: `masses[1:] @ link_com` and the dot product inside
np.linalg.norm go to numpy's BLAS (OpenBLAS, whose kernels sum in their own order and fuse
multiplies and adds), so compiled code that must agree with numpy bit for bit calls the very
functions numpy loaded, with the arguments numpy passes (checked once per process,
native_binding.blas_api()).

Addresses are run-time arguments, never constants baked into compiled code, so that numba's cache
holds across processes. The compiled functions here are reached from Python only through the entry
points of worker/native_loop.py (whose cache keys cover this file, see there) and, for the BLAS
pair, from the checks that read nothing else.
"""

from __future__ import annotations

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
LINK_STATE_DOUBLES = 64
#: The sensing vector read_sensing() fills: base position (3, m), orientation (4, quaternion x y z
#: w), linear velocity (3, m/s), angular velocity (3, rad/s), then the world position of each link's
#: centre of mass (3 per link, m).
SENSE_POS, SENSE_ORN, SENSE_VEL, SENSE_LINKS = 0, 3, 7, 13

# Failures of the compiled loop (returned negated).
ERR_NOT_CONNECTED, ERR_STEP, ERR_STATE, ERR_CONTACTS = 1, 2, 3, 4


# -- calling C from numba --------------------------------------------------------------------------
def c_function(restype: types.Type, *argtypes: types.Type) -> Any:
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


def loader(stored: ir.Type, result: types.Type) -> Any:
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


load_i64 = loader(ir.IntType(64), types.int64)  # the int64 stored at an address
load_i32 = loader(ir.IntType(32), types.int64)  # the int32 stored at an address, as an int64
load_f64 = loader(ir.DoubleType(), types.float64)  # the double stored at an address

_i64, _i32, _f64 = types.int64, types.int32, types.float64
_call_p = c_function(_i64, _i64)  # handle f(handle)
_call_i_p = c_function(_i32, _i64)  # int f(handle)
_call_p_pi = c_function(_i64, _i64, _i32)  # handle f(handle, int)
_call_p_pii = c_function(_i64, _i64, _i32, _i32)  # handle f(handle, int, int)
_call_i_pid = c_function(_i32, _i64, _i32, _f64)  # int f(handle, int, double)
_call_p_pp = c_function(_i64, _i64, _i64)  # handle f(handle, handle)
_call_i_ppip = c_function(_i32, _i64, _i64, _i32, _i64)  # int f(handle, handle, int, ptr)
_call_i_pppppppp = c_function(_i32, _i64, _i64, _i64, _i64, _i64, _i64, _i64, _i64)
_call_i_ip = c_function(_i32, _i32, _i64)  # clock_gettime(clockid, timespec*)
call_kernel = c_function(types.void, *[_i64] * 12, _f64, _i64)  # pn.bank_step_c
_call_v_pi = c_function(types.void, _i64, _i32)  # void f(handle, int)
_call_v_pp = c_function(types.void, _i64, _i64)  # void f(handle, ptr)

_CLOCK_MONOTONIC = 1  # what time.perf_counter() reads on Linux


@njit(cache=True)
def now_ns(fns: npt.NDArray[np.int64], ts: npt.NDArray[np.int64]) -> int:
    """CLOCK_MONOTONIC in ns, into the two-int64 timespec buffer ts."""
    _call_i_ip(fns[F_CLOCK], (_CLOCK_MONOTONIC, ts.ctypes.data))
    return ts[0] * 1_000_000_000 + ts[1]


@njit(cache=True)
def client(fns: npt.NDArray[np.int64], slot_addr: int) -> int:
    """The client handle in the table slot at slot_addr if it can take commands, else 0."""
    sm = load_i64(slot_addr)
    if sm == 0 or _call_i_p(fns[F_CAN_SUBMIT], (sm,)) == 0:
        return 0
    return sm


@njit(cache=True)
def send_torques(fns: npt.NDArray[np.int64], sm: int, body: int, mode: int, uidx: npt.NDArray[np.int64],
                  tau: Vec) -> None:
    """setJointMotorControlArray(body, joints, TORQUE_CONTROL, forces=tau): one command, then submit."""
    cmd = _call_p_pii(fns[F_CONTROL_INIT], (sm, body, mode))
    for j in range(tau.shape[0]):
        _call_i_pid(fns[F_SET_TORQUE], (cmd, uidx[j], tau[j]))
    _call_p_pp(fns[F_SUBMIT], (sm, cmd))


@njit(cache=True)
def step(fns: npt.NDArray[np.int64], sm: int, step_ok: int) -> bool:
    """stepSimulation(); False unless the server reports the step completed."""
    status = _call_p_pp(fns[F_SUBMIT], (sm, _call_p(fns[F_STEP_INIT], (sm,))))
    return _call_i_p(fns[F_STATUS_TYPE], (status,)) == step_ok


@njit(cache=True)
def request_state(fns: npt.NDArray[np.int64], sm: int, body: int, state_ok: int) -> int:
    """Submit an actual-state request for body; its status handle, or 0 if it failed."""
    status = _call_p_pp(fns[F_SUBMIT], (sm, _call_p_pi(fns[F_STATE_INIT], (sm, body))))
    if _call_i_p(fns[F_STATUS_TYPE], (status,)) != state_ok:
        return 0
    return status


@njit(cache=True)
def read_joints(fns: npt.NDArray[np.int64], sm: int, status: int, sensor: Vec, q: Vec, qdot: Vec) -> bool:
    """getJointStates' positions and velocities of joints 0..len(q)-1 from a state status."""
    addr = sensor.ctypes.data
    for j in range(q.shape[0]):
        if _call_i_ppip(fns[F_JOINT_STATE], (sm, status, j, addr)) == 0:
            return False
        q[j] = sensor[0]
        qdot[j] = sensor[1]
    return True


@njit(cache=True)
def read_sensing(fns: npt.NDArray[np.int64], sm: int, status: int, ptr: npt.NDArray[np.int64], link_buf: Vec,
                  out: Vec) -> bool:
    """From one state status, what getBasePositionAndOrientation (actual q[0:7]), getBaseVelocity
    (actual qdot[0:6]) and getLinkStates (each link's world COM position) return, into out
    (SENSE_* layout)."""
    _call_i_pppppppp(fns[F_ACTUAL_STATE], (status, 0, 0, 0, 0, ptr.ctypes.data, ptr.ctypes.data + 8, 0))
    for i in range(7):
        out[SENSE_POS + i] = load_f64(ptr[0] + 8 * i)
    for i in range(6):
        out[SENSE_VEL + i] = load_f64(ptr[1] + 8 * i)
    addr = link_buf.ctypes.data
    for link in range((out.shape[0] - SENSE_LINKS) // 3):
        if _call_i_ppip(fns[F_LINK_STATE], (sm, status, link, addr)) == 0:
            return False
        for i in range(3):
            out[SENSE_LINKS + 3 * link + i] = link_buf[i]
    return True


@njit(cache=True)
def read_contacts(fns: npt.NDArray[np.int64], sm: int, body_a: int, body_b: int, contact_ok: int,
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
    n = load_i32(info.ctypes.data)
    base = info[1]
    for k in range(min(n, links.shape[0])):
        rec = base + _CONTACT_STRIDE * k
        links[k] = load_i32(rec + _CONTACT_LINK_A)
        dist[k] = load_f64(rec + _CONTACT_DISTANCE)
    return n


# -- the validation's probes (worker/native_binding._validate) ------------------------------------
@njit(cache=True)
def read_probe(fns: npt.NDArray[np.int64], slot_addr: int, body: int, q: Vec, qdot: Vec, scratch: Vec) -> int:
    """Validation, read-only: the joints of `body` through the handle at slot_addr; returns the
    state request's status type, or -1 if there is no handle or the read failed."""
    sm = client(fns, slot_addr)
    if sm == 0:
        return -1
    status = _call_p_pp(fns[F_SUBMIT], (sm, _call_p_pi(fns[F_STATE_INIT], (sm, body))))
    status_type = _call_i_p(fns[F_STATUS_TYPE], (status,))
    return status_type if read_joints(fns, sm, status, scratch, q, qdot) else -1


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
    sm = client(fns, slot_addr)
    if sm == 0:
        return -1
    status = _call_p_pp(fns[F_SUBMIT], (sm, _call_p_pi(fns[F_STATE_INIT], (sm, body))))
    status_types[1] = _call_i_p(fns[F_STATUS_TYPE], (status,))
    if not read_joints(fns, sm, status, scratch, q[0], qdot[0]):
        return -1
    for k in range(torques.shape[0]):
        send_torques(fns, sm, body, torque_mode, uidx, torques[k])
        status = _call_p_pp(fns[F_SUBMIT], (sm, _call_p(fns[F_STEP_INIT], (sm,))))
        if k == 0:
            status_types[0] = _call_i_p(fns[F_STATUS_TYPE], (status,))
        status = request_state(fns, sm, body, status_types[1])
        if status == 0 or not read_joints(fns, sm, status, scratch, q[k + 1], qdot[k + 1]):
            return -1
    status = request_state(fns, sm, body, status_types[1])
    if status == 0 or not read_sensing(fns, sm, status, np.zeros(2, dtype=np.int64),
                                        np.zeros(LINK_STATE_DOUBLES), sense):
        return -1
    cmd = _call_p(fns[F_CONTACT_INIT], (sm,))
    _call_v_pi(fns[F_CONTACT_BODY_A], (cmd, body))
    _call_v_pi(fns[F_CONTACT_BODY_B], (cmd, plane))
    status = _call_p_pp(fns[F_SUBMIT], (sm, cmd))
    status_types[2] = _call_i_p(fns[F_STATUS_TYPE], (status,))
    return read_contacts(fns, sm, body, plane, status_types[2], np.zeros(2, dtype=np.int64), contact_links,
                          contact_dist)


# -- numpy's BLAS ------------------------------------------------------------------------------------
_CBLAS_ROW_MAJOR, _CBLAS_TRANS = 101, 112
_call_dgemv = c_function(types.void, _i32, _i32, _i64, _i64, _f64, _i64, _i64, _i64, _i64, _f64, _i64, _i64)
_call_ddot = c_function(_f64, _i64, _i64, _i64, _i64, _i64)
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

