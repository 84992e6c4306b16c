"""Floors, payloads and latencies drawn per trial, and the stance feet's slip (issue 28), in real worlds.

At their defaults the new trial fields leave the config digest and every trial bit for bit as they
were; set, they are drawn from the trial's seed, shared under common random numbers, and really
change PyBullet's contact friction, the torso's mass and when a command reaches the valves.
"""

from __future__ import annotations

import json

import numpy as np
import pybullet as pb
import pytest

from demewalk.common.config import LEGACY_VALUES, ConfigError, RunConfig, apply_overrides, load_config
from demewalk.common.robot import FOOT_LINK_INDICES, N_ACTUATORS, joints_to_actuators
from demewalk.common.seeding import trial_seeds
from demewalk.common.trajectories import standing_pose
from demewalk.master.export import controller_path, load_controller
from demewalk.worker import pneumatics as pn
from demewalk.worker.foot_slip import FootSlipMeter, measure_trial
from demewalk.worker.trial import TrialRunner, trial_condition
from demewalk.worker.world import World

#: The default config's digest since the pushes' cap (docs/results.md); walker.json records it too.
DEFAULT_DIGEST = "36b8d3d3d729346e025c36f2c75600d93b4a73c29b9940e59152599c72e8f3dd"
NEW_FIELDS = ("friction_min", "friction_max", "payload_kg_min", "payload_kg_max", "latency_s_min", "latency_s_max")
CFG = RunConfig()
FLOORS = ["trial.friction_min=0.4", "trial.friction_max=2.0"]
EVERYTHING = [*FLOORS, "trial.payload_kg_min=-5", "trial.payload_kg_max=5", "trial.latency_s_min=0.01",
              "trial.latency_s_max=0.05"]
Q0 = standing_pose(CFG.trajectory)


def _stand(world: World, seconds: float = 1.5) -> None:
    world.rebuild()
    world.place(Q0, height_m=0.02)
    world.set_command(joints_to_actuators(Q0))
    world.lower(0.2)
    for _ in range(round(seconds / CFG.world.control_dt_s)):
        world.step_control()


def _nominal(world: World) -> np.ndarray:
    """The commands in force at the valves (actuator coordinates, rad)."""
    state = world.actuators.get_state().reshape(N_ACTUATORS, pn.N_STATE)
    return state[:, pn.S_NOMINAL] * world.actuators.orientation


# -- the config ---------------------------------------------------------------------------------
def test_the_defaults_keep_todays_digest_and_a_range_is_stored() -> None:
    assert CFG.digest() == DEFAULT_DIGEST
    assert not any(f'"{name}"' in CFG.canonical_json() for name in NEW_FIELDS)
    assert all(("trial", name) in LEGACY_VALUES for name in NEW_FIELDS)
    walker_cfg, _ = load_controller(controller_path("walker"))
    assert walker_cfg.digest() == json.loads(controller_path("walker").read_text())["config_digest"]
    back = RunConfig.from_stored(CFG.canonical_json())
    assert back == CFG and back.trial.friction_min is None and back.trial.latency_s_max == 0.0
    drawn = apply_overrides(CFG, EVERYTHING)
    assert '"friction_min":0.4' in drawn.canonical_json() and drawn.digest() != DEFAULT_DIGEST
    assert RunConfig.from_stored(drawn.canonical_json()) == drawn


