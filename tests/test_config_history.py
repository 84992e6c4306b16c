"""A run whose config changed mid-run: every generation is shown and re-evaluated under its own config.

A real tiny run (viz_fixtures' config, real physics) goes two generations under config A and two
more under B, which weighs the time survived twice as much: the same genome scores differently
under the two, so a generation looked at under the wrong config shows. Its store keeps both
configs; a copy made to look like a store of schema 2 (which kept only the old config's digest)
has lost A, and gets it back from a file of A's digest only.
"""

from __future__ import annotations

import dataclasses
import io
import json
import lzma
import sqlite3
from pathlib import Path

import msgpack
import pytest

from demewalk.common.config import RunConfig, apply_overrides
from demewalk.common.messages import EvalJob
from demewalk.common.seeding import held_out_seeds
from demewalk.master.archive import FORMAT_VERSION, describe_archive, restore_archive, write_archive
from demewalk.master.config_history import changed_fields
from demewalk.master.export import (
    Best,
    UnknownConfigError,
    config_at,
    export_controller,
    load_controller,
    pick_best,
    pick_run,
    read_controller,
)
from demewalk.master.progress import run_progress
from demewalk.master.run_cmd import run_local
from demewalk.master.selection import candidates
from demewalk.master.store import Store
from demewalk.master.verify import verify_run
from demewalk.worker.trial import TrialRunner
from tests import viz_fixtures as vf
from tests.test_archive import _forge
from tests.test_engine import dump
from tests.test_store_migration import as_schema_2
from tests.viz_fixtures import assert_clean_failure, run_cli

RUNS = Path(__file__).resolve().parents[1] / "runs"
A = vf.tiny_config()
B = apply_overrides(A, [f"score.time_weight_per_s={2 * A.score.time_weight_per_s}"])
CHANGE, END = 2, 4  # generations 0-1 under A, 2-3 under B
NAME = "changed"
DEME = 2  # a deme with a stored best in generation 1 (under A) and in 2 and 3 (under B)


@pytest.fixture(scope="module")
def changed_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    db = tmp_path_factory.mktemp("changed") / "changed.db"
    run_local(db, A, name=NAME, generations=CHANGE, processes=1, single_process=True, out=io.StringIO())
    run_local(db, B, name=NAME, generations=END, processes=1, single_process=True, allow_change=True,
              out=io.StringIO())
    return db


def _copy(src: Path, dst: Path) -> Path:
    """A whole copy of a store (its WAL too), through SQLite's backup."""
    a, b = sqlite3.connect(src), sqlite3.connect(dst)
    try:
        a.backup(b)
    finally:
        a.close()
        b.close()
    return dst


@pytest.fixture
def lost_db(changed_db: Path, tmp_path: Path) -> Path:
    """The changed run as a store of schema 2 held it: config A known only by its digest."""
    db = _copy(changed_db, tmp_path / "lost.db")
    as_schema_2(db)
    return db


def _config_file(cfg: RunConfig, path: Path) -> Path:
    """A config as `demewalk config` prints it."""
    path.write_text(json.dumps(cfg.model_dump(mode="json"), indent=2, sort_keys=True) + "\n")
    return path


def _rescore(best: Best, cfg: RunConfig) -> float | None:
    """The best's stored evaluation done again here under cfg."""
    seeds = tuple(t.seed for t in best.evaluation.trials)
    assert best.individual.genome is not None
    with TrialRunner(cfg) as runner:
        job = EvalJob(run_id="again", job_id="again:1", generation=best.evaluation.generation,
                      deme=best.evaluation.deme, genome=best.individual.genome, trial_seeds=seeds,
                      config_digest=cfg.digest())
        return runner.evaluate(job).score


