"""Controller files: a round trip gives the stored genome and the stored score; bad files are refused."""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path

import numpy as np
import pytest

from demewalk.common.config import ConfigError
from demewalk.common.messages import EvalJob
from demewalk.common.networks import TOPOLOGY_NAMES
from demewalk.master.export import (
    FORMAT,
    VERSION,
    BalancerMismatchWarning,
    ControllerFileError,
    VizError,
    demes_with_best,
    export_controller,
    load_controller,
    pick_best,
    pick_run,
    read_controller,
)
from demewalk.worker.trial import TrialRunner
from tests import viz_fixtures as vf
from tests.viz_fixtures import assert_clean_failure, run_cli

tiny_db, tiny_store, empty_db = vf.tiny_db, vf.tiny_store, vf.empty_db


@pytest.fixture(scope="module")
def best(tiny_store):
    run = pick_run(tiny_store, None)
    return pick_best(tiny_store, run, demes_with_best(tiny_store, run)[-1])


@pytest.fixture(scope="module")
def exported(best, tmp_path_factory) -> Path:
    return export_controller(best, tmp_path_factory.mktemp("export") / "controller.json")


def _doc(path: Path) -> dict:
    return json.loads(path.read_text())


def _write(tmp_path: Path, doc: dict) -> Path:
    p = tmp_path / "edited.json"
    p.write_text(json.dumps(doc))
    return p


def test_round_trip_reproduces_the_stored_score(best, exported):
    cfg, genome = load_controller(exported)
    assert cfg.digest() == best.config.digest() == best.run.config_digest
    assert genome.dtype == np.float32 and genome.tobytes() == best.individual.genome
    seeds = tuple(t.seed for t in best.evaluation.trials)
    with TrialRunner(cfg) as runner:
        job = EvalJob(run_id="export-test", job_id="export-test:1", generation=0, deme=best.evaluation.deme,
                      genome=runner.layout.to_bytes(genome), trial_seeds=seeds, config_digest=cfg.digest())
        result = runner.evaluate(job)
    assert result.score == best.evaluation.score  # exactly: the evaluation is deterministic
    assert [t.total for t in result.trials] == [t.total for t in best.evaluation.trials]


def test_the_file_documents_the_controller(best, exported):
    doc = _doc(exported)
    assert (doc["format"], doc["version"]) == (FORMAT, VERSION)
    assert doc["config_digest"] == best.config.digest()
    assert doc["config"] == best.config.model_dump(mode="json")
    assert len(doc["networks"]) == 22
    assert [n["chromosome"] for n in doc["networks"]] == list(range(22))
    assert {n["topology"] for n in doc["networks"]} <= set(TOPOLOGY_NAMES)
    assert all(len(n["weights"]) == n["n_weights"] for n in doc["networks"])
    assert sum(n["n_weights"] for n in doc["networks"]) == doc["genome"]["n_weights"]
    assert len(doc["schedule"]["slices"]) == 34
    assert doc["balancer"]["topology"] == "balance"
    p = doc["provenance"]
    e = best.evaluation
    assert (p["run"], p["generation"], p["deme"], p["score"]) == (best.run.name, e.generation, e.deme, e.score)
    assert p["individual_id"] == best.individual.id
    assert p["trial_seeds"] == [t.seed for t in e.trials]


def _edited(tmp_path: Path, exported: Path, edit) -> Path:
    doc = _doc(exported)
    edit(doc)
    return _write(tmp_path, doc)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.update(format="something.else"), "is not a demewalk.controller file"),
    (lambda d: d.update(version=2), "version 2"),
    (lambda d: d["networks"].pop(), "21 networks, expected 22"),
    (lambda d: d["networks"][3]["weights"].pop(), "network 3 should be chromosome 3"),
    (lambda d: d["networks"][5].update(topology="walk_left"), "network 5 should be chromosome 5"),
    (lambda d: d["networks"][0]["weights"].__setitem__(0, 0.125 + d["networks"][0]["weights"][0]), "checksum"),
    (lambda d: d["networks"][0]["weights"].__setitem__(0, "x"), "not all numbers"),
    (lambda d: d["schedule"]["slices"].pop(), "schedule"),
    (lambda d: d["config"]["evolution"].update(deme_size=11), "digest"),
    (lambda d: d["config"]["trial"].update(n_trials=0), "n_trials"),
    (lambda d: d.pop("genome"), "lacks the field 'genome'"),
])
def test_bad_files_are_refused_with_a_reason(tmp_path: Path, exported: Path, edit, message: str):
    with pytest.raises(ControllerFileError, match=re.escape(message)) as err:
        load_controller(_edited(tmp_path, exported, edit))
    assert isinstance(err.value, ConfigError) and isinstance(err.value, VizError)


def test_unreadable_files_are_refused(tmp_path: Path):
    with pytest.raises(ControllerFileError, match="does not exist"):
        read_controller(tmp_path / "nothing.json")
    junk = tmp_path / "junk.json"
    junk.write_bytes(b"\x00\xff not json")
    with pytest.raises(ControllerFileError, match="not JSON"):
        read_controller(junk)
    junk.write_text("[1, 2]")
    with pytest.raises(ControllerFileError, match=re.escape("is not a demewalk.controller file")):
        read_controller(junk)


def test_another_balancer_is_warned_about(tmp_path: Path, exported: Path):
    def bump(d: dict) -> None:
        d["balancer"]["weights"][0] += 1.0

    with pytest.warns(BalancerMismatchWarning):
        load_controller(_edited(tmp_path, exported, bump))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_controller(exported)


def test_pick_best_at_a_generation(tiny_store):
    run = pick_run(tiny_store, None)
    for s in tiny_store.deme_stats(run.id):
        b = pick_best(tiny_store, run, s.deme, s.generation)
        assert (b.evaluation.generation, b.evaluation.deme) == (s.generation, s.deme)
        assert b.evaluation.score == pytest.approx(s.max)
    with pytest.raises(VizError, match=re.escape("outside the ladder 0..18")):
        pick_best(tiny_store, run, 19)
    with pytest.raises(VizError, match="no stored best in generation 7; generations with a best of deme 0: 0-2"):
        pick_best(tiny_store, run, 0, 7)


def test_cli_export(tiny_db, tmp_path: Path):
    out = tmp_path / "c.json"
    res = run_cli("export", tiny_db, "--deme", 0, "--out", out)
    assert res.code == 0, res.err
    assert read_controller(out).provenance["deme"] == 0
    assert_clean_failure(run_cli("export", tiny_db, "--deme", 18, "--out", out), "deme 18 has no stored best")
    assert_clean_failure(run_cli("export", tiny_db, "--deme", 0, "--run", "other", "--out", out),
                         "no run named 'other'")


def test_cli_export_of_a_run_without_results(empty_db: Path, tmp_path: Path):
    assert_clean_failure(run_cli("export", empty_db, "--deme", 0, "--out", tmp_path / "c.json"),
                         "deme 0 has no stored best; no deme has one yet")