@pytest.mark.parametrize(("overrides", "says"), [
    (["trial.friction_min=0.9", "trial.friction_max=0.5"], "friction_max=0.5 must be at least friction_min=0.9"),
    (["trial.friction_min=0.5"], "friction_min and friction_max are set together"),
    (["trial.friction_min=-0.1", "trial.friction_max=1"], "trial.friction_min: Input should be greater than 0"),
    (["trial.friction_min=0.5", "trial.friction_max=11"], "trial.friction_max: Input should be less than"),
    (["trial.latency_s_min=-0.01"], "trial.latency_s_min: Input should be greater than or equal to 0"),
    (["trial.latency_s_min=0.05", "trial.latency_s_max=0.01"], "latency_s_max=0.01 must be at least"),
    (["trial.payload_kg_min=5", "trial.payload_kg_max=-5"], "payload_kg_max=-5.0 must be at least"),
    (["trial.payload_kg_min=-30"], "trial.payload_kg_min: Input should be greater than or equal to -10"),
    ([*FLOORS, "world.foot_friction=0"], "through world.foot_friction, which is 0"),
])
def test_bad_values_are_one_clear_config_error(overrides: list[str], says: str) -> None:
    with pytest.raises(ConfigError, match="invalid config") as err:
        load_config(None, overrides)
    assert says in str(err.value) and "\n" not in str(err.value)


# -- the draws ----------------------------------------------------------------------------------
def test_conditions_are_drawn_from_the_seed_and_shared_under_common_random_numbers() -> None:
    cfg = apply_overrides(CFG, EVERYTHING)
    conds = [trial_condition(cfg, s) for s in range(40)]
    assert all(0.4 <= c.friction <= 2.0 for c in conds if c.friction is not None)
    assert all(-5.0 <= c.payload_kg <= 5.0 and 5 <= c.latency_steps <= 25 for c in conds)
    assert len({c.friction for c in conds}) == 40 and len({c.latency_steps for c in conds}) > 10
    assert trial_condition(cfg, 7) == trial_condition(cfg, 7) and trial_condition(cfg, 7, 1) != trial_condition(cfg, 7)
    # The older draws are the ones of the default config: the new ones come after them.
    for s in range(10):
        old, new = trial_condition(CFG, s), trial_condition(cfg, s)
        assert (old.push_impulse_n_s, old.push_direction_rad, old.width_offset_m) == \
            (new.push_impulse_n_s, new.push_direction_rad, new.width_offset_m)
        assert (old.friction, old.payload_kg, old.latency_steps) == (None, 0.0, 0)
        # Each draw is its own: setting one range does not move another's values.
        assert trial_condition(apply_overrides(CFG, FLOORS), s).friction == new.friction
    # Two residents of a deme in a generation meet the same floors.
    a, b = (trial_seeds(cfg.seed, 3, 2, ind, common_random_numbers=True) for ind in (10, 11))
    assert a == b and [trial_condition(cfg, s) for s in a] == [trial_condition(cfg, s) for s in b]
    c = trial_seeds(cfg.seed, 3, 2, 11, common_random_numbers=False)
    assert [trial_condition(cfg, s).friction for s in c] != [trial_condition(cfg, s).friction for s in a]


# -- the world ----------------------------------------------------------------------------------
def test_the_drawn_friction_and_payload_are_in_pybullets_bodies_across_rebuilds_and_restores(tmp_path) -> None:
    with World(CFG.world, CFG.pneumatics) as world:
        c = world.client
        assert c.getDynamicsInfo(world.plane, -1)[1] == CFG.world.ground_friction
        torso_kg, torso_inertia = c.getDynamicsInfo(world.robot, -1)[0], c.getDynamicsInfo(world.robot, -1)[2]
        world.set_trial_physics(0.5, 5.0)
        for _ in range(2):
            assert c.getDynamicsInfo(world.plane, -1)[1] == pytest.approx(0.5 / CFG.world.foot_friction, rel=1e-12)
            assert c.getDynamicsInfo(world.robot, FOOT_LINK_INDICES[0])[1] == CFG.world.foot_friction
            mass, _, inertia = c.getDynamicsInfo(world.robot, -1)[:3]
            assert mass == pytest.approx(torso_kg + 5.0)
            assert np.allclose(inertia, np.array(torso_inertia) * (torso_kg + 5.0) / torso_kg)
            world.rebuild()
        _stand(world, 0.6)
        world.save_snapshot(tmp_path / "s.bullet")
        world.set_trial_physics(1.2, -3.0)
        world.restore_snapshot(tmp_path / "s.bullet")  # a restore keeps what was set, not the file's
        assert c.getDynamicsInfo(world.plane, -1)[1] == pytest.approx(1.2 / CFG.world.foot_friction)
        assert c.getDynamicsInfo(world.robot, -1)[0] == pytest.approx(torso_kg - 3.0)
        # Back to the defaults: the bodies as loaded, and the masses the score reads never changed.
        world.set_trial_physics()
        assert c.getDynamicsInfo(world.plane, -1)[1] == CFG.world.ground_friction
        assert c.getDynamicsInfo(world.robot, -1)[0] == torso_kg
        assert world.total_mass_kg == pytest.approx(45.0, abs=0.5)


