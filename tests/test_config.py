import json

import pytest

from demewalk.common.config import ConfigError, RunConfig, apply_overrides, load_config


def test_defaults_validate_and_digest_is_stable():
    a, b = RunConfig(), RunConfig()
    assert a.digest() == b.digest()
    assert len(a.digest()) == 64


def test_digest_changes_with_any_field():
    base = RunConfig()
    other = apply_overrides(base, ["world.physics_hz=1000"])
    assert other.world.physics_hz == 1000
    assert other.digest() != base.digest()


def test_unknown_override_key_is_named():
    with pytest.raises(ConfigError, match=r"world\.nonsense"):
        apply_overrides(RunConfig(), ["world.nonsense=3"])


def test_override_without_equals_is_refused():
    with pytest.raises(ConfigError, match="key=value"):
        apply_overrides(RunConfig(), ["world.physics_hz"])


def test_control_step_must_be_whole_multiple_of_physics_step():
    with pytest.raises(ConfigError, match="control_dt_s"):
        apply_overrides(RunConfig(), ["world.control_dt_s=0.003"])


def test_thousand_hz_physics_is_accepted():
    cfg = apply_overrides(RunConfig(), ["world.physics_hz=1000"])
    assert cfg.world.steps_per_control == 10


def test_missing_urdf_is_refused_with_field_named():
    with pytest.raises(ConfigError, match="urdf_path"):
        apply_overrides(RunConfig(), ["world.urdf_path=/no/such/robot.urdf"])


def test_unknown_key_in_file_is_refused(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"world": {"physics_hz": 500, "bogus": 1}}))
    with pytest.raises(ConfigError, match=r"world\.bogus"):
        load_config(p)


def test_file_round_trip(tmp_path):
    cfg = apply_overrides(RunConfig(), ["seed=7", "world.solver_iterations=20"])
    p = tmp_path / "c.json"
    p.write_text(cfg.canonical_json())
    again = load_config(p)
    assert again == cfg and again.digest() == cfg.digest()


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_config(bad)


def test_deme_count_must_match_the_ladder():
    with pytest.raises(ConfigError, match="n_demes"):
        apply_overrides(RunConfig(), ["evolution.n_demes=12"])
    longer = apply_overrides(RunConfig(), ["trajectory.n_middle_steps=5", "evolution.n_demes=25"])
    assert longer.evolution.n_demes == 25
