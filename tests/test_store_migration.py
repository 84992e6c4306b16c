"""Opening a schema-version-1 store: the genomes move to their own table, nothing stored is lost.

The version-1 file is written here with the DDL that version's code created (taken from a real
version-1 run file), so the test does not depend on old code.
"""

from __future__ import annotations

import dataclasses
import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from demewalk.common.config import RunConfig
from demewalk.master.store import (
    SCHEMA_VERSION,
    EvaluationRecord,
    IndividualRecord,
    Store,
    StoreError,
    TrialRecord,
    migrations,
)
from tests.test_store import CFG, founders, one_generation

V1_DDL = """
CREATE TABLE demewalk_meta ("key" VARCHAR(64) NOT NULL, value TEXT NOT NULL, PRIMARY KEY ("key"));
CREATE TABLE runs (
    id INTEGER NOT NULL, name VARCHAR(200) NOT NULL, config_json TEXT NOT NULL, config_digest VARCHAR(64) NOT NULL,
    root_seed INTEGER NOT NULL, created_at FLOAT NOT NULL, schema_version INTEGER NOT NULL,
    generation INTEGER NOT NULL, next_individual_id INTEGER NOT NULL, PRIMARY KEY (id), UNIQUE (name));
CREATE TABLE config_changes (
    id INTEGER NOT NULL, run_id INTEGER NOT NULL, generation INTEGER NOT NULL, changed_at FLOAT NOT NULL,
    old_digest VARCHAR(64) NOT NULL, new_digest VARCHAR(64) NOT NULL, config_json TEXT NOT NULL, note TEXT NOT NULL,
    PRIMARY KEY (id), FOREIGN KEY(run_id) REFERENCES runs (id));
CREATE INDEX ix_config_changes_run_id ON config_changes (run_id);
CREATE TABLE generations (
    run_id INTEGER NOT NULL, generation INTEGER NOT NULL, n_individuals INTEGER NOT NULL, created_at FLOAT NOT NULL,
    completed_at FLOAT, PRIMARY KEY (run_id, generation), FOREIGN KEY(run_id) REFERENCES runs (id));
CREATE TABLE individuals (
    run_id INTEGER NOT NULL, id INTEGER NOT NULL, birth_generation INTEGER NOT NULL, deme INTEGER NOT NULL,
    position FLOAT NOT NULL, parent_a INTEGER, parent_b INTEGER, genome BLOB,
    PRIMARY KEY (run_id, id), FOREIGN KEY(run_id) REFERENCES runs (id));
CREATE INDEX ix_individuals_run_generation ON individuals (run_id, birth_generation);
CREATE TABLE evaluations (
    run_id INTEGER NOT NULL, individual_id INTEGER NOT NULL, deme INTEGER NOT NULL, generation INTEGER NOT NULL,
    job_id VARCHAR(200) NOT NULL, score FLOAT, trials JSON NOT NULL, worker VARCHAR(200) NOT NULL,
    wall_time_s FLOAT NOT NULL, created_at FLOAT NOT NULL,
    PRIMARY KEY (run_id, individual_id, deme), FOREIGN KEY(run_id) REFERENCES runs (id));
CREATE INDEX ix_evaluations_run_generation ON evaluations (run_id, generation);
CREATE TABLE deme_stats (
    run_id INTEGER NOT NULL, generation INTEGER NOT NULL, deme INTEGER NOT NULL, occupancy INTEGER NOT NULL,
    n_eligible INTEGER NOT NULL, n_offspring INTEGER NOT NULL, mean FLOAT, max FLOAT, min FLOAT, threshold FLOAT,
    best_individual INTEGER, PRIMARY KEY (run_id, generation, deme), FOREIGN KEY(run_id) REFERENCES runs (id));
CREATE TABLE migrations (
    id INTEGER NOT NULL, run_id INTEGER NOT NULL, generation INTEGER NOT NULL, individual_id INTEGER NOT NULL,
    from_deme INTEGER NOT NULL, to_deme INTEGER NOT NULL, from_position FLOAT NOT NULL, to_position FLOAT NOT NULL,
    PRIMARY KEY (id), FOREIGN KEY(run_id) REFERENCES runs (id));
CREATE INDEX ix_migrations_run_generation ON migrations (run_id, generation);
CREATE TABLE invasions (
    run_id INTEGER NOT NULL, deme INTEGER NOT NULL, generation INTEGER NOT NULL, evaluations_so_far INTEGER NOT NULL,
    individual_id INTEGER NOT NULL, score FLOAT NOT NULL, PRIMARY KEY (run_id, deme),
    FOREIGN KEY(run_id) REFERENCES runs (id));
"""

