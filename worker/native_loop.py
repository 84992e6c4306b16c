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

The C functions are exported by pybullet's extension module, but the table that maps a
physicsClientId to its client handle (`sPhysicsClients1` in pybullet.c) is a static variable: it is
found through the ELF symbol table (.symtab) of the extension file, read here without nm or any ELF
library. Once per process, two scratch DIRECT clients run the same torques, one through these calls
and one through pybullet's Python functions; only if joints, base, links and contacts agree bit for
bit is the C API used. Where anything fails (another build or platform, a stripped file, a changed
struct layout, the DEMEWALK_NO_NATIVE_LOOP=1 environment variable), `native_loop_for()` returns None
and World keeps its Python path. The compiled functions take every address at run time, so numba
caches them across processes.

On top of the physics block, NativeTick runs a trial's whole walk in one call: per 10 ms tick what
World.measure(), the score, the controller's blend of networks and World.set_command() do, then the
block, with the same floating-point operations in the same order as the Python tick (numpy's BLAS
and pairwise sums included, see _com_blas), so that every trial result is bit-identical. It hands
over to the Python tick at any tick it cannot do itself (more contact points than it reads).
"""

from __future__ import annotations

import ctypes
import math
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pybullet as pb
import pybullet_data
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

from common.robot import FOOT_LINK_INDICES, N_JOINTS
from worker import pneumatics as pn
from worker.actuators import ActuatorBank

Vec = npt.NDArray[np.float64]

#: Setting this environment variable to 1 keeps every World on the Python path.
DISABLE_ENV = "DEMEWALK_NO_NATIVE_LOOP"

_TABLE_SYMBOL = "sPhysicsClients1"  # b3PhysicsClientHandle sPhysicsClients1[MAX_PHYSICS_CLIENTS]
_ANCHOR_SYMBOL = "b3GetStatusType"  # any exported function: its address gives the load base
_SENSOR_DOUBLES = 9  # struct b3JointSensorState: position, velocity, force/torque[6], motor torque

# Indices into the function address vector handed to the compiled loop.
(F_CAN_SUBMIT, F_CONTROL_INIT, F_SET_TORQUE, F_SUBMIT, F_STEP_INIT, F_STATUS_TYPE, F_STATE_INIT,
 F_JOINT_STATE, F_ACTUAL_STATE, F_LINK_STATE, F_CONTACT_INIT, F_CONTACT_BODY_A, F_CONTACT_BODY_B,
 F_CONTACT_INFO, F_CLOCK) = range(15)
_C_FUNCTIONS = (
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


class NativeLoopError(RuntimeError):
    """The compiled loop met a client state that pybullet's wrappers would have raised on."""


# -- reading the ELF symbol table ------------------------------------------------------------------
def elf_symbols(path: str | Path, names: set[str]) -> dict[str, tuple[int, int]]:
    """(st_value, st_size) of the named symbols in the .symtab of a 64-bit little-endian ELF file.

    Returns only the names found; an empty dict if the file is not such an ELF or has no .symtab.
    """
    with open(path, "rb") as f:
        head = f.read(64)
        if len(head) < 64 or head[:4] != b"\x7fELF" or head[4] != 2 or head[5] != 1:
            return {}
        shoff, = struct.unpack_from("<Q", head, 0x28)
        shentsize, shnum = struct.unpack_from("<HH", head, 0x3A)
        if shentsize != 64 or shnum == 0:
            return {}
        f.seek(shoff)
        table = f.read(shentsize * shnum)
        sections = [struct.unpack_from("<IIQQQQIIQQ", table, i * shentsize) for i in range(shnum)]
        symtabs = [s for s in sections if s[1] == 2]  # SHT_SYMTAB
        if not symtabs:
            return {}
        _, _, _, _, sym_off, sym_size, strtab_index, _, _, sym_entsize = symtabs[0]
        if sym_entsize != 24 or not 0 <= strtab_index < shnum:
            return {}
        str_off, str_size = sections[strtab_index][4], sections[strtab_index][5]
        f.seek(str_off)
        strtab = f.read(str_size)
        f.seek(sym_off)
        symbols = f.read(sym_size)
    wanted = {n.encode(): n for n in names}
    found: dict[str, tuple[int, int]] = {}
    for off in range(0, len(symbols) - 23, 24):
        st_name, _info, _other, _shndx, st_value, st_size = struct.unpack_from("<IBBHQQ", symbols, off)
        end = strtab.find(b"\0", st_name)
        name = wanted.get(strtab[st_name:end])
        if name is not None and st_value:
            found[name] = (st_value, st_size)
    return found