def test_latency_delays_a_command_by_its_physics_steps_also_across_a_snapshot(tmp_path) -> None:
    with World(CFG.world, CFG.pneumatics) as world:
        world.set_trial_physics(latency_steps=7)  # 14 ms at 500 Hz
        _stand(world, 0.5)
        old = _nominal(world)
        new = joints_to_actuators(Q0) + 0.05
        world.set_command(new)
        world.step(6)
        assert np.array_equal(_nominal(world), old), "reached the valves early"
        world.step_control()  # 5 steps: due at the 7th, within them
        assert np.allclose(_nominal(world), new)
        world.set_command(new + 0.05)
        world.step(3)
        world.save_snapshot(tmp_path / "s.bullet")
        world.step(10)
        after = _nominal(world)
        world.rebuild()
        world.restore_snapshot(tmp_path / "s.bullet")
        assert np.allclose(_nominal(world), new), "the command on its way was applied at the restore"
        world.step(3)
        assert np.allclose(_nominal(world), new)
        world.step(1)
        assert np.allclose(_nominal(world), new + 0.05) and np.allclose(after, new + 0.05)


# -- trials -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def walker():
    cfg, genome = load_controller(controller_path("walker"))
    return cfg, genome


def test_a_trial_at_the_defaults_is_todays_bit_for_bit(walker) -> None:
    cfg, genome = walker
    with TrialRunner(cfg) as runner:
        result = runner.run_trial(genome, runner.tests[6], 11)
        # Pinned from the code before the trial fields (commit 2b95c40): the walker on deme 6.
        assert (result.time_survived_s, result.total) == (2.2, 20.8143341344274)
        assert runner.native_whole_walks == 1, "the defaults keep the compiled walk"
        assert runner.world.client.getDynamicsInfo(runner.world.plane, -1)[1] == cfg.world.ground_friction


def test_drawn_conditions_change_the_trial_and_cached_equals_uncached(walker) -> None:
    cfg0, genome = walker
    cfg = apply_overrides(cfg0, EVERYTHING)
    seeds = (11, 12)
    with TrialRunner(cfg) as runner:
        test = runner.tests[2]
        cached = [runner.run_trial(genome, test, s) for s in seeds]
        cond = runner.prewalk(seeds[-1]).cond
        assert runner.world.client.getDynamicsInfo(runner.world.plane, -1)[1] == \
            pytest.approx(cond.friction / cfg.world.foot_friction)
        uncached = [runner.run_trial(genome, test, s, use_cache=False) for s in reversed(seeds)][::-1]
    assert cached == uncached
    with TrialRunner(cfg0) as runner:
        plain = [runner.run_trial(genome, runner.tests[2], s) for s in seeds]
    assert [t.total for t in plain] != [t.total for t in cached]