N_WEIGHTS = 2452
GEN0, GEN1 = range(0, 8), range(8, 16)  # generation 0 (scored, pruned but for the best) and 1 (current)


def _genome(i: int) -> bytes:
    return np.random.default_rng(i).normal(0.0, 0.3, N_WEIGHTS).astype("<f4").tobytes()


def _trials(i: int) -> list[dict[str, object]]:
    return [{"seed": 1000 * i + k, "condition": k % 2, "time_survived_s": 0.5 + k / 10, "test_length_s": 1.0,
             "fell": k % 2 == 0, "diverged": False, "terms": {"time": 0.5, "pitch": -0.1 * k}, "total": 0.1 * i}
            for k in range(5)]


def expected_individuals() -> list[IndividualRecord]:
    """What the version-1 file holds: generation 0 kept only individual 3's genome."""
    out = []
    for i in (*GEN0, *GEN1):
        g = 0 if i in GEN0 else 1
        parents = None if g == 0 else (i - 8, (i - 7) % 8)
        genome = _genome(i) if g == 1 or i == 3 else None
        out.append(IndividualRecord(1, i, g, i % 3, i % 3 + 0.25, parents, genome))
    return out


def expected_evaluations() -> list[EvaluationRecord]:
    """Generation 0's best (individual 3, deme 0), and some of generation 1, one of them failed."""
    out = []
    for i in (3, 8, 9, 10):
        g = 0 if i == 3 else 1
        trials = tuple(TrialRecord(**t) for t in _trials(i))  # type: ignore[arg-type]
        out.append(EvaluationRecord(1, i, i % 3, g, f"r:{g}:{i}", None if i == 10 else 0.1 * i, trials, "w1",
                                    0.25, 1700000000.0 + i))
    return out


def write_v1(path: Path) -> None:
    """A small version-1 store: one run at generation 1, in WAL mode as the store leaves it."""
    con = sqlite3.connect(path)
    con.execute("PRAGMA journal_mode = WAL")
    con.executescript(V1_DDL)
    with con:
        con.execute("INSERT INTO demewalk_meta VALUES ('schema_version', '1')")
        con.execute("INSERT INTO runs VALUES (1, 'r', ?, ?, ?, 1700000000.0, 1, 1, 16)",
                    (CFG.canonical_json(), CFG.digest(), CFG.seed))
        con.execute("INSERT INTO generations VALUES (1, 0, 8, 1700000000.0, 1700000001.0)")
        con.execute("INSERT INTO generations VALUES (1, 1, 8, 1700000001.0, NULL)")
        for r in expected_individuals():
            pa, pb = r.parents if r.parents else (None, None)
            con.execute("INSERT INTO individuals VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                        (r.run_id, r.id, r.birth_generation, r.deme, r.position, pa, pb, r.genome))
        for e in expected_evaluations():
            con.execute("INSERT INTO evaluations VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                        (e.run_id, e.individual_id, e.deme, e.generation, e.job_id, e.score,
                         json.dumps(_trials(e.individual_id)), e.worker, e.wall_time_s, e.created_at))
        con.execute("INSERT INTO deme_stats VALUES (1, 0, 0, 8, 8, 8, 0.2, 0.3, 0.0, NULL, 3)")
        con.execute("INSERT INTO migrations VALUES (1, 1, 0, 9, 0, 1, 0.9, 1.1)")
        con.execute("INSERT INTO invasions VALUES (1, 1, 0, 8, 9, 0.9)")
    con.close()


