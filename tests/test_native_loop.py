"""The compiled physics loop (worker/native_loop.py) against the Python path, in real PyBullet worlds.

Both paths must make the same C calls with the same values: every reading, torque and actuator state
is compared bit for bit, never to a tolerance. Nothing here asserts on timings.
"""

from pathlib import Path

import numpy as np
import pybullet as pb
import pytest

from demewalk.common.config import RunConfig
from demewalk.common.genome import GenomeLayout
from demewalk.common.robot import N_JOINTS, joints_to_actuators
from demewalk.common.trajectories import standing_pose
from demewalk.worker import c_symbols, native_binding
from demewalk.worker.actuators import ActuatorBank
from demewalk.worker.trial import TrialRunner
from demewalk.worker.world import World
from tests.helpers import pinned_pybullet, require

CFG = RunConfig()
Q0 = standing_pose(CFG.trajectory)

@pytest.fixture(scope="module")
def c_api() -> None:
    """For the compiled-versus-Python tests: skip where the C API is not found (this pybullet build hides
    its client table, or DEMEWALK_NO_NATIVE_LOOP=1); in CI with the pinned pybullet, fail instead."""
    require(c_symbols.find_c_api() is not None, "pybullet's C API (client table) for the compiled loop",
            pinned_pybullet())


#: Every test but the fallback ones, which need no C API, compares or drives the compiled path.
needs_c_api = pytest.mark.usefixtures("c_api")


def _record(world: World, seconds: float, wobble: float = 0.05, push_at: int | None = None) -> list[tuple]:
    """Lower the robot, then hold a slowly varying pose for `seconds`, pushing once; every tick's
    readings, torques and actuator state."""
    world.place(Q0, height_m=0.02)
    world.set_command(joints_to_actuators(Q0))
    world.lower(0.2)
    out = []
    for i in range(round(seconds / CFG.world.control_dt_s)):
        if i == push_at:
            world.push(np.array([30.0, -20.0, 0.0]), 0.05)
        m = world.measure()
        world.set_command(joints_to_actuators(Q0) + wobble * np.sin(0.07 * i + np.arange(N_JOINTS)))
        world.step_control()
        out.append((m.q, m.qdot, m.torso_pos, np.array(m.torso_rpy), m.com, m.feet_centre,
                    np.array(m.foot_contacts), m.inputs, m.imu.accel_m_s2, m.imu.gyro_rad_s,
                    np.array([m.fallen, m.diverged, m.time_s]), world._torques.copy(), world.actuators.get_state()))
    return out


def _assert_identical(a: list[tuple], b: list[tuple]) -> None:
    assert len(a) == len(b)
    for tick, (x, y) in enumerate(zip(a, b, strict=True)):
        for k, (u, v) in enumerate(zip(x, y, strict=True)):
            assert np.array_equal(u, v, equal_nan=True), f"tick {tick}, field {k}: {u} != {v}"


@needs_c_api
def test_standing_and_a_push_are_bit_identical_with_and_without_the_native_loop():
    with World(CFG.world, CFG.pneumatics, native_loop=False) as py, World(CFG.world, CFG.pneumatics) as nat:
        assert not py.native_loop
        assert nat.native_loop, "the C API was found but not trusted in this build"
        a = _record(py, 2.5, push_at=150)
        b = _record(nat, 2.5, push_at=150)
    assert not nat.lowering, "the crane let go, so the native block ran for most of the run"
    _assert_identical(a, b)


@needs_c_api
def test_a_walk_trial_gives_the_same_result_with_the_native_loop_forced_off_and_on():
    layout = GenomeLayout.from_config(CFG.trajectory, CFG.network)
    genome = np.random.default_rng(7).normal(0.0, 0.3, layout.n_weights).astype(np.float32)
    results = []
    for native in (False, True):
        with TrialRunner(CFG) as runner:
            runner.world.native_enabled = native
            results.append([runner.run_trial(genome, runner.tests[10], seed) for seed in (11, 22)])
            assert runner.world.native_loop == native
    assert results[0] == results[1]
    assert any(tr.time_survived_s > 0.5 for tr in results[0]), "the walk ran long enough to compare"


