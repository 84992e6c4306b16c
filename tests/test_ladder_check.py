"""`demewalk ladder-check`: a genome's trials against each deme's threshold, in real PyBullet worlds."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from demewalk.common.config import RunConfig, apply_overrides
from demewalk.common.seeding import held_out_seeds
from demewalk.master.demes import thresholds
from demewalk.master.ladder_check import check_ladder, reach_probability
from demewalk.worker.trial import TrialRunner


def test_reach_probability_on_cases_with_known_answers() -> None:
    assert reach_probability([5.0, 6.0, 7.0], 4.0, 2, seed=0) == 1.0
    assert reach_probability([5.0, 6.0, 7.0], 8.0, 2, seed=0) == 0.0
    assert reach_probability([5.0, 6.0, 7.0], 6.0, 3, seed=0) == 1.0  # all drawn: the mean itself
    assert reach_probability([1.0], None, 1, seed=0) == 1.0
    # Two of {0, 0, 10}: the mean reaches 5 unless both zeros are drawn, i.e. with chance 2/3.
    assert reach_probability([0.0, 0.0, 10.0], 5.0, 2, seed=1) == pytest.approx(2 / 3, abs=0.03)
    with pytest.raises(ValueError, match="cannot draw"):
        reach_probability([1.0, 2.0], 1.0, 3, seed=0)


def test_each_row_summarises_the_trials_it_ran() -> None:
    cfg = apply_overrides(RunConfig(), ["trial.n_trials=2"])
    rows = check_ladder(cfg, demes=[0, 4], n_conditions=3, seed=7)
    assert [r.deme for r in rows] == [0, 4]
    seeds = held_out_seeds(7, 3)
    with TrialRunner(cfg) as runner:
        limits = thresholds(cfg.evolution, [t.end_s for t in runner.tests], cfg.score.time_weight_per_s)
        for r in rows:
            test = runner.tests[r.deme]
            trials = [runner.run_trial(runner.layout.zeros(), test, s) for s in seeds]
            times = np.array([t.time_survived_s for t in trials])
            totals = np.array([t.total for t in trials])
            assert r.test_length_s == test.end_s
            assert r.mean_time_s == pytest.approx(times.mean())
            assert r.survived_whole == pytest.approx(np.mean(times >= test.end_s - 1e-9))
            assert r.mean_total == pytest.approx(totals.mean())
            assert r.error_share == pytest.approx(1 - totals.sum() / (cfg.score.time_weight_per_s * times.sum()))
            assert r.threshold == (None if r.deme == 0 else pytest.approx(limits[r.deme]))
            assert r.p_reach == reach_probability(totals, r.threshold, 2, seed=7)


def test_heavier_error_weights_raise_the_error_share() -> None:
    # Two conditions each (trial.n_trials=1 lets so few be checked): the weights act on every trial.
    light_cfg = apply_overrides(RunConfig(), ["trial.n_trials=1"])
    light = check_ladder(light_cfg, demes=[2], n_conditions=2, seed=0)[0]
    heavy_cfg = apply_overrides(light_cfg, ["score.pitch_weight=0.2", "score.support_weight=0.2"])
    heavy = check_ladder(heavy_cfg, demes=[2], n_conditions=2, seed=0)[0]
    assert heavy.mean_time_s == light.mean_time_s  # the weights judge; they do not change the walk
    assert heavy.error_share > light.error_share and heavy.mean_total < light.mean_total


def test_bad_input_is_refused_with_a_clear_message() -> None:
    with pytest.raises(ValueError, match="outside the ladder"):
        check_ladder(RunConfig(), demes=[19], n_conditions=5)
    with pytest.raises(ValueError, match="--conditions"):
        check_ladder(RunConfig(), demes=[0], n_conditions=2)
    res = subprocess.run([sys.executable, "-m", "demewalk.master.cli", "ladder-check", "--demes", "zero-3"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "deme list" in res.stderr and "Traceback" not in res.stderr


def test_set_applies_to_an_exported_controllers_config(tmp_path, capsys) -> None:
    from demewalk.master.cli import main
    from tests.viz_fixtures import run_cli, tiny_db_path

    class _Factory:  # tiny_db_path wants a TempPathFactory; one directory is all it uses
        def mktemp(self, name: str):
            d = tmp_path / name
            d.mkdir()
            return d

    ctrl = tmp_path / "c.json"
    assert run_cli("export", str(tiny_db_path(_Factory())), "--deme", "0", "--out", str(ctrl)).code == 0
    base = ["ladder-check", "--genome", str(ctrl), "--demes", "0", "--conditions", "1", "--json"]
    assert main([*base, "--set", "trial.n_trials=1"]) == 0
    plain = capsys.readouterr()
    assert main([*base, "--set", "trial.n_trials=1", "--set", "trial.recover_s=2.5"]) == 0
    changed = capsys.readouterr()
    # The override reaches the trials: another config digest, said on stderr, and other trial outcomes.
    assert "trial.recover_s=2.5" in changed.err
    assert plain.out.splitlines()[0] != changed.out.splitlines()[0]  # the header names the digest
    assert plain.out.splitlines()[-1] != changed.out.splitlines()[-1]  # the JSON rows
    assert main([*base, "--set", "network.hidden_walk=4"]) == 2
    assert "genome layout" in capsys.readouterr().err