def test_the_store_keeps_the_config_a_change_left(changed_db: Path) -> None:
    with Store(changed_db, create=False) as store:
        run = store.run_by_name(NAME)
        (c,) = store.config_changes(run.id)
        assert (c.generation, c.old_digest, c.new_digest) == (CHANGE, A.digest(), B.digest())
        assert (c.old_config(), c.config()) == (A, B)
        assert [config_at(store, run, g) for g in range(END)] == [A] * CHANGE + [B] * (END - CHANGE)
    assert [(f.name, f.old, f.new) for f in changed_fields(A, B)] == [
        ("score.time_weight_per_s", A.score.time_weight_per_s, B.score.time_weight_per_s)]


def test_an_export_from_before_the_change_reproduces_its_score(changed_db: Path, tmp_path: Path) -> None:
    with Store(changed_db, create=False) as store:
        run = store.run_by_name(NAME)
        before, after = pick_best(store, run, DEME, CHANGE - 1), pick_best(store, run, DEME, END - 1)
    assert (before.config, after.config) == (A, B)
    for best in (before, after):
        cfg, genome = load_controller(export_controller(best, tmp_path / f"g{best.evaluation.generation}.json"))
        assert cfg == best.config and genome.tobytes() == best.individual.genome
        assert _rescore(best, cfg) == best.evaluation.score  # exactly: its own config
    assert _rescore(before, B) != before.evaluation.score, "B should change the score, or this test shows nothing"


def _best_generations(db: Path) -> list[int]:
    with Store(db, create=False) as store:
        return sorted(s.generation for s in store.deme_stats(1) if s.deme == DEME and s.best_individual is not None)


def test_select_tries_every_generation_under_its_config(changed_db: Path, tmp_path: Path) -> None:
    assert _best_generations(changed_db) == [1, 2, 3]
    out = tmp_path / "chosen.json"
    res = run_cli("export", changed_db, "--deme", DEME, "--select", 1, "--out", out)
    assert res.code == 0, res.err
    assert "skipped" not in res.err
    assert read_controller(out).provenance["selection"]["generations"] == "1-3"


def test_select_says_which_generations_it_skips_for_a_lost_config(lost_db: Path, tmp_path: Path) -> None:
    out = tmp_path / "chosen.json"
    res = run_cli("export", lost_db, "--deme", DEME, "--select", 1, "--out", out)
    assert res.code == 0, res.err
    (line,) = [ln for ln in res.err.splitlines() if "skipped" in ln]
    assert line.startswith("demewalk export: skipped the bests of 1 generation(s) (1): ")
    assert A.digest()[:12] in line and "config-history" in line and "--supply" in line
    assert read_controller(out).provenance["selection"]["generations"] == "2-3"
    with Store(lost_db, create=False) as store:
        run = pick_run(store, None)
        with pytest.raises(UnknownConfigError, match="config-history"):  # no silent skip unless asked for
            candidates(store, run, DEME)
    # With the bests after the change pruned, every candidate left is under the lost config: its error.
    con = sqlite3.connect(lost_db)
    with con:
        con.execute("DELETE FROM genomes WHERE individual_id IN (SELECT best_individual FROM deme_stats "
                    "WHERE deme = ? AND generation >= ?)", (DEME, CHANGE))
    con.close()
    skipped: list[int] = []
    with Store(lost_db, create=False) as store, pytest.raises(UnknownConfigError, match="--supply"):
        candidates(store, pick_run(store, None), DEME, on_unknown_config=lambda g, err: skipped.append(g))
    assert skipped == [1]


def test_progress_tries_each_generation_under_its_config(changed_db: Path) -> None:
    with Store(changed_db, create=False) as store:
        run = store.run_by_name(NAME)
        points = run_progress(store, run, every=1, n_trials=1, seed=3)
        assert [p.generation for p in points] == list(range(END))
        # The point of a generation before the change is its best tried under A (B scores otherwise).
        p = points[CHANGE - 1]
        genome = store.individual(run.id, p.individual_id).genome
    seeds = held_out_seeds(3, 1)
    totals = []
    for cfg in (A, B):
        with TrialRunner(cfg) as runner:
            totals.append(runner.run_trial(runner.layout.from_bytes(genome), runner.tests[-1], seeds[0]).total)
    assert p.score == pytest.approx(totals[0], abs=1e-6) and totals[0] != pytest.approx(totals[1], abs=1e-3)