def schema_of(path: Path) -> tuple[str, list[str], list[str]]:
    """The file's schema version, its tables and the individuals table's columns (read with plain sqlite3)."""
    con = sqlite3.connect(path)
    try:
        version = con.execute("SELECT value FROM demewalk_meta WHERE key = 'schema_version'").fetchone()[0]
        tables = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name")]
        columns = [r[1] for r in con.execute("PRAGMA table_info(individuals)")]
        return version, tables, columns
    finally:
        con.close()


def assert_same_records(path: Path) -> None:
    """The store reads back exactly what the version-1 file held."""
    with Store(path, create=False) as store:
        assert store.run(1).generation == 1 and store.run(1).next_individual_id == 16
        assert store.run(1).config() == CFG
        assert [*store.population(1, 0), *store.population(1, 1)] == expected_individuals()
        assert store.individual(1, 3) == expected_individuals()[3]
        assert store.individual(1, 4).genome is None
        assert list(store.evaluations(1)) == expected_evaluations()
        assert store.count_evaluations(1) == 8 + 3  # generation 0 by its size, then what generation 1 has
        for deme, best_id in ((0, 9), (2, 8)):  # deme 0: 9 (generation 1) is later than 3 (generation 0)
            found = store.best(1, deme)
            assert found is not None
            assert found == (expected_individuals()[best_id], expected_evaluations()[(3, 8, 9, 10).index(best_id)])
        assert store.best(1, 1) is None  # its only evaluation failed
        assert [(s.generation, s.deme, s.best_individual) for s in store.deme_stats(1)] == [(0, 0, 3)]
        assert [(m.individual_id, m.to_deme) for m in store.migrations(1)] == [(9, 1)]
        assert [(i.deme, i.individual_id) for i in store.invasions(1)] == [(1, 9)]


def test_a_version_1_file_is_upgraded_with_everything_kept(tmp_path: Path) -> None:
    p = tmp_path / "v1.sqlite"
    write_v1(p)
    assert schema_of(p) == ("1", _v1_tables(), _v1_individual_columns())
    assert_same_records(p)
    version, tables, columns = schema_of(p)
    assert version == str(SCHEMA_VERSION) == "3"
    assert "genomes" in tables and "genome" not in columns
    con = sqlite3.connect(p)
    try:  # only the stored genomes moved: individual 3 of generation 0, all 8 of generation 1
        assert con.execute("SELECT count(*) FROM genomes").fetchone()[0] == 1 + 8
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        assert con.execute("PRAGMA foreign_key_check").fetchall() == []
    finally:
        con.close()
    assert_same_records(p)  # and opening it again changes nothing


def test_an_upgraded_file_takes_new_runs_and_generations(tmp_path: Path) -> None:
    p = tmp_path / "v1.sqlite"
    write_v1(p)
    with Store(p) as store:
        rid = store.create_run("new", CFG, founders())
        adv = one_generation(store, rid, founders())
        kept = {r.id for r in store.population(rid, 0) if r.genome is not None}
        assert kept == {st.best_id for st in adv.stats}
        assert all(r.genome is not None for r in store.population(rid, 1))
    assert_same_records(p)  # the old run is untouched


