"""One simulated world: PyBullet rigid bodies plus the pneumatic actuator bank. It only measures.

Each World owns its own BulletClient (DIRECT unless a GUI is asked for); there is no global client.
Physics runs at world.physics_hz; the actuator kernel runs every physics step and the controller
command is held for control_dt_s (paper 2.2: a new command every 10 ms).

One class, at some length: everything in World reads or writes its one BulletClient and the
readings kept between step() and measure(), along two paths that must give the same numbers bit
for bit: the Python one here, and the compiled one it hands whole blocks and walks to
(worker/native_binding.py), whose results it keeps where the Python path would have put them.
"""

from __future__ import annotations

import contextlib
import math
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from demewalk.common.config import PneumaticConfig, WorldConfig
from demewalk.common.cstdout import quiet_c_output
from demewalk.common.networks import Topology
from demewalk.common.robot import FOOT_LINK_INDICES, LINKS, N_ACTUATORS, N_JOINTS, joints_to_actuators
from demewalk.worker import pneumatics as pn
from demewalk.worker.actuators import ActuatorBank
from demewalk.worker.bullet import BulletClient, pb, pybullet_data
from demewalk.worker.c_calls import MAX_CONTACTS, SENSE_ORN, SENSE_POS, SENSE_VEL
from demewalk.worker.native_binding import NativeLoop, NativeTick, WalkOutcome, blas_api, native_loop_for
from demewalk.worker.native_loop import (
    N_PARAMS,
    P_DT,
    P_INPUT_NOISE,
    P_LIMITS,
    P_NOISE,
    SUM_BOUND,
    SUM_QDOT_MAX,
    SUM_SENSE,
    SUM_TOUCH,
)
from demewalk.worker.sensors import Imu, imu_reading
from demewalk.worker.tick_kernels import (
    N_READING,
    RD_COM,
    RD_FEET,
    RD_INPUTS,
    RD_ROWS,
    RD_RPY,
    RD_TILT,
    add_noise,
    fall_test,
    read_tick,
    touches,
)

Vec = npt.NDArray[np.float64]
_FOOT_SET = frozenset(FOOT_LINK_INDICES)
_FOOT_A, _FOOT_B = FOOT_LINK_INDICES
_ALL_LINKS = list(range(len(LINKS)))
_JOINTS = list(range(N_JOINTS))


@dataclass(frozen=True, slots=True)
class Measurement:
    """What the task needs to judge one control tick (all positions in m, world frame)."""

    time_s: float
    q: Vec  # joint angles, rad
    qdot: Vec  # joint velocities, rad/s
    torso_pos: Vec  # torso COM
    torso_rpy: tuple[float, float, float]  # roll, pitch, yaw, rad
    com: Vec  # whole-body COM
    feet_centre: Vec  # mean of the two foot COMs
    foot_contacts: tuple[bool, bool]  # left, right
    inputs: Vec  # controller inputs, common.robot.CONTROLLER_INPUTS order
    fallen: bool
    diverged: bool
    # The IMU reading, or what makes it: nothing in a trial reads it, so without sensor noise (whose
    # draws must keep their order) it is only computed when asked for.
    _imu: Imu | tuple[Vec, Vec, tuple[float, ...], float] = field(repr=False)

    @property
    def imu(self) -> Imu:
        """The torso IMU's reading (specific acceleration m/s^2 and angular rate rad/s, torso frame)."""
        src = self._imu
        if isinstance(src, Imu):
            return src
        rot, accel, omega, g = src
        imu = imu_reading(rot, accel, np.array(omega), g)
        object.__setattr__(self, "_imu", imu)
        return imu