def test_verify_reproduces_generations_on_both_sides_of_the_change(changed_db: Path) -> None:
    with Store(changed_db, create=False) as store:
        checks = verify_run(store, store.run_by_name(NAME), every=1)
    assert {c.generation for c in checks} == set(range(END))
    assert all(c.same for c in checks)


def test_commands_on_a_lost_config_say_how_to_supply_it(lost_db: Path, tmp_path: Path) -> None:
    for argv in (("progress", lost_db, "--every", "1", "--trials", "1"), ("verify", lost_db, "--every", "1"),
                 ("export", lost_db, "--deme", DEME, "--generation", 1, "--out", tmp_path / "x.json"),
                 ("filmstrip", lost_db, "--deme", DEME, "--generation", 1, "--out", tmp_path / "x.png")):
        assert_clean_failure(run_cli(*argv), A.digest()[:12], "config-history", "--supply")
    assert not (tmp_path / "x.json").exists()


def test_supply_takes_back_the_lost_config_and_nothing_else(lost_db: Path, changed_db: Path, tmp_path: Path) -> None:
    res = run_cli("config-history", lost_db)
    assert res.code == 0, res.err
    assert f"generation {CHANGE}: {A.digest()[:12]} -> {B.digest()[:12]}" in res.out
    assert "is not in the store" in res.out and "--supply FILE" in res.out
    before = dump(lost_db)
    wrong = _config_file(B, tmp_path / "wrong.json")
    assert_clean_failure(run_cli("config-history", lost_db, "--supply", wrong), "cannot be supplied",
                         B.digest()[:12], f"the changes left {A.digest()[:12]}")
    bad = tmp_path / "bad.json"
    bad.write_text('{"evolution": {"deme_size": -1}}')
    assert_clean_failure(run_cli("config-history", lost_db, "--supply", bad), "deme_size")
    assert_clean_failure(run_cli("config-history", lost_db, "--supply", tmp_path / "none.json"), "none.json")
    assert dump(lost_db) == before  # refused: nothing written

    right = _config_file(A, tmp_path / "right.json")
    res = run_cli("config-history", lost_db, "--run", NAME, "--supply", right)
    assert res.code == 0, res.err
    assert f"its old config {A.digest()[:12]} is now in the store" in res.out
    assert "score.time_weight_per_s: " in res.out
    # The store now holds what one of this code would have kept.
    kept, got = dump(changed_db), dump(lost_db)
    assert got["config_changes"] == kept["config_changes"]
    with Store(lost_db, create=False) as store:
        run = pick_run(store, NAME)
        assert config_at(store, run, 0) == A
    again = run_cli("config-history", lost_db, "--supply", right)
    assert again.code == 0 and "hold it already; nothing was written" in again.out
    assert dump(lost_db)["config_changes"] == kept["config_changes"]


def test_supply_reads_a_controller_exported_before_the_change(lost_db: Path, changed_db: Path,
                                                                tmp_path: Path) -> None:
    with Store(changed_db, create=False) as store:
        exported = export_controller(pick_best(store, store.run_by_name(NAME), 0, 0), tmp_path / "early.json")
    res = run_cli("config-history", lost_db, "--supply", exported)
    assert res.code == 0, res.err
    with Store(lost_db, create=False) as store:
        (c,) = store.config_changes(pick_run(store, NAME).id)
        assert c.old_config() == A


def test_an_archive_keeps_the_old_config(changed_db: Path, tmp_path: Path) -> None:
    with Store(changed_db, create=False) as store:
        write_archive(store, NAME, tmp_path / "c.dwa")
        kept = store.config_changes(store.run_by_name(NAME).id)
    assert describe_archive(tmp_path / "c.dwa").config_digest == B.digest()
    restored = restore_archive(tmp_path / "c.dwa", tmp_path / "moved.db")
    with Store(tmp_path / "moved.db", create=False) as store:
        run = store.run(restored.run_id)
        assert [dataclasses.replace(c, run_id=0) for c in store.config_changes(run.id)] == [
            dataclasses.replace(c, run_id=0) for c in kept]
        assert [config_at(store, run, g) for g in range(END)] == [A] * CHANGE + [B] * (END - CHANGE)