@dataclass(frozen=True, slots=True)
class CApi:
    """Run-time addresses of pybullet's client table and of the C functions the loop calls."""

    table_addr: int  # address of sPhysicsClients1[0]
    table_len: int  # MAX_PHYSICS_CLIENTS
    functions: npt.NDArray[np.int64]  # indexed by the F_* constants


def find_c_api(so_path: str | None = None) -> CApi | None:
    """Locate the client table and the C functions in the loaded pybullet extension, or None."""
    if os.environ.get(DISABLE_ENV, "") == "1":
        return None
    so_path = so_path or pb.__file__
    if not so_path or not os.path.isfile(so_path):
        return None
    syms = elf_symbols(so_path, {_TABLE_SYMBOL, _ANCHOR_SYMBOL})
    if _TABLE_SYMBOL not in syms or _ANCHOR_SYMBOL not in syms:
        return None
    table_value, table_size = syms[_TABLE_SYMBOL]
    if table_size == 0 or table_size % 8:
        return None
    try:
        # RTLD_NOLOAD: the module pybullet already loaded, never a second copy of it.
        lib = ctypes.CDLL(so_path, mode=os.RTLD_NOLOAD | os.RTLD_NOW)
        addrs = [ctypes.cast(getattr(lib, n), ctypes.c_void_p).value for n in _C_FUNCTIONS]
        anchor = ctypes.cast(getattr(lib, _ANCHOR_SYMBOL), ctypes.c_void_p).value
        libc = ctypes.CDLL(None)
        clock = ctypes.cast(libc.clock_gettime, ctypes.c_void_p).value
    except (OSError, AttributeError):
        return None
    if anchor is None or clock is None or any(a is None for a in addrs):
        return None
    base = anchor - syms[_ANCHOR_SYMBOL][0]
    functions = np.array([*addrs, clock], dtype=np.int64)
    return CApi(base + table_value, table_size // 8, functions)


def client_handle(api: CApi, client_id: int) -> int:
    """The b3PhysicsClientHandle of a physicsClientId (0 if none), read from pybullet's table."""
    if not 0 <= client_id < api.table_len:
        return 0
    return ctypes.c_int64.from_address(api.table_addr + 8 * client_id).value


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
# change), so the parts whose length is the number of joints come last, at offsets from _layout().
_N_FNS = F_CLOCK + 1
(I_SLOT, I_BODY, I_PLANE, I_MODE, I_KERNEL, I_NACT, I_NSUB, I_NJ, I_FOOT_A, I_FOOT_B) = range(_N_FNS, _N_FNS + 10)
I_OK = _N_FNS + 10  # 3 completion codes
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
D_LINK_BUF = D_SCRATCH + _SENSOR_DOUBLES
D_CDIST = D_LINK_BUF + _LINK_STATE_DOUBLES
D_VAR = D_CDIST + MAX_CONTACTS  # then q, qdot, tau (n each) and the summary, sense last
#: The summary after a block, read from Python with one tolist(): the largest |q|, |qdot|, |base
#: position| (inf if any is NaN or infinite), the largest |qdot| (rad/s), whether foot A, foot B,
#: any other link touches the plane (1.0 or 0.0; all 0.0 with more than MAX_CONTACTS points, see
#: NativeLoop.steps), then the sensing vector (SENSE_* layout).
SUM_BOUND, SUM_QDOT_MAX, SUM_TOUCH, SUM_SENSE = 0, 1, 2, 5


@njit(cache=True)
def _layout(n: int) -> tuple[int, int, int, int, int, int]:
    """Sizes and offsets that depend on the number of joints n: (len(ints), offset of q, of qdot,
    of tau, of the summary, len(flt)); sense is the summary from SUM_SENSE on."""
    d_q = D_VAR
    d_summary = d_q + 3 * n
    return I_UIDX + n, d_q, d_q + n, d_q + 2 * n, d_summary, d_summary + SUM_SENSE + SENSE_LINKS + 3 * n


@njit(cache=True)
def _packed_block(n_steps: int, q_in: Vec, qdot_in: Vec, vx: float, vy: float, vz: float,
                  ints: npt.NDArray[np.int64], flt: Vec) -> int:
    """_physics_block() with its arguments unpacked from the I_* and D_* layouts of ints and flt,
    then the extras measure() uses (the summary's first entries, D_FEET)."""
    n = ints[I_NJ]
    _, d_q, d_qdot, d_tau, d_summary, d_end = _layout(n)
    q, qdot, summary = flt[d_q:d_q + n], flt[d_qdot:d_qdot + n], flt[d_summary:d_end]
    sense = summary[SUM_SENSE:]
    rc = _physics_block(
        n_steps, q_in, qdot_in, vx, vy, vz, ints[:_N_FNS], ints[I_SLOT], ints[I_BODY], ints[I_PLANE],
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
def _read_probe(fns: npt.NDArray[np.int64], slot_addr: int, body: int, q: Vec, qdot: Vec, scratch: Vec) -> int:
    """Validation, read-only: the joints of `body` through the handle at slot_addr; returns the
    state request's status type, or -1 if there is no handle or the read failed."""
    sm = _load_i64(slot_addr)
    if sm == 0 or _call_i_p(fns[F_CAN_SUBMIT], (sm,)) == 0:
        return -1
    status = _call_p_pp(fns[F_SUBMIT], (sm, _call_p_pi(fns[F_STATE_INIT], (sm, body))))
    status_type = _call_i_p(fns[F_STATUS_TYPE], (status,))
    return status_type if _read_joints(fns, sm, status, scratch, q, qdot) else -1


@njit(cache=True)
def _probe(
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


# -- validation and the per-World loop -------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class _Validated:
    api: CApi
    status_ok: npt.NDArray[np.int64]  # completion codes: step, actual-state request, contact request


_validated: dict[str, _Validated | None] = {}


def _scratch_world(urdf: str, n_joints: int, seed: int) -> tuple[int, int, int]:
    """A DIRECT client with a plane and a robot dropped into it, velocity motors off: (client, robot,
    plane). The legs start inside the plane, so that the first step makes contacts."""
    cid = pb.connect(pb.DIRECT)
    pb.setGravity(0.0, 0.0, -9.81, physicsClientId=cid)
    pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
    plane = pb.loadURDF("plane.urdf", flags=pb.URDF_IGNORE_VISUAL_SHAPES, physicsClientId=cid)
    body = pb.loadURDF(urdf, [0.0, 0.0, 0.8], flags=pb.URDF_IGNORE_VISUAL_SHAPES, physicsClientId=cid)
    joints = list(range(n_joints))
    pb.setJointMotorControlArray(body, joints, pb.VELOCITY_CONTROL, forces=[0.0] * n_joints, physicsClientId=cid)
    # Joint angles and rates no World would have: the read-only check in _validate() recognises them.
    rng = np.random.default_rng(seed)
    for j in joints:
        pb.resetJointState(body, j, float(rng.uniform(-0.3, 0.3)), float(rng.uniform(-1.0, 1.0)), physicsClientId=cid)
    return cid, body, plane


def _validate(api: CApi, urdf: str, n_joints: int) -> _Validated | None:
    """Run a few torque-driven steps on two scratch clients, one through the compiled helpers and
    one through pybullet's Python functions; trust the C API only if both agree bit for bit."""
    rng = np.random.default_rng(12345)
    torques = rng.uniform(-20.0, 20.0, (4, n_joints))
    a, body_a, plane_a = _scratch_world(urdf, n_joints, 271828)
    b, body_b, plane_b = _scratch_world(urdf, n_joints, 314159)
    try:
        if client_handle(api, a) == 0 or client_handle(api, a) == client_handle(api, b):
            return None
        joints = list(range(n_joints))
        q = np.zeros((len(torques) + 1, n_joints))
        qdot = np.zeros_like(q)
        # Read-only first: were the table in the wrong place, the handle found could belong to another
        # client of this process (a World, or the other scratch client), which must never receive the
        # probe's torques and steps. Each scratch robot has joints of its own until this passes.
        for cid, body in ((a, body_a), (b, body_b)):
            if _read_probe(api.functions, api.table_addr + 8 * cid, body, q[0], qdot[0],
                           np.zeros(_SENSOR_DOUBLES)) < 0:
                return None
            states = pb.getJointStates(body, joints, physicsClientId=cid)
            if q[0].tolist() != [s[0] for s in states] or qdot[0].tolist() != [s[1] for s in states]:
                return None
        # Now make b the twin of a.
        for j, (pos, vel, *_) in enumerate(pb.getJointStates(body_a, joints, physicsClientId=a)):
            pb.resetJointState(body_b, j, pos, vel, physicsClientId=b)
        uidx = np.array([pb.getJointInfo(body_a, j, physicsClientId=a)[4] for j in range(n_joints)], dtype=np.int64)
        codes = np.full(3, -1, dtype=np.int64)
        sense = np.zeros(SENSE_LINKS + 3 * n_joints)
        links = np.zeros(MAX_CONTACTS, dtype=np.int64)
        dist = np.zeros(MAX_CONTACTS)
        n_contacts = _probe(api.functions, api.table_addr + 8 * a, body_a, plane_a, pb.TORQUE_CONTROL, uidx, torques,
                            q, qdot, codes, np.zeros(_SENSOR_DOUBLES), sense, links, dist)
        if n_contacts < 2 or n_contacts > MAX_CONTACTS or len(set(codes.tolist())) != 3:
            return None
        ref = [pb.getJointStates(body_b, joints, physicsClientId=b)]
        for row in torques:
            pb.setJointMotorControlArray(body_b, joints, pb.TORQUE_CONTROL, forces=row.tolist(), physicsClientId=b)
            pb.stepSimulation(physicsClientId=b)
            ref.append(pb.getJointStates(body_b, joints, physicsClientId=b))
        q_ref = np.array([[s[0] for s in states] for states in ref])
        qdot_ref = np.array([[s[1] for s in states] for states in ref])
        pos, orn = pb.getBasePositionAndOrientation(body_b, physicsClientId=b)
        lin, ang = pb.getBaseVelocity(body_b, physicsClientId=b)
        link_states = pb.getLinkStates(body_b, joints, physicsClientId=b)
        sense_ref = np.array([*pos, *orn, *lin, *ang, *(x for ls in link_states for x in ls[0])])
        contacts = pb.getContactPoints(bodyA=body_b, bodyB=plane_b, physicsClientId=b)
        moved = not np.array_equal(q_ref[0], q_ref[-1])
        # The completion codes are read from the helpers' own calls, so a wrong code cannot pass
        # unnoticed: the scratch robot must also have moved, sensed and touched identically.
        same = (np.array_equal(q, q_ref) and np.array_equal(qdot, qdot_ref) and np.array_equal(sense, sense_ref)
                and len(contacts) == n_contacts
                and links[:n_contacts].tolist() == [c[3] for c in contacts]
                and dist[:n_contacts].tolist() == [c[8] for c in contacts])
        return _Validated(api, codes) if moved and same else None
    finally:
        pb.disconnect(physicsClientId=a)
        pb.disconnect(physicsClientId=b)


def validated_api(urdf: str, n_joints: int) -> _Validated | None:
    """The C API, checked once per process (and robot description) against pybullet's Python
    functions; None if it cannot be used."""
    key = str(urdf)
    if key not in _validated:
        api = find_c_api()
        _validated[key] = _validate(api, key, n_joints) if api is not None else None
    return _validated[key]


class NativeLoop:
    """The compiled physics loop bound to one client, robot, plane and actuator bank.

    After steps(), the views q, qdot (rad, rad/s), tau (N·m), accel, feet_centre, summary (SUM_*
    layout) with sense (SENSE_* layout) in it, link_com ((n_links, 3) m) and contact_links hold the
    results until the next call; callers copy what they keep.
    """

    def __init__(self, checked: _Validated, client_id: int, body: int, plane: int, bank: ActuatorBank) -> None:
        n = N_JOINTS
        self.client_id, self.body, self.plane, self.bank = client_id, body, plane, bank
        arrays = bank.kernel_arrays
        for arr, dtype in zip(arrays, (np.float64,) * 4 + (np.int64,) + (np.float64,) * 2, strict=True):
            # pn.bank_step_c reads them through raw pointers.
            if arr.dtype != dtype or not arr.flags.c_contiguous:
                raise ValueError("actuator kernel arrays must be C-contiguous float64 (idx: int64)")
        # The loop holds their addresses; keeping the arrays here keeps that memory alive.
        self._arrays = arrays
        n_ints, d_q, d_qdot, d_tau, d_summary, d_end = _layout(n)
        ints = np.zeros(n_ints, dtype=np.int64)
        ints[:_N_FNS] = checked.api.functions
        ints[I_SLOT] = checked.api.table_addr + 8 * client_id
        ints[I_BODY], ints[I_PLANE], ints[I_MODE] = body, plane, pb.TORQUE_CONTROL
        ints[I_KERNEL], ints[I_NACT], ints[I_NSUB] = pn.bank_step_c.address, arrays[0].shape[0], bank.n_substeps
        ints[I_NJ], (ints[I_FOOT_A], ints[I_FOOT_B]) = n, FOOT_LINK_INDICES
        ints[I_OK:I_OK + 3] = checked.status_ok
        ints[I_ARRAYS:I_ARRAYS + 7] = [a.ctypes.data for a in arrays]
        ints[I_TIMING] = -1
        ints[I_UIDX:I_UIDX + n] = [pb.getJointInfo(body, j, physicsClientId=client_id)[4] for j in range(n)]
        flt = np.zeros(d_end)
        flt[D_DT] = bank.physics_dt_s
        self._ints, self._flt = ints, flt
        # Views of the two vectors, overwritten by each steps() call.
        self.q, self.qdot, self.tau = flt[d_q:d_q + n], flt[d_qdot:d_qdot + n], flt[d_tau:d_tau + n]
        #: Base acceleration (m/s^2, world frame) over the last steps() call.
        self.accel = flt[D_ACCEL:D_ACCEL + 3]
        #: The mean of the two foot COMs (m, world frame), as World.measure() computes it.
        self.feet_centre = flt[D_FEET:D_FEET + 3]
        #: The summary after the last steps() call (SUM_* layout), and the sensing vector in it.
        self.summary = flt[d_summary:d_end]
        self.sense = self.summary[SUM_SENSE:]
        #: Each link's COM (m, world frame), as getLinkStates()[i][0]; a view of sense.
        self.link_com = self.sense[SENSE_LINKS:].reshape(n, 3)
        self.contact_links = ints[I_CLINKS:I_CLINKS + MAX_CONTACTS]
        #: [-1 or 0 (time the steps), ns spent in stepSimulation, timespec seconds, nanoseconds, ns spent
        #: in whole physics steps].
        self._timing = ints[I_TIMING:I_TIMING + 5]

    def time_steps(self, on: bool = True) -> None:
        """Start (and zero) or stop timing the stepSimulation calls alone, for benchmarks."""
        self._timing[:] = (0 if on else -1, 0, 0, 0, 0)

    @property
    def step_time_s(self) -> float:
        """Seconds spent inside stepSimulation since time_steps(True)."""
        return float(self._timing[1]) * 1e-9

    @property
    def physics_time_s(self) -> float:
        """Seconds spent in whole physics steps (actuator kernel, torques, stepSimulation, joint read)
        since time_steps(True)."""
        return float(self._timing[4]) * 1e-9

    def steps(self, q: Vec, qdot: Vec, vel_before: tuple[float, ...], n_steps: int) -> int:
        """n_steps physics steps from joint angles q (rad) and rates qdot (rad/s), both float64 (12,),
        and the base's linear velocity vel_before (m/s); returns the number of contact points between
        robot and plane after them (their link indices are contact_links[:n] if n <= MAX_CONTACTS)."""
        if self.bank.kernel_arrays is not self._arrays:
            raise NativeLoopError("the actuator bank's arrays changed under the native loop")
        vx, vy, vz = vel_before
        rc = _packed_block(n_steps, q, qdot, vx, vy, vz, self._ints, self._flt)
        if rc < 0:
            what = {ERR_NOT_CONNECTED: "Not connected to physics server.", ERR_STEP: "stepSimulation failed.",
                    ERR_STATE: "getJointStates failed.", ERR_CONTACTS: "getContactPoints failed."}
            raise NativeLoopError(what.get(-rc, f"native loop error {-rc}"))
        return int(rc)


def native_loop_for(client_id: int, body: int, plane: int, urdf: str, bank: ActuatorBank) -> NativeLoop | None:
    """The compiled loop for this client's robot and plane, or None where pybullet's C API cannot be
    trusted (see the module docstring)."""
    checked = validated_api(urdf, N_JOINTS)
    if checked is None:
        return None
    if client_handle(checked.api, client_id) == 0 or pb.getNumJoints(body, physicsClientId=client_id) != N_JOINTS:
        return None
    return NativeLoop(checked, client_id, body, plane, bank)


# -- the whole control tick in compiled code -------------------------------------------------------
# World.measure(), the controller and the score make a few numpy calls whose results depend on how
# numpy computes them: `masses[1:] @ link_com` and the dot product inside np.linalg.norm go to its
# BLAS (OpenBLAS, whose kernels sum in their own order and fuse multiplies and adds), and np.sum uses
# pairwise summation. The compiled tick calls the very BLAS functions numpy loaded, with the arguments
# numpy passes, and sums as numpy's pairwise code does for these sizes; the BLAS calls are checked
# against numpy once per process (blas_api()) and tests hold every piece to numpy bit for bit.
_BLAS_DGEMV, _BLAS_DDOT = "scipy_cblas_dgemv64_", "scipy_cblas_ddot64_"
_CBLAS_ROW_MAJOR, _CBLAS_TRANS = 101, 112
_call_dgemv = _c_function(types.void, _i32, _i32, _i64, _i64, _f64, _i64, _i64, _i64, _i64, _f64, _i64, _i64)
_call_ddot = _c_function(_f64, _i64, _i64, _i64, _i64, _i64)
#: Function addresses of blas_api(): dgemv, ddot.
B_DGEMV, B_DDOT = 0, 1


def _loaded_openblas() -> str | None:
    """The path of the OpenBLAS numpy loaded (its scipy-openblas build with 64-bit ints), if any."""
    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return None
    for line in maps.splitlines():
        path = line.split(maxsplit=5)[-1] if line.count(" ") >= 5 else ""
        if "scipy_openblas64_" in Path(path).name and path.endswith(".so"):
            return path
    return None


@njit(cache=True)
def _com_blas(fns: npt.NDArray[np.int64], masses: Vec, link_com_addr: int, y: Vec) -> None:
    """y = masses[1:] @ link_com as numpy's matmul computes it: one dgemv of the (n, 3) row-major
    link COMs at link_com_addr, transposed, against the link masses (masses[0] is the torso's)."""
    y[:] = 0.0
    _call_dgemv(fns[B_DGEMV], (_CBLAS_ROW_MAJOR, _CBLAS_TRANS, masses.shape[0] - 1, 3, 1.0, link_com_addr, 3,
                               masses.ctypes.data + 8, 1, 0.0, y.ctypes.data, 1))


@njit(cache=True)
def _dot_blas(fns: npt.NDArray[np.int64], x: Vec) -> float:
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
    """common.networks' forward pass with the same operations in the same order, into dev (12,):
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
def _walk(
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
    _, d_q, d_qdot, _, d_summary, d_end = _layout(n)
    q, qdot, summary = flt[d_q:d_q + n], flt[d_qdot:d_qdot + n], flt[d_summary:d_end]
    sense = summary[SUM_SENSE:]
    fns = ints[:_N_FNS]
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
        _com_blas(blas, masses, link_com_addr, mv)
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
            com_err = math.sqrt(_dot_blas(blas, diff3))
            support = math.hypot(sense[SENSE_POS] - feet[0], sense[SENSE_POS + 1] - feet[1])
            for j in range(n):
                err[j] = qm[j] - walk_q[row, j]
            # ScoreAccumulator.add(): pitch, roll, yaw, com, joints, support.
            sums[0] += pitch * pitch if settings[Q_FORMS] else abs(pitch)
            sums[1] += roll * roll if settings[Q_FORMS + 1] else abs(roll)
            sums[2] += yaw * yaw if settings[Q_FORMS + 2] else abs(yaw)
            sums[3] += com_err * com_err if settings[Q_FORMS + 3] else abs(com_err)
            if settings[Q_FORMS + 4]:
                sums[4] += _dot_blas(blas, err)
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
        rc = _packed_block(n_steps, q, qdot, sense[SENSE_VEL], sense[SENSE_VEL + 1], sense[SENSE_VEL + 2], ints, flt)
        if rc < 0:
            return rc
        time_s += n_steps * params[P_DT]
        res_i[R_CONTACTS] = rc
        res_i[R_BLOCKS] += 1
        have_bounds = True
    res_i[R_STATUS] = W_END
    res_f[RF_TIME] = time_s
    return 0


_blas_checked: list[npt.NDArray[np.int64] | None] = []


def _check_blas(fns: npt.NDArray[np.int64]) -> bool:
    """Whether the compiled BLAS calls give numpy's results bit for bit, on random link COMs, COM
    errors and joint errors of every size from 1e-3 to 1e3 (the sizes the tick uses: 12 x 3, 3, 12)."""
    rng = np.random.default_rng(20261215)
    y = np.empty(3)
    for _ in range(200):
        scale = 10.0 ** rng.uniform(-3.0, 3.0)
        masses = rng.uniform(0.5, 25.0, 13)
        buf = rng.normal(0.0, scale, 3 + 36)  # the links at an offset, as in the summary vector
        links = buf[3:].reshape(12, 3)
        _com_blas(fns, masses, buf.ctypes.data + 24, y)
        v3, v12 = rng.normal(0.0, scale, 3), rng.normal(0.0, scale, 12)
        if (not np.array_equal(y, masses[1:] @ links) or _dot_blas(fns, v3) != float(np.dot(v3, v3))
                or math.sqrt(_dot_blas(fns, v3)) != float(np.linalg.norm(v3))
                or _dot_blas(fns, v12) != float(np.dot(v12, v12))):
            return False
    return True


def blas_api() -> npt.NDArray[np.int64] | None:
    """Addresses of the dgemv and ddot of the BLAS numpy loaded (B_* order), checked once per process
    against numpy; None where numpy uses another BLAS or the check fails (the tick stays in Python)."""
    if not _blas_checked:
        fns: npt.NDArray[np.int64] | None = None
        path = _loaded_openblas() if os.environ.get(DISABLE_ENV, "") != "1" else None
        if path is not None:
            try:
                lib = ctypes.CDLL(path, mode=os.RTLD_NOLOAD | os.RTLD_NOW)
                addrs = [ctypes.cast(getattr(lib, n), ctypes.c_void_p).value for n in (_BLAS_DGEMV, _BLAS_DDOT)]
            except (OSError, AttributeError):
                addrs = []
            if addrs and all(a is not None for a in addrs):
                fns = np.array(addrs, dtype=np.int64)
                if not _check_blas(fns):
                    fns = None
        _blas_checked.append(fns)
    return _blas_checked[0]


@dataclass(frozen=True)
class WalkOutcome:
    """How a compiled walk ended: the tick reached (the fall's tick, n_ticks, or the tick the Python
    path takes over at), W_* status, diverged (the fall's), whether com0 was set, com0 (m), the six
    error sums in scoring.ERROR_TERMS order, contacts after the last block, physics blocks run, world
    time (s), and whether any tick's reading diverged."""

    tick: int
    status: int
    diverged: bool
    have_com0: bool
    com0: Vec
    sums: tuple[float, ...]
    contacts: int
    blocks: int
    time_s: float
    saw_divergence: bool


class NativeTick:
    """The compiled control tick of one controller layout: networks, score forms, fall checks.

    Built once per TrialRunner; walk() runs one trial's walk from a freshly restored world.
    """

    def __init__(self, blas: npt.NDArray[np.int64], topologies: list[Any], chromosome_offsets: list[int],
                 balancer: Vec, masses: Vec, inv_mass: float, orientation: Vec, nominal_column: int,
                 error_square: tuple[bool, ...], params: Vec, steps_per_control: int, noisy: bool) -> None:
        """topologies: common.networks.Topology in the order plan topology indices refer to;
        chromosome_offsets: the genome offset of each chromosome and, last, the genome length;
        params: the P_* vector (its P_TIME entry is set per walk)."""
        nt = len(topologies)
        self.blas = blas
        self.topo_dims = np.zeros((nt, 4), dtype=np.int64)
        self.topo_in = np.zeros((nt, 5), dtype=np.int64)
        self.topo_sign = np.zeros((nt, 5))
        self.topo_conn = np.zeros((nt, 12, 2), dtype=np.int64)
        self.topo_conn_sign = np.zeros((nt, 12))
        self.topo_scale = np.zeros(nt)
        for k, topo in enumerate(topologies):
            n_in, n_conn = topo._in_idx.shape[0], topo._conn_out.shape[0]
            self.topo_dims[k] = (n_in, topo.n_hidden, topo.n_outputs, n_conn)
            self.topo_in[k, :n_in], self.topo_sign[k, :n_in] = topo._in_idx, topo._in_sign
            self.topo_conn[k, :n_conn, 0], self.topo_conn[k, :n_conn, 1] = topo._conn_out, topo._conn_act
            self.topo_conn_sign[k, :n_conn] = topo._conn_sign
            self.topo_scale[k] = topo.output_scale_rad
        self.offsets = np.array(chromosome_offsets, dtype=np.int64)
        self.balancer = np.ascontiguousarray(balancer, dtype=np.float64)
        self.masses = np.ascontiguousarray(masses, dtype=np.float64)
        self.inv_mass = float(inv_mass)
        self.orientation = np.ascontiguousarray(orientation, dtype=np.float64)
        self.params = np.array(params, dtype=np.float64)
        settings = np.zeros(N_SETTINGS, dtype=np.int64)
        settings[Q_STEPS], settings[Q_NOISY], settings[Q_NOMINAL] = steps_per_control, noisy, nominal_column
        settings[Q_FORMS:Q_FORMS + 6] = error_square
        settings[Q_FOOT_A], settings[Q_FOOT_B] = FOOT_LINK_INDICES
        settings[Q_MAX_CONTACTS], settings[Q_HANDOFF_TICK] = MAX_CONTACTS, -1
        #: The Q_* settings; tests may set Q_HANDOFF_TICK or lower Q_MAX_CONTACTS to force hand-overs.
        self.settings = settings

    def walk(self, native: NativeLoop, noise: np.random.Generator, genome: npt.NDArray[np.float32],
             tables: tuple[Vec, Vec, Vec], plan_i: npt.NDArray[np.int64], plan_f: Vec, first_tick: int,
             n_ticks: int, time_s: float) -> WalkOutcome:
        """Ticks first_tick..n_ticks of a walk from the world native is bound to, just restored (no
        reading kept), at world time time_s (s); tables are the walk's joint, actuator and COM rows."""
        if native.bank.kernel_arrays is not native._arrays:
            raise NativeLoopError("the actuator bank's arrays changed under the native loop")
        params = self.params.copy()
        params[P_TIME] = time_s
        res_i = np.zeros(N_RESULTS_I, dtype=np.int64)
        res_f = np.zeros(N_RESULTS_F)
        walk_q, walk_a, walk_com = tables
        rc = _walk(first_tick, n_ticks, native._ints, native._flt, native.bank.kernel_arrays[0], plan_i, plan_f,
                   genome, self.balancer, self.offsets, self.topo_dims, self.topo_in, self.topo_sign,
                   self.topo_conn, self.topo_conn_sign, self.topo_scale, self.masses, self.inv_mass,
                   walk_q, walk_a, walk_com, self.orientation, self.blas, params, self.settings, noise,
                   res_i, res_f)
        if rc < 0:
            what = {ERR_NOT_CONNECTED: "Not connected to physics server.", ERR_STEP: "stepSimulation failed.",
                    ERR_STATE: "getJointStates failed.", ERR_CONTACTS: "getContactPoints failed."}
            raise NativeLoopError(what.get(-rc, f"native loop error {-rc}"))
        r, f = res_i.tolist(), res_f.tolist()
        return WalkOutcome(r[R_TICK], r[R_STATUS], bool(r[R_DIVERGED]), bool(r[R_HAVE_COM0]),
                           res_f[RF_COM0:RF_COM0 + 3].copy(), tuple(f[RF_SUMS:RF_SUMS + 6]), r[R_CONTACTS],
                           r[R_BLOCKS], f[RF_TIME], bool(r[R_SAW_DIVERGED]))