@needs_c_api
def test_two_worlds_at_once_each_drive_their_own_client():
    # Interleaved stepping with different commands: a handle mixed up between the clients would
    # send one robot's torques to the other, or read the other's joints.
    def interleaved(native: bool) -> tuple[list[tuple], list[tuple]]:
        with World(CFG.world, CFG.pneumatics, native_loop=native) as a, \
                World(CFG.world, CFG.pneumatics, native_loop=native) as b:
            assert a._cid != b._cid
            assert a.native_loop == b.native_loop == native
            out_a, out_b = [], []
            for w in (a, b):
                w.place(Q0, height_m=0.0)
                w.set_command(joints_to_actuators(Q0))
            for i in range(120):
                for w, wobble, out in ((a, 0.0, out_a), (b, 0.15, out_b)):
                    w.set_command(joints_to_actuators(Q0) + wobble * np.sin(0.1 * i))
                    w.step_control()
                    q, qdot = w.joint_state()
                    states = pb.getJointStates(w.robot, list(range(N_JOINTS)), physicsClientId=w._cid)
                    assert np.array_equal(q, [s[0] for s in states]), "the kept joints are this client's"
                    out.append((q, qdot, w._torques.copy(), w.actuators.get_state()))
            return out_a, out_b

    py_a, py_b = interleaved(False)
    nat_a, nat_b = interleaved(True)
    assert not np.array_equal(py_a[-1][0], py_b[-1][0])
    _assert_identical(py_a, nat_a)
    _assert_identical(py_b, nat_b)


def test_without_the_client_table_the_world_falls_back_to_the_python_path(monkeypatch):
    monkeypatch.setattr(native_binding, "_validated", {})
    monkeypatch.setattr(native_binding, "find_c_api", lambda so_path=None: None)
    with World(CFG.world, CFG.pneumatics) as w:
        assert not w.native_loop and w.native_timer() is None
        a = _record(w, 0.6)
    with World(CFG.world, CFG.pneumatics, native_loop=False) as w:
        b = _record(w, 0.6)
    _assert_identical(a, b)


def test_the_disable_variable_and_a_file_without_the_symbols_give_no_c_api(monkeypatch, tmp_path):
    monkeypatch.setenv(c_symbols.DISABLE_ENV, "1")
    assert c_symbols.find_c_api() is None
    monkeypatch.delenv(c_symbols.DISABLE_ENV)
    not_elf = tmp_path / "x.so"
    not_elf.write_bytes(b"not an ELF file at all" * 10)
    assert c_symbols.elf_symbols(not_elf, {"sPhysicsClients1"}) == {}
    assert c_symbols.find_c_api(str(not_elf)) is None


@needs_c_api
def test_the_client_table_is_found_in_the_symbol_table():
    syms = c_symbols.elf_symbols(Path(pb.__file__), {"sPhysicsClients1", "b3GetStatusType", "no_such_symbol"})
    assert set(syms) == {"sPhysicsClients1", "b3GetStatusType"}
    api = c_symbols.find_c_api()
    assert api is not None and api.table_len == syms["sPhysicsClients1"][1] // 8
    cid = pb.connect(pb.DIRECT)
    try:
        assert c_symbols.client_handle(api, cid) != 0
    finally:
        pb.disconnect(physicsClientId=cid)
    assert c_symbols.client_handle(api, cid) == 0, "pybullet clears the slot of a closed client"


@needs_c_api
def test_a_closed_world_raises_instead_of_touching_a_freed_client():
    w = World(CFG.world, CFG.pneumatics)
    assert w.native_loop
    w.place(Q0, height_m=0.0)
    w.step(2)
    loop = w.native_timer()
    assert loop is not None
    w.close()
    q = np.zeros(N_JOINTS)
    with pytest.raises(native_binding.NativeLoopError):
        loop.steps(q, q, (0.0, 0.0, 0.0), 1)