def test_a_failed_upgrade_leaves_the_version_1_file_as_it_was(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    p = tmp_path / "v1.sqlite"
    write_v1(p)
    before = _dump(p)
    upgrade = migrations.UPGRADES[1]

    def upgrade_then_fail(con: sqlite3.Connection) -> None:
        upgrade(con)  # every step done, none committed
        raise OSError("disk full")

    monkeypatch.setitem(migrations.UPGRADES, 1, upgrade_then_fail)
    with pytest.raises(OSError, match="disk full"):
        Store(p, create=False)
    assert schema_of(p) == ("1", _v1_tables(), _v1_individual_columns())
    assert _dump(p) == before
    monkeypatch.undo()
    assert_same_records(p)  # the real upgrade still goes through
    assert schema_of(p)[0] == "3"


def test_a_version_1_file_another_process_has_open_is_not_upgraded(tmp_path: Path) -> None:
    p = tmp_path / "v1.sqlite"
    write_v1(p)
    holder = subprocess.Popen(  # as a run of the previous demewalk would: a WAL connection left open
        [sys.executable, "-c", "import sqlite3, sys\n"
         "con = sqlite3.connect(sys.argv[1]); con.execute('SELECT count(*) FROM runs').fetchone()\n"
         "print('open', flush=True); sys.stdin.read()", str(p)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "open"
        with pytest.raises(StoreError, match=f"process {holder.pid} has it open"):
            Store(p, create=False)
        assert schema_of(p)[0] == "1"
    finally:
        holder.communicate("", timeout=30)
    assert_same_records(p)


def _v1_tables() -> list[str]:
    return sorted(["demewalk_meta", "runs", "config_changes", "generations", "individuals", "evaluations",
                   "deme_stats", "migrations", "invasions"])


def _v1_individual_columns() -> list[str]:
    return ["run_id", "id", "birth_generation", "deme", "position", "parent_a", "parent_b", "genome"]


def _dump(path: Path) -> dict[str, list[tuple[object, ...]]]:
    con = sqlite3.connect(path)
    try:
        tables = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name")]
        return {t: sorted(con.execute(f"SELECT * FROM {t}").fetchall(), key=repr) for t in tables}
    finally:
        con.close()


# -- version 2: config changes recorded only the old config's digest ---------------------------------

def as_schema_2(path: Path) -> None:
    """Turn a store of this code into what schema 2 held: the same tables without config_changes.old_config_json."""
    con = sqlite3.connect(path)
    with con:
        con.execute("ALTER TABLE config_changes DROP COLUMN old_config_json")
        con.execute("UPDATE demewalk_meta SET value = '2' WHERE key = 'schema_version'")
        con.execute("UPDATE runs SET schema_version = 2")
    con.close()


def _changes_columns(path: Path) -> list[str]:
    con = sqlite3.connect(path)
    try:
        return [r[1] for r in con.execute("PRAGMA table_info(config_changes)")]
    finally:
        con.close()


def test_a_version_2_file_gets_the_old_configs_it_can_know(tmp_path: Path) -> None:
    # Three changes of one run (CFG -> b -> c, then c -> CFG at the next generation) and one of
    # another: a change's old config is the previous change's new one, a run's first is lost.
    b, c = (RunConfig.model_validate({**CFG.model_dump(mode="json"),
                                      "score": {**CFG.score.model_dump(mode="json"), "time_weight_per_s": w}})
            for w in (2.0, 3.0))
    p = tmp_path / "v2.sqlite"
    with Store(p) as store:
        rid, other = store.create_run("r", CFG, founders()), store.create_run("o", CFG, founders())
        store.change_config(rid, b)
        store.change_config(other, c)
        store.change_config(rid, c)
        one_generation(store, rid, founders())
        store.change_config(rid, CFG)
        before = {r: store.config_changes(r) for r in (rid, other)}
    as_schema_2(p)
    assert "old_config_json" not in _changes_columns(p)
    with Store(p, create=False) as store:
        got = {r: store.config_changes(r) for r in (rid, other)}
        assert [x.old_config_json for x in got[rid]] == [None, b.canonical_json(), c.canonical_json()]
        assert [x.old_config_json for x in got[other]] == [None]
        assert got == {r: tuple(dataclasses.replace(x, old_config_json=None) if k == 0 else x
                                for k, x in enumerate(before[r])) for r in before}
    assert schema_of(p)[0] == str(SCHEMA_VERSION) == "3" and "old_config_json" in _changes_columns(p)


def test_a_version_1_file_is_upgraded_through_version_2(tmp_path: Path) -> None:
    p = tmp_path / "v1.sqlite"
    write_v1(p)
    con = sqlite3.connect(p)
    with con:
        con.execute("INSERT INTO config_changes VALUES (1, 1, 1, 1700000000.5, 'a', ?, ?, '')",
                    (CFG.digest(), CFG.canonical_json()))
    con.close()
    assert_same_records(p)
    with Store(p, create=False) as store:
        (change,) = store.config_changes(1)
        assert (change.old_digest, change.config(), change.old_config_json) == ("a", CFG, None)
    assert "old_config_json" in _changes_columns(p) and schema_of(p)[0] == "3"
