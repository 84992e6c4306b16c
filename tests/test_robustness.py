"""The robustness measurements (master/robustness.py): the conditions of a point, the file, the plots."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from demewalk.common.config import RunConfig, apply_overrides
from demewalk.common.deme_tests import ladder
from demewalk.master.robustness import FORMAT, Point, _load_doc, main, merge, on_floor, plain_task, with_walk


def _point(kind: str, mu: float, steps: int, survived: float) -> Point:
    return Point(kind=kind, mu=mu, n_middle_steps=steps, distance_m=0.3 * (steps + 1), test_length_s=5.8,
                 survived_whole=survived, mean_time_s=5.0, stance_slip_m=0.02, stance_slip_max_m=0.2,
                 n_conditions=20, wall_s=1.0, cpu_s=1.0)


def test_a_point_is_the_plain_task_changed_in_the_one_way_it_names():
    robust = apply_overrides(RunConfig(), ["trial.friction_min=0.3", "trial.friction_max=2.0",
                                           "trial.payload_kg_max=5", "trial.latency_s_max=0.05"])
    plain = plain_task(robust)
    assert not (plain.trial.draws_floor or plain.trial.draws_payload or plain.trial.draws_latency)
    assert plain.digest() == RunConfig().digest()  # the paper's task, whatever the genome was evolved on
    floor = on_floor(robust, 1.6)
    assert floor.world.ground_friction * floor.world.foot_friction == pytest.approx(1.6)
    assert not floor.trial.draws_floor and floor.trajectory == RunConfig().trajectory
    walk = with_walk(robust, 31)
    assert walk.trajectory.n_middle_steps == 31 and walk.evolution.n_demes == len(ladder(walk)) == 103
    assert walk.trajectory.forward_distance_m == pytest.approx(9.6)
    # The last test is the whole walk and all its balance: 20.2 s of walk and 4 x 0.6 s.
    assert ladder(walk)[-1].end_s == pytest.approx(22.6) and ladder(walk)[-1].after == "balance"
    assert on_floor(robust, 0.81).digest() == RunConfig().digest()
    # A grown run's walker is measured on the paper's three steps for floors, and any length for walks.
    grown = apply_overrides(robust, ["evolution.grow_to_middle_steps=31", "trajectory.n_middle_steps=31",
                                     "evolution.n_demes=103"])
    assert on_floor(grown, 0.81).digest() == RunConfig().digest()
    assert with_walk(grown, 51).trajectory.n_middle_steps == 51


def test_points_merge_by_kind_value_and_conditions(tmp_path):
    cfg = RunConfig()
    doc: dict = {"format": FORMAT, "seed": 555, "genomes": {}}
    merge(doc, "walker", cfg, _point("floor", 0.81, 3, 0.9))
    merge(doc, "walker", cfg, _point("walk", 0.81, 5, 0.4))
    merge(doc, "walker", cfg, _point("floor", 0.81, 3, 0.95))  # measured again: replaces the first
    merge(doc, "zero", cfg, _point("floor", 0.81, 3, 0.0))
    pts = doc["genomes"]["walker"]["points"]
    assert [(p["kind"], p["survived_whole"]) for p in pts] == [("floor", 0.95), ("walk", 0.4)]
    assert doc["genomes"]["zero"]["config_digest"] == cfg.digest()
    out = tmp_path / "r.json"
    out.write_text(json.dumps(doc))
    assert _load_doc(out, 555)["genomes"].keys() == {"walker", "zero"}
    with pytest.raises(ValueError, match="seed 555, not 7"):
        _load_doc(out, 7)  # other conditions never mix into one file


def test_the_plots_are_drawn_from_the_file(tmp_path):
    cfg = RunConfig()
    doc: dict = {"format": FORMAT, "seed": 555, "genomes": {}}
    for mu, s in ((0.4, 0.05), (0.81, 0.9), (2.0, 0.1)):
        merge(doc, "walker", cfg, _point("floor", mu, 3, s))
        merge(doc, "zero", cfg, _point("floor", mu, 3, 0.0))
    for n, s in ((3, 0.9), (5, 0.4), (31, 0.0)):
        merge(doc, "walker", cfg, _point("walk", 0.81, n, s))
    path = tmp_path / "r.json"
    path.write_text(json.dumps(doc))
    assert main(["plot", str(path), "--out-dir", str(tmp_path / "img")]) == 0
    for name in ("robustness-friction.png", "robustness-steps.png"):
        png = (tmp_path / "img" / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and 5_000 < len(png) < 200_000


def test_bad_input_is_one_line(tmp_path: Path, capsys) -> None:
    """demewalk robustness: a file that is not a measurement, or too few conditions, is one line and code 2."""
    other = tmp_path / "other.json"
    other.write_text('{"format": "something else"}')
    for argv, fragment in ((["plot", str(tmp_path / "missing.json")], "cannot read"),
                           (["plot", str(other)], "is not a"),
                           (["measure", "--genome", "zero", "--mu", "0.81", "--conditions", "2"],
                            "at least trial.n_trials")):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and fragment in err and "Traceback" not in err, err