@needs_c_api
def test_a_client_table_in_the_wrong_place_is_never_trusted_nor_driven(monkeypatch):
    api = c_symbols.find_c_api()
    assert api is not None
    stepped = []
    real_probe = native_binding.probe
    monkeypatch.setattr(native_binding, "probe", lambda *a: stepped.append(1) or real_probe(*a))
    for offset in (-8, 8):
        # One slot off, the handle found is another client's: the read-only check must refuse it
        # before any torque or step reaches that client.
        shifted = c_symbols.CApi(api.table_addr + offset, api.table_len, api.functions)
        assert native_binding._validate(shifted, str(CFG.world.urdf), N_JOINTS) is None
    assert not stepped
    monkeypatch.setattr(native_binding, "_validated", {})
    shifted = c_symbols.CApi(api.table_addr + 8, api.table_len, api.functions)
    monkeypatch.setattr(native_binding, "find_c_api", lambda so_path=None: shifted)
    with World(CFG.world, CFG.pneumatics) as w:
        assert not w.native_loop


@needs_c_api
def test_bench_sim_reports_which_path_it_timed():
    from demewalk.worker.benchmarks import bench_sim

    out = bench_sim(CFG, seconds=0.2)
    assert out["native_loop"] is True
    assert out["still_standing"]
    assert out["bare_steps_per_s"] > 0 and out["loop_steps_per_s"] > 0


@needs_c_api
def test_a_rebuild_keeps_the_loop_and_a_trial_runner_uses_it():
    with TrialRunner(CFG) as runner:
        loop = runner.world.native_timer()
        assert loop is not None
        loop.time_steps(True)
        runner.run_trial(runner.layout.zeros(), runner.tests[0], 11)
        assert runner.world.native_timer() is loop, "restoring the snapshot rebuilt the world, same loop"
        assert loop.step_time_s > 0.0, "the walk ran through the native loop"


@needs_c_api
def test_collapse_and_divergence_read_the_same_with_and_without_the_native_loop():
    # Vented actuators topple the robot (fallen, contacts off the feet); a NaN command then makes
    # the simulation diverge: the cheap finiteness check must give way to the full one identically.
    def run(native: bool) -> list[tuple]:
        with World(CFG.world, CFG.pneumatics, native_loop=native) as w:
            w.place(Q0, height_m=0.0)
            w.set_command(joints_to_actuators(Q0))
            out = []
            for i in range(200):
                if i == 20:
                    w.vent_actuators()
                if i == 150:
                    w.actuators.reset(Q0, np.full(N_JOINTS, np.nan))
                m = w.measure()
                out.append((m.q, m.qdot, m.torso_pos, np.array(m.torso_rpy), m.com, m.feet_centre,
                            np.array(m.foot_contacts), m.imu.accel_m_s2, np.array([m.fallen, m.diverged])))
                w.step_control()
            return out

    a, b = run(False), run(True)
    _assert_identical(a, b)
    assert any(x[-1][0] for x in a), "it fell"
    assert a[-1][-1][1], "it diverged"


@needs_c_api
def test_a_swapped_actuator_bank_is_stepped_not_the_one_the_loop_was_bound_to():
    def run(native: bool) -> list[tuple]:
        with World(CFG.world, CFG.pneumatics, native_loop=native) as w:
            w.place(Q0, height_m=0.0)
            w.set_command(joints_to_actuators(Q0))
            w.step_control()
            w.actuators = ActuatorBank(CFG.pneumatics, CFG.world.physics_dt_s)
            w.actuators.reset(Q0)
            out = []
            for _ in range(20):
                w.step_control()
                out.append((*w.joint_state(), w.actuators.get_state()))
            return out

    _assert_identical(run(False), run(True))