def _as_version_1(p: dict) -> None:
    """An archive as format version 1 wrote it (config changes without their old config), with a
    second change, back to A, as if the run had changed again (the run's own config is B still)."""
    p["format"] = 1
    (c,) = p["config_changes"]
    p["config_changes"].append({**c, "generation": END, "old_digest": B.digest(), "new_digest": A.digest(),
                                "config_json": A.canonical_json()})
    for c in p["config_changes"]:
        del c["old_config_json"]


def test_a_version_1_archive_is_read_and_its_lost_config_can_be_supplied(changed_db: Path, tmp_path: Path) -> None:
    with Store(changed_db, create=False) as store:
        write_archive(store, NAME, tmp_path / "c.dwa")
    assert FORMAT_VERSION == 2
    old = _forge(tmp_path / "c.dwa", tmp_path / "v1.dwa", _as_version_1)
    payload = msgpack.unpackb(lzma.decompress(old.read_bytes()[52:]), raw=False)
    assert payload["format"] == 1 and "old_config_json" not in payload["config_changes"][0]
    restore_archive(old, tmp_path / "v1.db")
    with Store(tmp_path / "v1.db", create=False) as store:
        run = pick_run(store, NAME)
        c, back = store.config_changes(run.id)
        assert (c.old_digest, c.old_config_json, c.config()) == (A.digest(), None, B)
        assert (back.old_config(), back.config()) == (B, A)  # the change before it says what it left
        with pytest.raises(UnknownConfigError):
            config_at(store, run, 0)
        assert [x.generation for x in store.supply_old_config(A)] == [CHANGE]
        assert [config_at(store, run, g) for g in (0, CHANGE, END)] == [A, B, A]


def test_the_committed_ladder_archive_keeps_the_config_before_its_changes(tmp_path: Path) -> None:
    # ladder-r6 went from threshold fraction 0.8 to 0.7 at generation 298 (docs/results.md); its store
    # was given the lost old config by `config-history --supply`, and its archive (format 2) keeps it.
    # From generation 665 its pushes are capped at 13.5 N s, today's default.
    restore_archive(RUNS / "ladder-r6.dwa", tmp_path / "l6.db")
    with Store(tmp_path / "l6.db", create=False) as store:
        run = store.run_by_name("ladder-r6")
        c, cap = store.config_changes(run.id)
        assert (c.generation, c.old_digest[:12]) == (298, "628040b7e259")
        before = apply_overrides(c.config(), ["evolution.threshold_fraction=0.8"])
        assert c.old_config() == before and config_at(store, run, 297) == before
        assert before.digest() == c.old_digest
        assert config_at(store, run, 298) == c.config()
        assert (cap.generation, cap.old_digest[:12], cap.new_digest) == (665, "60d0279cefc3", RunConfig().digest())
        assert cap.old_config() == c.config() == config_at(store, run, 664)
        assert cap.config() == apply_overrides(c.config(), ["trial.push_impulse_max_n_s=13.5"])
        assert config_at(store, run, 665) == cap.config() == run.config() == RunConfig()


def test_the_report_tables_the_change(changed_db: Path, lost_db: Path) -> None:
    from demewalk.master.report import config_change_rows

    field = (f"score.time_weight_per_s: {json.dumps(A.score.time_weight_per_s)} -> "
             f"{json.dumps(B.score.time_weight_per_s)}")
    for db, fields in ((changed_db, field), (lost_db, "unknown (the old config is not in the store)")):
        with Store(db, create=False) as store:
            assert config_change_rows(store, pick_run(store, NAME)) == [
                (CHANGE, A.digest()[:12], B.digest()[:12], fields)]