# -- the foot slip ------------------------------------------------------------------------------
def test_the_slip_is_how_far_a_loaded_foot_slides_not_how_it_rolls() -> None:
    slips, moved = {}, {}
    for mu in (None, 0.02):
        with World(CFG.world, CFG.pneumatics) as world:
            world.set_trial_physics(mu)
            _stand(world)
            meter = FootSlipMeter(world)
            x0 = [np.array(pb.getLinkState(world.robot, f, physicsClientId=world._cid)[0]) for f in FOOT_LINK_INDICES]
            world.push(np.array([60.0, 0.0, 0.0]), 0.3)
            for i in range(40):
                world.step_control()
                meter(i * CFG.world.control_dt_s, world.measure(), None)  # type: ignore[arg-type]
            x1 = [np.array(pb.getLinkState(world.robot, f, physicsClientId=world._cid)[0]) for f in FOOT_LINK_INDICES]
            slip = meter.finish()
            assert [s.foot for s in slip.stances] == [0, 1], "each foot one stance phase, the whole time"
            slips[mu] = [s.slip_m for s in slip.stances]
            moved[mu] = [float(np.hypot(*(b - a)[:2])) for a, b in zip(x0, x1, strict=True)]
    assert max(slips[None]) < 1e-3  # the push leans the robot; its feet hold
    for slid, went in zip(slips[0.02], moved[0.02], strict=True):
        assert went > 5e-3 and 0.9 * went <= slid <= 1.5 * went  # the path, a little longer than the net move


def test_measuring_the_slip_changes_no_trial(walker) -> None:
    cfg, genome = walker
    with TrialRunner(cfg) as runner:
        test = runner.tests[18]
        plain = runner.run_trial(genome, test, 12)
        measured, slip = measure_trial(runner, genome, test, 12)
    assert measured == plain
    assert len(slip.stances) >= 7 and all(s.slip_m >= 0.0 for s in slip.stances)
    assert slip.max_stance_m <= slip.total_m < 1.0
    assert {s.foot for s in slip.stances} == {0, 1}


# -- the commands -------------------------------------------------------------------------------
def test_evaluate_and_ladder_check_take_the_fields_by_set_and_show_the_slip(capsys) -> None:
    from demewalk.master.cli import main

    floor = ["--set", "trial.friction_min=0.5", "--set", "trial.friction_max=0.5"]
    assert main(["evaluate", "--genome", "walker", "--deme", "0", "--seed", "11", *floor, "--json"]) == 0
    out, err = capsys.readouterr()
    cfg = apply_overrides(CFG, ["trial.friction_min=0.5", "trial.friction_max=0.5"])
    assert f"-> {cfg.digest()[:12]}" in err and "slip m" in out
    shown = json.loads(out.splitlines()[-1])
    assert shown["foot_slip"][0]["stances"] >= 2 and shown["trials"][0]["seed"] == 11
    assert main(["ladder-check", "--genome", "walker", "--demes", "0", "--conditions", "5", *floor, "--json"]) == 0
    out, _ = capsys.readouterr()
    (row,) = json.loads(out.splitlines()[-1])
    assert f"config {cfg.digest()[:12]}" in out
    assert 0.0 < row["stance_slip_median_m"] <= row["stance_slip_max_m"] < 0.5
    assert row["stance_slip_m"] <= row["stance_slip_max_m"]
    assert row["walk_slip_m"] > 0.0


@pytest.mark.parametrize("command", ["evaluate", "ladder-check", "animate", "filmstrip"])
def test_every_walk_command_refuses_a_bad_trial_field_in_one_line(command: str, capsys) -> None:
    from demewalk.master.cli import build_parser, main

    # replay needs a display before anything else; it parses --set as the others do.
    replay = build_parser().parse_args(["replay", "--controller", "walker", "--set", "trial.friction_min=0.4"])
    assert replay.overrides == ["trial.friction_min=0.4"]

    source = ["--genome", "walker"] if command in ("evaluate", "ladder-check") else ["--controller", "walker"]
    deme = ["--deme", "0"] if command != "ladder-check" else []
    bad = ["--set", "trial.latency_s_min=0.05", "--set", "trial.latency_s_max=0.01"]
    assert main([command, *source, *deme, *bad]) == 2
    err = capsys.readouterr().err.strip()
    assert "latency_s_max=0.01 must be at least latency_s_min=0.05" in err and len(err.splitlines()) == 1