class World:
    """A biped on a flat plane with pneumatic actuators; stepping, sensing, pushing, snapshots."""

    def __init__(
        self,
        world_cfg: WorldConfig,
        pneu_cfg: PneumaticConfig,
        *,
        gui: bool = False,
        seed: int = 0,
        native_loop: bool = True,
    ) -> None:
        world_cfg.robot_file()  # there, and the robot the config names
        self.cfg = world_cfg
        self._gui = gui
        with quiet_c_output():  # BulletClient's connect prints "argv[0]=" to the C stdout
            self.client = BulletClient(connection_mode=pb.GUI if gui else pb.DIRECT)
        self._cid: int = self.client._client
        #: The stepSimulation function called by step() on its Python path; a benchmark may wrap it to
        #: time it alone (the native loop times its own calls, see native_timer()).
        self._step_sim = pb.stepSimulation
        self._noisy = (world_cfg.imu_accel_noise_m_s2 > 0 or world_cfg.imu_gyro_noise_rad_s > 0
                       or world_cfg.joint_angle_noise_rad > 0)
        # Sensor noise sizes (tick_kernels.add_noise): the IMU's and the encoders', then one control
        # tick's integrated IMU error on the processed inputs (rates integrate to lean and yaw,
        # accelerations to velocity); and the fall limits (tick_kernels.LIM_* layout).
        dt = world_cfg.control_dt_s
        g, a = world_cfg.imu_gyro_noise_rad_s * dt, world_cfg.imu_accel_noise_m_s2 * dt
        self._noise_sd = np.array((world_cfg.imu_accel_noise_m_s2, world_cfg.imu_gyro_noise_rad_s,
                                   world_cfg.joint_angle_noise_rad))
        self._input_noise_sd = np.array((g, g, a, a, g))
        self._limits = np.array((world_cfg.fall_torso_height_m, world_cfg.fall_tilt_rad,
                                 world_cfg.max_joint_speed_rad_s))
        self.actuators = ActuatorBank(pneu_cfg, world_cfg.physics_dt_s)
        self._noise = np.random.default_rng(seed)
        self._masses = np.zeros(0)
        #: Whether step() may run its physics steps in compiled code (worker/native_loop.py) when
        #: nothing must happen between them; False keeps the Python path. Both give identical results.
        self.native_enabled = native_loop and not gui
        self._native: NativeLoop | None = None
        #: Whether restore_snapshot() may keep the loaded bodies when that is bit-exact; False rebuilds
        #: the world before every restore. Both give identical results.
        self.reuse_bodies = True
        # A trial's drawn conditions (set_trial_physics); the defaults change nothing in the world.
        self._floor_friction: float | None = None
        self._payload_kg = 0.0
        self._latency_steps = 0
        self._nominal_torso: tuple[float, tuple[float, float, float]] | None = None
        #: Commands on their way to the valves under latency: (physics step due, a_nom), by due step.
        self._pending: deque[tuple[int, Vec]] = deque()
        self._step_no = 0  # physics steps since the last rebuild, place or restore (for latency)
        self.rebuild()

    # -- construction -------------------------------------------------------------------------
    def rebuild(self) -> None:
        """(Re)build the world from nothing; used at construction and before a restore."""
        c, cfg = self.client, self.cfg
        c.resetSimulation()
        c.setGravity(0.0, 0.0, -cfg.gravity_m_s2)
        c.setPhysicsEngineParameter(
            fixedTimeStep=cfg.physics_dt_s,
            numSolverIterations=cfg.solver_iterations,
            numSubSteps=0,
            deterministicOverlappingPairs=1,
        )
        c.setAdditionalSearchPath(pybullet_data.getDataPath())
        # Visual shapes only matter in the GUI (renders use their own scene); skipping them makes a
        # rebuild, done before every trial's restore, about a third cheaper.
        visuals = 0 if self._gui else pb.URDF_IGNORE_VISUAL_SHAPES
        self.plane = c.loadURDF("plane.urdf", flags=visuals)
        self.robot = c.loadURDF(str(cfg.urdf), [0.0, 0.0, 1.5], flags=pb.URDF_USE_INERTIA_FROM_FILE | visuals)
        c.changeDynamics(self.plane, -1, lateralFriction=cfg.ground_friction)
        for link in FOOT_LINK_INDICES:
            c.changeDynamics(self.robot, link, lateralFriction=cfg.foot_friction)
            if cfg.foot_spinning_friction_m > 0.0:
                # Bullet combines it with the ground's lateral friction (the ground has none of its
                # own), per contact point; without it a foot on one corner spins freely about it.
                c.changeDynamics(self.robot, link, spinningFriction=cfg.foot_spinning_friction_m)
        for j in range(N_JOINTS):
            # No joint damping from PyBullet: the actuator model has its own friction.
            c.changeDynamics(self.robot, j, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0)
        c.changeDynamics(self.robot, -1, linearDamping=0.0, angularDamping=0.0)
        # PyBullet's default velocity motors would fight the actuators; switch them off.
        c.setJointMotorControlArray(
            self.robot, list(range(N_JOINTS)), pb.VELOCITY_CONTROL, forces=[0.0] * N_JOINTS
        )
        if self._masses.size == 0:
            masses = [c.getDynamicsInfo(self.robot, i)[0] for i in range(-1, N_JOINTS)]
            self._masses = np.array(masses)
            self._inv_mass = 1.0 / float(self._masses.sum())
        self._apply_trial_physics()
        self._pending.clear()
        self._step_no = 0
        self.time_s = 0.0
        self._last_vel = np.zeros(3)
        self._accel = np.zeros(3)
        self._push_force = np.zeros(3)
        self._push_steps_left = 0
        self._lowering: int | None = None
        self._torques = np.zeros(N_JOINTS)
        self._forget_readings()
        # Fresh bodies: restore_snapshot() may restore onto them as they are.
        self._bodies_clean = not self._gui
        if self.native_enabled:
            old = self._native
            # A rebuild loads the same bodies under the same ids into the same client: the loop bound
            # to them stays valid (and a benchmark's timer on it keeps counting).
            if old is None or (old.body, old.plane) != (self.robot, self.plane):
                self._native = native_loop_for(self._cid, self.robot, self.plane, str(cfg.urdf), self.actuators)

    def set_trial_physics(self, friction: float | None = None, payload_kg: float = 0.0,
                          latency_steps: int = 0) -> None:
        """A trial's drawn physics, kept across rebuilds and restores until set again: the combined floor
        friction coefficient (ground x foot; None: world.ground_friction), a mass (kg) added to the
        torso and spread as its own is, and the control latency in physics steps (set_command()).

        At the defaults nothing in the world differs from one that never had this called (the bodies'
        friction and masses are only written once a value was drawn). The masses measure() reads stay
        the robot's own: the payload is the world's, not the controller's or the score's.
        """
        if latency_steps < 0:
            raise ValueError(f"latency_steps must be >= 0, got {latency_steps}")
        if latency_steps != self._latency_steps:
            self._pending.clear()  # another trial's commands: a rebuild or restore follows
        self._floor_friction, self._payload_kg, self._latency_steps = friction, payload_kg, latency_steps
        self._apply_trial_physics()

    def _apply_trial_physics(self) -> None:
        """Write the drawn friction and payload into the bodies (the loaded ones: after a rebuild, or
        kept ones before a restore, which leaves dynamics as they are)."""
        drawn = self._floor_friction is not None or self._payload_kg != 0.0
        if not drawn and self._nominal_torso is None:
            return  # nothing was ever drawn: the bodies as loaded, bit for bit
        c, cfg = self.client, self.cfg
        if self._nominal_torso is None:  # read before any change: the robot's own torso
            info = c.getDynamicsInfo(self.robot, -1)
            self._nominal_torso = (float(info[0]), (float(info[2][0]), float(info[2][1]), float(info[2][2])))
        # Bullet multiplies the two bodies' lateral frictions, and the soles' torsional friction by the
        # ground's, so setting the ground's scales both with the drawn coefficient.
        friction = self._floor_friction
        ground = cfg.ground_friction if friction is None else friction / cfg.foot_friction
        c.changeDynamics(self.plane, -1, lateralFriction=ground)
        mass, inertia = self._nominal_torso
        scale = (mass + self._payload_kg) / mass
        if scale <= 0.0:
            raise ValueError(f"a payload of {self._payload_kg} kg leaves the {mass} kg torso no mass")
        c.changeDynamics(self.robot, -1, mass=mass * scale, localInertiaDiagonal=[x * scale for x in inertia])

    @property
    def latency_steps(self) -> int:
        """Physics steps between set_command() and the command reaching the valves."""
        return self._latency_steps

    def native_timer(self) -> NativeLoop | None:
        """The compiled loop, for benchmarks that time its stepSimulation calls (None if unused); the
        Python path's calls are timed by wrapping _step_sim."""
        return self._native if self.native_enabled else None

    @property
    def native_loop(self) -> bool:
        """Whether step() uses the compiled loop when it can (False: PyBullet's C API was not found
        or not trusted in this build, or the World was made with native_loop=False)."""
        return self.native_enabled and self._native is not None

    @property
    def total_mass_kg(self) -> float:
        return float(self._masses.sum())

    # -- placing the robot --------------------------------------------------------------------
    def place(self, q: Vec, height_m: float | None = None, yaw_rad: float = 0.0) -> None:
        """Put the robot upright with joint angles q, its lowest sole height_m above the plane."""
        c = self.client
        self._bodies_clean = False
        for j in range(N_JOINTS):
            c.resetJointState(self.robot, j, float(q[j]), 0.0)
        orn = c.getQuaternionFromEuler([0.0, 0.0, yaw_rad])
        c.resetBasePositionAndOrientation(self.robot, [0.0, 0.0, 1.5], orn)
        c.resetBaseVelocity(self.robot, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
        lowest = min(self._sole_height(link) for link in FOOT_LINK_INDICES)
        drop = lowest - (0.0 if height_m is None else height_m)
        c.resetBasePositionAndOrientation(self.robot, [0.0, 0.0, 1.5 - drop], orn)
        self._forget_readings()
        self.actuators.reset(np.asarray(q, dtype=np.float64))
        self._pending.clear()
        self._last_vel = np.zeros(3)
        self._accel = np.zeros(3)

    def _sole_height(self, link: int) -> float:
        aabb_min, _ = self.client.getAABB(self.robot, link)
        return float(aabb_min[2])

    def lower(self, speed_m_s: float, release_s: float = 0.3) -> None:
        """Hang the torso on a crane, lower it at speed_m_s until both feet touch, then let go.

        The crane is a fixed constraint whose target height goes down each physics step. Once both
        feet are on the ground it stops, and its force limit ramps to zero over release_s, so the
        legs take the weight gradually (see _crane_step()).
        """
        c = self.client
        self._bodies_clean = False
        pos, orn = c.getBasePositionAndOrientation(self.robot)
        self._crane = c.createConstraint(
            self.robot, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0], pos, [0, 0, 0, 1], orn
        )
        self._crane_pos = np.array(pos)
        self._crane_orn = orn
        self._crane_speed = speed_m_s
        self._crane_max_n = 3.0 * self.total_mass_kg * self.cfg.gravity_m_s2
        self._crane_release_steps = max(1, round(release_s / self.cfg.physics_dt_s))
        c.changeConstraint(self._crane, pos, orn, maxForce=self._crane_max_n)
        self._lowering = 0

    @property
    def lowering(self) -> bool:
        """Whether the robot still hangs on the crane."""
        return self._lowering is not None

    def _crane_step(self) -> None:
        c = self.client
        assert self._lowering is not None
        if self._lowering == 0:
            touching = {pt[3] for pt in c.getContactPoints(bodyA=self.robot, bodyB=self.plane)}
            if touching >= _FOOT_SET:
                self._lowering = 1
            else:
                self._crane_pos[2] -= self._crane_speed * self.cfg.physics_dt_s
                c.changeConstraint(
                    self._crane, self._crane_pos.tolist(), self._crane_orn, maxForce=self._crane_max_n
                )
            return
        frac = 1.0 - self._lowering / self._crane_release_steps
        if frac <= 0.0:
            c.removeConstraint(self._crane)
            self._lowering = None
            return
        c.changeConstraint(
            self._crane, self._crane_pos.tolist(), self._crane_orn, maxForce=frac * self._crane_max_n
        )
        self._lowering += 1

    def seed_noise(self, seq: np.random.SeedSequence) -> None:
        """Restart the sensor-noise stream: trials seed it, so noise never depends on job order."""
        self._noise = np.random.default_rng(seq)

    # -- acting -------------------------------------------------------------------------------
    def set_command(self, a_nom: Vec) -> None:
        """Nominal positions of the 12 actuators (actuator coordinates, rad), held until changed; under
        a control latency (set_trial_physics) they reach the valves that many physics steps later."""
        if self._latency_steps == 0:
            self.actuators.set_command(a_nom)
            return
        self._pending.append((self._step_no + self._latency_steps, np.array(a_nom, dtype=np.float64)))

    def push(self, force_n: Vec, duration_s: float) -> None:
        """Apply a horizontal force (N, world frame) to the torso COM for duration_s."""
        self._bodies_clean = False
        self._push_force = np.asarray(force_n, dtype=np.float64)
        self._push_steps_left = max(1, round(duration_s / self.cfg.physics_dt_s))

    def step(self, n_steps: int = 1) -> None:
        """Advance the world by n physics steps: actuator kernel, torques, stepSimulation; commands
        delayed by a latency reach the valves at their physics step, within the n."""
        if not self._pending:
            self._step_block(n_steps)
            self._step_no += n_steps
            return
        v0 = np.array(self._base_vel[0] if self._base_vel is not None else self._read_base_vel()[0])
        left = n_steps
        while left > 0:
            while self._pending and self._pending[0][0] <= self._step_no:
                self.actuators.set_command(self._pending.popleft()[1])
            block = min(left, self._pending[0][0] - self._step_no) if self._pending else left
            self._step_block(block)
            self._step_no += block
            left -= block
        while self._pending and self._pending[0][0] <= self._step_no:  # due now: in force from here on
            self.actuators.set_command(self._pending.popleft()[1])
        if n_steps > 0:  # the torso acceleration over the whole call, as without latency
            self._accel = (self._last_vel - v0) / (n_steps * self.cfg.physics_dt_s)

    def _step_block(self, n_steps: int) -> None:
        """n physics steps under the command in force (step() without latency)."""
        q, qdot = self._joints if self._joints is not None else self._read_joints()
        vel_before = self._base_vel[0] if self._base_vel is not None else self._read_base_vel()[0]
        native = self.native_walk_loop()
        if native is not None and n_steps > 0:
            self._native_step(native, q, qdot, vel_before, n_steps)
            return
        # The raw pybullet functions with an explicit client id: BulletClient's per-call wrapper
        # costs about a microsecond, a noticeable share of a 25-50 us physics step. Joint states are
        # read once per physics step, right after it, and kept for the next step and for measure().
        cid, robot, joints = self._cid, self.robot, _JOINTS
        get_states, set_torques, step_sim = pb.getJointStates, pb.setJointMotorControlArray, self._step_sim
        actuators = self.actuators
        for _ in range(n_steps):
            tau = actuators.step(q, qdot)
            set_torques(robot, joints, pb.TORQUE_CONTROL, forces=tau.tolist(), physicsClientId=cid)
            if self._push_steps_left > 0:
                pos = pb.getBasePositionAndOrientation(robot, physicsClientId=cid)[0]
                pb.applyExternalForce(robot, -1, self._push_force.tolist(), pos, pb.WORLD_FRAME,
                                      physicsClientId=cid)
                self._push_steps_left -= 1
            if self._lowering is not None:
                self._crane_step()
            step_sim(physicsClientId=cid)
            states = get_states(robot, joints, physicsClientId=cid)
            q = np.array([s[0] for s in states])
            qdot = np.array([s[1] for s in states])
        self._finish_step(n_steps, q, qdot, tau, vel_before, self._read_base_vel()[0])
        self._pose = self._link_com = self._touch = self._bounds = None

    def _native_step(self, native: NativeLoop, q: Vec, qdot: Vec, vel_before: tuple[float, ...],
                     n_steps: int) -> None:
        """step() through the compiled loop: the same C calls in the same order as the Python path
        (worker/native_loop.py), then the readings measure() takes next, kept for it."""
        n_contacts = native.steps(q, qdot, vel_before, n_steps)
        self.time_s += n_steps * self.cfg.physics_dt_s
        self._keep_native_readings(native, n_contacts)

    def native_walk_loop(self) -> NativeLoop | None:
        """The compiled loop, if World.step() would run its next steps through it and a compiled
        walk (worker/native_binding.NativeTick) may drive it: else None."""
        native = self._native if self.native_enabled else None
        # Nothing may happen between the physics steps on the Python side for the compiled loop to
        # run them. It calls the kernel on the arrays of the bank it was bound to, so a bank swapped
        # in since, or one whose step() was replaced (a test's probe, a subclass), keeps the Python
        # path, where that bank's step() runs.
        bank = self.actuators
        if (native is not None and self._push_steps_left == 0 and self._lowering is None
                and native.bank is bank and type(bank) is ActuatorBank and "step" not in bank.__dict__):
            return native
        return None

    def native_tick(self, topologies: list[Topology], chromosome_offsets: list[int], balancer: Vec,
                    error_square: tuple[bool, ...]) -> NativeTick | None:
        """The compiled control tick for a controller of these networks (topologies in the order of
        the plans' topology indices, the genome's chromosome offsets and its length, the balancer's
        weights) and score forms (scoring.ERROR_TERMS order, True for square) measured as measure()
        does in this world; None where the tick must stay in Python (no trusted C API or BLAS)."""
        blas = blas_api()
        if blas is None or not self.native_loop:
            return None
        cfg = self.cfg
        params = np.zeros(N_PARAMS)
        params[P_LIMITS:P_LIMITS + 3], params[P_NOISE:P_NOISE + 3] = self._limits, self._noise_sd
        params[P_INPUT_NOISE:P_INPUT_NOISE + 5] = self._input_noise_sd
        params[P_DT] = cfg.physics_dt_s
        return NativeTick(blas, topologies, chromosome_offsets, balancer, self._masses, self._inv_mass,
                          self.actuators.orientation, pn.S_NOMINAL, error_square, params, cfg.steps_per_control,
                          self._noisy)

    def walk_native(self, tick: NativeTick, genome: npt.NDArray[np.float32], tables: tuple[Vec, Vec, Vec],
                    plan_i: npt.NDArray[np.int64], plan_f: Vec, first_tick: int, n_ticks: int) -> WalkOutcome | None:
        """A trial's walk loop in compiled code (NativeTick.walk) from this world just restored, or
        None if it must run in Python (see native_walk_loop()); afterwards the world holds the same
        time and readings as after the same ticks on the Python path."""
        native = self.native_walk_loop()
        if (native is None or self._joints is not None or self._base_vel is not None
                or self._latency_steps > 0):  # the compiled walk sets its commands at once
            return None
        out = tick.walk(native, self._noise, genome, tables, plan_i, plan_f, first_tick, n_ticks, self.time_s)
        self.time_s = out.time_s
        if out.saw_divergence:
            self._bodies_clean = False
        if out.blocks > 0:
            self._keep_native_readings(native, out.contacts)
        return out

    def _keep_native_readings(self, native: NativeLoop, n_contacts: int) -> None:
        """Keep what the compiled loop read after its last physics block, for measure() and step()."""
        self._joints = (native.q.copy(), native.qdot.copy())
        self._torques = native.tau.copy()
        # The loop computed the acceleration as _finish_step() does, with the same operations.
        self._accel = native.accel.copy()
        summary = native.summary.tolist()
        s = summary[SUM_SENSE:]
        self._base_vel = (tuple(s[SENSE_VEL:SENSE_VEL + 3]), tuple(s[SENSE_VEL + 3:SENSE_VEL + 6]))
        self._last_vel = np.array(self._base_vel[0])
        self._pose = (tuple(s[SENSE_POS:SENSE_POS + 3]), tuple(s[SENSE_ORN:SENSE_ORN + 4]))
        self._link_com = native.link_com.copy()
        self._bounds = (summary[SUM_BOUND], summary[SUM_QDOT_MAX])
        # With more points than the loop reports, measure() asks getContactPoints itself.
        t = SUM_TOUCH
        self._touch = ((summary[t] > 0.0, summary[t + 1] > 0.0, summary[t + 2] > 0.0)
                       if n_contacts <= MAX_CONTACTS else None)

    def _finish_step(self, n_steps: int, q: Vec, qdot: Vec, tau: Vec, vel_before: tuple[float, ...],
                     vel_after: tuple[float, ...]) -> None:
        """Keep the readings after n_steps physics steps; the torso acceleration (m/s^2) is the base
        velocity change over them."""
        self._joints = (q, qdot)
        self._torques = tau
        self.time_s += n_steps * self.cfg.physics_dt_s
        inv = 1.0 / (n_steps * self.cfg.physics_dt_s)
        self._accel = np.array([(a - b) * inv for a, b in zip(vel_after, vel_before, strict=True)])
        self._last_vel = np.array(vel_after)

    def _read_joints(self) -> tuple[Vec, Vec]:
        states = pb.getJointStates(self.robot, _JOINTS, physicsClientId=self._cid)
        self._joints = (np.array([s[0] for s in states]), np.array([s[1] for s in states]))
        return self._joints

    def _read_base_vel(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        self._base_vel = pb.getBaseVelocity(self.robot, physicsClientId=self._cid)
        return self._base_vel

    def _forget_readings(self) -> None:
        """Drop the kept joint, base and link readings after the state was changed from outside step()."""
        self._joints = None
        self._base_vel = None
        # Kept by the native loop only: what getBasePositionAndOrientation, getLinkStates (link COMs)
        # and getContactPoints (which links of the robot touch the plane) return after its last step.
        self._pose: tuple[tuple[float, ...], tuple[float, ...]] | None = None
        self._link_com: Vec | None = None
        # (foot A touches, foot B touches, another link touches)
        self._touch: tuple[bool, bool, bool] | None = None
        # Also tick_kernels.reading_bounds() of the readings after the block, which decide
        # measure()'s finite and diverged cheaply.
        self._bounds: tuple[float, float] | None = None

    def step_control(self) -> None:
        """Advance by one control period (control_dt_s)."""
        self.step(self.cfg.steps_per_control)

    def vent_actuators(self) -> None:
        """Turn the actuators off: every chamber to exhaust, joints go limp."""
        self.actuators.vent()

    # -- measuring ----------------------------------------------------------------------------
    def joint_state(self) -> tuple[Vec, Vec]:
        """Joint angles (rad) and velocities (rad/s)."""
        q, qdot = self._joints if self._joints is not None else self._read_joints()
        return q.copy(), qdot.copy()

    def actuator_positions(self) -> Vec:
        """The actuators' present coordinates (rad)."""
        return joints_to_actuators(self.joint_state()[0])

    def measure(self) -> Measurement:
        """Everything the controller and the task read at a control tick (worker/tick_kernels.py
        computes it, as the compiled walk does)."""
        cid, robot = self._cid, self.robot
        q, qdot = self._joints if self._joints is not None else self._read_joints()
        # The native loop keeps the pose, link COMs and contacts it read after its last step; the
        # Python path reads them here. Both are the same numbers.
        pose = self._pose
        pos, orn = pose if pose is not None else pb.getBasePositionAndOrientation(robot, physicsClientId=cid)
        vel, omega = self._base_vel if self._base_vel is not None else self._read_base_vel()
        link_com = self._link_com
        if link_com is None:
            link_com = np.array([ls[0] for ls in pb.getLinkStates(robot, _ALL_LINKS, physicsClientId=cid)])
        touch = self._touch
        if touch is None:
            points = pb.getContactPoints(bodyA=robot, bodyB=self.plane, physicsClientId=cid)
            touch = touches(np.array([pt[3] for pt in points], dtype=np.int64), _FOOT_A, _FOOT_B)
        torso_pos = np.array(pos)
        rd = np.empty(N_READING)
        read_tick(torso_pos, orn, vel, self._masses[1:] @ link_com, self._masses[0], self._inv_mass,
                  link_com[_FOOT_A], link_com[_FOOT_B], rd)
        rot = rd[RD_ROWS:RD_ROWS + 9].reshape(3, 3)
        inputs = rd[RD_INPUTS:RD_INPUTS + 5].copy()
        imu: Imu | tuple[Vec, Vec, tuple[float, ...], float] = (rot, self._accel, omega, self.cfg.gravity_m_s2)
        if self._noisy:
            q, drawn = q.copy(), np.empty(6)
            add_noise(self._noise, self._noise_sd, self._input_noise_sd, q, inputs, drawn)
            clean = imu_reading(rot, self._accel, np.array(omega), self.cfg.gravity_m_s2)
            imu = Imu(clean.accel_m_s2 + drawn[:3], clean.gyro_rad_s + drawn[3:])
        # Every term finite and none large enough for a sum to overflow (known from the compiled
        # loop's bounds, without noise) spares the sums.
        bounds = self._bounds
        bound, qdot_max = bounds if bounds is not None and not self._noisy else (math.inf, math.inf)
        finite, diverged, fallen = fall_test(q, qdot, torso_pos, rd[RD_TILT], touch[2], bound, qdot_max,
                                             self._limits)
        rpy = (rd[RD_RPY], rd[RD_RPY + 1], rd[RD_RPY + 2]) if finite else (math.nan, math.nan, math.nan)
        if diverged:
            self._bodies_clean = False
        return Measurement(
            time_s=self.time_s,
            q=q,
            qdot=qdot,
            torso_pos=torso_pos,
            torso_rpy=(float(rpy[0]), float(rpy[1]), float(rpy[2])),
            com=rd[RD_COM:RD_COM + 3].copy(),
            feet_centre=rd[RD_FEET:RD_FEET + 3].copy(),
            foot_contacts=(bool(touch[0]), bool(touch[1])),
            inputs=inputs,
            fallen=bool(fallen),
            diverged=bool(diverged),
            _imu=imu,
        )

    # -- snapshots ----------------------------------------------------------------------------
    def save_snapshot(self, path: str | Path) -> None:
        """Write the world's whole state: rigid bodies to a .bullet file, the rest beside it."""
        if self._lowering is not None:
            raise RuntimeError("cannot snapshot while the robot hangs on the crane")
        path = Path(path)
        self.client.saveBullet(str(path))
        extra = np.concatenate(
            [
                [self.time_s],
                self._last_vel,
                self._accel,
                self._push_force,
                [float(self._push_steps_left)],
                self.actuators.get_state(),
                # Under latency, the commands still on their way (steps until due, a_nom): nothing
                # without it, so the file is the one before latency existed.
                *[[float(due - self._step_no), *cmd] for due, cmd in self._pending],
            ]
        )
        np.save(path.with_suffix(".npy"), extra)

    def restore_snapshot(self, path: str | Path) -> None:
        """Reset the world to a snapshot, bit-reproducibly: the same as a world rebuilt from nothing
        and restored from the .bullet file.

        restoreState from memory leaks contact history into the result (see the project's PyBullet
        notes). restoreState from the file does not, on the bodies of a fresh world, and, as measured,
        neither on the same bodies after a walk that only stepped them (bench/restore.py compares the
        options; tests hold kept and rebuilt worlds equal, in one process and across two). So the
        bodies are kept when nothing but stepping and finite readings happened since the last rebuild
        or restore, which skips the rebuild's resetSimulation and URDF loads, most of a restore's
        cost. Anything else (placing, the crane, a push, a diverged reading, a GUI, reuse_bodies
        False) rebuilds first.
        """
        path = Path(path)
        if not (self._bodies_clean and self.reuse_bodies):
            self.rebuild()
        self.client.restoreState(fileName=str(path))
        self._bodies_clean = not self._gui
        self._lowering = None
        self._torques = np.zeros(N_JOINTS)
        self._forget_readings()
        extra = np.load(path.with_suffix(".npy"))
        self.time_s = float(extra[0])
        self._last_vel = extra[1:4].copy()
        self._accel = extra[4:7].copy()
        self._push_force = extra[7:10].copy()
        self._push_steps_left = int(extra[10])
        n_state = self.actuators.get_state().size
        self.actuators.set_state(extra[11:11 + n_state])
        self._pending.clear()
        self._step_no = 0
        for row in extra[11 + n_state:].reshape(-1, 1 + N_ACTUATORS):
            self._pending.append((int(row[0]), row[1:].copy()))

    def close(self) -> None:
        with contextlib.suppress(pb.error):
            self.client.disconnect()

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
