"""The compiled loop's Python side: trust pybullet's C API and numpy's BLAS once, then bind to a World.

Once per process (and robot description), validated_api() runs two scratch DIRECT clients with the
same torques, one through the compiled helpers of worker/c_calls.py and one through pybullet's
Python functions; only if joints, base, links and contacts agree bit for bit is the C API used.
Likewise blas_api() holds the compiled BLAS calls to numpy's results before the tick may use
them. Where either fails, native_loop_for() returns None (World keeps its Python path) or
World.native_tick() does (the trial keeps its Python tick).

NativeLoop binds the compiled physics block to one client, robot, plane and actuator bank: it
packs their addresses and sizes into the two vectors the compiled code reads (the I_* and D_*
layouts of worker/native_loop.py) and exposes views of its results. The compiled helpers it
checks and calls are those of worker/c_calls.py. NativeTick binds the
compiled control tick to one controller layout: networks, score forms, fall checks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pybullet as pb
import pybullet_data

from demewalk.common.networks import Topology, topology_tables
from demewalk.common.robot import FOOT_LINK_INDICES, N_JOINTS
from demewalk.worker import pneumatics as pn
from demewalk.worker.actuators import ActuatorBank
from demewalk.worker.c_calls import (
    ERR_CONTACTS,
    ERR_NOT_CONNECTED,
    ERR_STATE,
    ERR_STEP,
    MAX_CONTACTS,
    SENSE_LINKS,
    SENSOR_DOUBLES,
    com_blas,
    dot_blas,
    probe,
    read_probe,
)
from demewalk.worker.c_symbols import CApi, client_handle, find_c_api, find_openblas
from demewalk.worker.native_loop import (
    D_ACCEL,
    D_DT,
    I_ARRAYS,
    I_BODY,
    I_CLINKS,
    I_FOOT_A,
    I_FOOT_B,
    I_KERNEL,
    I_MODE,
    I_NACT,
    I_NJ,
    I_NSUB,
    I_OK,
    I_PLANE,
    I_SLOT,
    I_TIMING,
    I_UIDX,
    N_FNS,
    N_PARAMS,
    N_RESULTS_F,
    N_RESULTS_I,
    N_SETTINGS,
    P_INV_MASS,
    P_TIME,
    Q_FOOT_A,
    Q_FOOT_B,
    Q_FORMS,
    Q_HANDOFF_TICK,
    Q_MAX_CONTACTS,
    Q_NOISY,
    Q_NOMINAL,
    Q_STEPS,
    R_BLOCKS,
    R_CONTACTS,
    R_DIVERGED,
    R_HAVE_COM0,
    R_SAW_DIVERGED,
    R_STATUS,
    R_TICK,
    RF_COM0,
    RF_SUMS,
    RF_TIME,
    SUM_SENSE,
    layout,
    packed_block,
    walk_ticks,
)

Vec = npt.NDArray[np.float64]


class NativeLoopError(RuntimeError):
    """The compiled loop met a client state that pybullet's wrappers would have raised on."""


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
            if read_probe(api.functions, api.table_addr + 8 * cid, body, q[0], qdot[0],
                           np.zeros(SENSOR_DOUBLES)) < 0:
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
        n_contacts = probe(api.functions, api.table_addr + 8 * a, body_a, plane_a, pb.TORQUE_CONTROL, uidx, torques,
                            q, qdot, codes, np.zeros(SENSOR_DOUBLES), sense, links, dist)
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

    After steps(), the views q, qdot (rad, rad/s), tau (N·m), accel, summary (SUM_*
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
        n_ints, d_q, d_qdot, d_tau, d_summary, d_end = layout(n)
        ints = np.zeros(n_ints, dtype=np.int64)
        ints[:N_FNS] = checked.api.functions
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
        rc = packed_block(n_steps, q, qdot, vx, vy, vz, self._ints, self._flt)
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
        com_blas(fns, masses, buf.ctypes.data + 24, y)
        v3, v12 = rng.normal(0.0, scale, 3), rng.normal(0.0, scale, 12)
        if (not np.array_equal(y, masses[1:] @ links) or dot_blas(fns, v3) != float(np.dot(v3, v3))
                or math.sqrt(dot_blas(fns, v3)) != float(np.linalg.norm(v3))
                or dot_blas(fns, v12) != float(np.dot(v12, v12))):
            return False
    return True


def blas_api() -> npt.NDArray[np.int64] | None:
    """Addresses of the dgemv and ddot of the BLAS numpy loaded (B_* order), checked once per process
    against numpy; None where numpy uses another BLAS or the check fails (the tick stays in Python)."""
    if not _blas_checked:
        fns = find_openblas()
        _blas_checked.append(fns if fns is not None and _check_blas(fns) else None)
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

    def __init__(self, blas: npt.NDArray[np.int64], topologies: list[Topology], chromosome_offsets: list[int],
                 balancer: Vec, masses: Vec, inv_mass: float, orientation: Vec, nominal_column: int,
                 error_square: tuple[bool, ...], params: Vec, steps_per_control: int, noisy: bool) -> None:
        """topologies: common.networks.Topology in the order plan topology indices refer to;
        chromosome_offsets: the genome offset of each chromosome and, last, the genome length;
        params: the first N_PARAMS entries of the P_* vector (its P_TIME entry is set per walk)."""
        self.blas = blas
        self.topo_i, self.topo_f = topology_tables(topologies)
        self.offsets = np.array(chromosome_offsets, dtype=np.int64)
        self.balancer = np.ascontiguousarray(balancer, dtype=np.float64)
        self.params = np.concatenate([np.asarray(params, dtype=np.float64)[:N_PARAMS],
                                      np.asarray(masses, dtype=np.float64), np.asarray(orientation, dtype=np.float64)])
        self.params[P_INV_MASS] = float(inv_mass)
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
        rc = walk_ticks(first_tick, n_ticks, native._ints, native._flt, native.bank.kernel_arrays[0], plan_i, plan_f,
                        genome, self.balancer, self.offsets, self.topo_i, self.topo_f, walk_q, walk_a, walk_com,
                        self.blas, params, self.settings, noise, res_i, res_f)
        if rc < 0:
            what = {ERR_NOT_CONNECTED: "Not connected to physics server.", ERR_STEP: "stepSimulation failed.",
                    ERR_STATE: "getJointStates failed.", ERR_CONTACTS: "getContactPoints failed."}
            raise NativeLoopError(what.get(-rc, f"native loop error {-rc}"))
        r, f = res_i.tolist(), res_f.tolist()
        return WalkOutcome(r[R_TICK], r[R_STATUS], bool(r[R_DIVERGED]), bool(r[R_HAVE_COM0]),
                           res_f[RF_COM0:RF_COM0 + 3].copy(), tuple(f[RF_SUMS:RF_SUMS + 6]), r[R_CONTACTS],
                           r[R_BLOCKS], f[RF_TIME], bool(r[R_SAW_DIVERGED]))
