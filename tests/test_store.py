"""The SQLite store: round trips, transactions, retention, several runs per file, bad files."""

from __future__ import annotations

import dataclasses
import math
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from demewalk.common.config import RunConfig
from demewalk.common.genome import GenomeLayout
from demewalk.common.messages import EvalResult, TrialResult
from demewalk.common.seeding import founders_rng, lifecycle_rng
from demewalk.master.demes import NO_THRESHOLD, Ladder
from demewalk.master.lifecycle import Advance, Population, advance, found
from demewalk.master.store import SCHEMA_VERSION, IndividualRecord, RunRecord, Store, StoreError, genome_bytes
from tests.helpers import small_ladder

ROOT = Path(__file__).resolve().parents[1]

CFG = RunConfig.model_validate({"evolution": {"n_demes": 4, "deme_size": 6, "max_alive": 12}, "trial": small_ladder(4)})
SIZES = (5,) * 22
LAYOUT = GenomeLayout({}, ("walk_right",) * 22, SIZES, tuple(range(0, 110, 5)), 110)
LADDER = Ladder.from_config(CFG.evolution, (NO_THRESHOLD,) * 4)


def result(job_id: str, score: float, run: str = "r") -> EvalResult:
    trials = tuple(
        TrialResult(seed=s, time_survived_s=0.5 + s / 10, test_length_s=1.0, fell=s % 2 == 0, diverged=False,
                    terms={"time": 0.5 + s / 10, "pitch": -0.01 * s}, total=score)
        for s in range(5)
    )
    return EvalResult(run_id=run, job_id=job_id, score=score, trials=trials, worker="w1", wall_time_s=0.25)


def founders() -> Population:
    return found(LADDER, LAYOUT, CFG.evolution, founders_rng(CFG.seed))


def score_all(store: Store, run_id: int, pop: Population) -> dict[int, float]:
    scores = {}
    for i in pop.individuals:
        scores[i.id] = float(np.abs(i.genome).sum()) + i.id * 1e-3
        res = result(f"r:{pop.generation}:{i.id}", scores[i.id])
        assert store.add_evaluation(run_id, i.id, i.deme, pop.generation, res)
    return scores


def one_generation(
    store: Store, run_id: int, pop: Population, retention: str = "population_and_best"
) -> Advance:
    scores = score_all(store, run_id, pop)
    adv = advance(pop, scores, LADDER, LAYOUT, CFG.evolution, lifecycle_rng(CFG.seed, pop.generation))
    store.commit_generation(run_id, adv, retention=retention)
    return adv


def test_a_run_round_trips(tmp_path: Path) -> None:
    pop = founders()
    with Store(tmp_path / "s.sqlite") as store:
        rid = store.create_run("r", CFG, pop)
        run = store.run(rid)
    with Store(tmp_path / "s.sqlite", create=False) as store:  # reopened: everything persisted
        assert store.run(rid) == run
        assert isinstance(run, RunRecord) and dataclasses.is_dataclass(run)
        assert run.name == "r" and run.root_seed == CFG.seed and run.schema_version == SCHEMA_VERSION
        assert run.config_digest == CFG.digest() and run.config() == CFG
        assert run.generation == 0 and run.next_individual_id == len(pop.individuals)
        recs = store.population(rid)
        assert [r.id for r in recs] == [i.id for i in pop.individuals]
        for r, i in zip(recs, pop.individuals, strict=True):
            assert isinstance(r, IndividualRecord)
            assert r.genome == genome_bytes(i.genome)
            assert np.array_equal(LAYOUT.from_bytes(r.genome), i.genome)
            assert (r.deme, r.position, r.parents, r.birth_generation) == (i.deme, i.position, None, 0)
        with pytest.raises(dataclasses.FrozenInstanceError):
            recs[0].deme = 3  # type: ignore[misc]
        assert [g.generation for g in store.generations(rid)] == [0]


def test_evaluations_are_committed_once_with_their_trials(tmp_path: Path) -> None:
    with Store(tmp_path / "s.sqlite") as store:
        rid = store.create_run("r", CFG, founders())
        assert store.add_evaluation(rid, 0, 0, 0, result("r:0:0", 1.25))
        assert not store.add_evaluation(rid, 0, 0, 0, result("r:0:0", 9.0))  # duplicate: ignored
        assert store.add_evaluation(rid, 1, 0, 0, result("r:0:1", math.nan))
        ev = store.evaluations(rid, 0)
        assert [(e.individual_id, e.score) for e in ev] == [(0, 1.25), (1, None)]  # NaN: failed
        t = ev[0].trials
        assert len(t) == 5 and t[3].seed == 3 and t[3].terms == {"time": 0.8, "pitch": -0.03}
        assert t[2].fell and not t[3].fell and ev[0].worker == "w1" and ev[0].wall_time_s == 0.25
        assert store.count_evaluations(rid) == 2


def test_a_generation_commit_writes_stats_events_and_the_next_population(tmp_path: Path) -> None:
    with Store(tmp_path / "s.sqlite") as store:
        rid = store.create_run("r", CFG, founders())
        pop = founders()
        advs = []
        for _ in range(4):
            adv = one_generation(store, rid, pop)
            advs.append(adv)
            pop = adv.population
        run = store.run(rid)
        assert run.generation == 4 and run.next_individual_id == pop.next_id
        stats = store.deme_stats(rid)
        assert [(s.generation, s.deme, s.occupancy, s.n_offspring) for s in stats] == [
            (a.generation, s.deme, s.occupancy, s.n_offspring) for a in advs for s in a.stats
        ]
        assert all(s.threshold is None for s in stats)  # -inf is stored as "no threshold"
        assert len(store.migrations(rid)) == sum(len(a.migrations) for a in advs)
        assert [(i.deme, i.generation) for i in store.invasions(rid)] == [
            (inv.deme, a.generation) for a in advs for inv in a.invasions
        ]
        for inv in store.invasions(rid):  # evaluations so far: every generation up to the invasion
            so_far = sum(len(store.population(rid, g)) for g in range(inv.generation + 1))
            assert inv.evaluations_so_far == so_far
        gens = store.generations(rid)
        assert [g.generation for g in gens] == [0, 1, 2, 3, 4]
        assert all(g.completed_at is not None for g in gens[:4]) and gens[4].completed_at is None
        recs = store.population(rid)
        assert [r.id for r in recs] == [i.id for i in pop.individuals]
        assert all(r.parents is not None and r.birth_generation == 4 for r in recs)


def test_a_stale_or_repeated_generation_commit_is_refused(tmp_path: Path) -> None:
    with Store(tmp_path / "s.sqlite") as store:
        rid = store.create_run("r", CFG, founders())
        adv = one_generation(store, rid, founders())
        with pytest.raises(StoreError, match="refusing"):
            store.commit_generation(rid, adv)


def test_a_failed_generation_commit_writes_nothing(tmp_path: Path) -> None:
    with Store(tmp_path / "s.sqlite") as store:
        pop = founders()
        rid = store.create_run("r", CFG, pop)
        scores = score_all(store, rid, pop)
        adv = advance(pop, scores, LADDER, LAYOUT, CFG.evolution, lifecycle_rng(CFG.seed, 0))
        clash = dataclasses.replace(adv.population.individuals[-1], id=0)  # id 0 already exists
        people = (*adv.population.individuals[:-1], clash)
        bad = dataclasses.replace(adv, population=dataclasses.replace(adv.population, individuals=people))
        with pytest.raises(StoreError):
            store.commit_generation(rid, bad)
        assert store.run(rid).generation == 0
        assert store.deme_stats(rid) == () and store.migrations(rid) == () and store.invasions(rid) == ()
        assert all(r.genome is not None for r in store.population(rid, 0))
        store.commit_generation(rid, adv)  # the good one still goes in
        assert store.run(rid).generation == 1


@pytest.mark.parametrize("retention", ["population_and_best", "all"])
def test_genome_retention(tmp_path: Path, retention: str) -> None:
    with Store(tmp_path / "s.sqlite") as store:
        pop = founders()
        rid = store.create_run("r", CFG, pop)
        advs = []
        for _ in range(3):
            advs.append(one_generation(store, rid, pop, retention))
            pop = advs[-1].population
        for adv in advs:
            kept = {r.id for r in store.population(rid, adv.generation) if r.genome is not None}
            best = {s.best_id for s in adv.stats}
            if retention == "all":
                assert len(kept) == len(store.population(rid, adv.generation))
            else:
                assert kept == best
        assert all(r.genome is not None for r in store.population(rid))  # the current population
        evaluated = sum(len(store.population(rid, g)) for g in range(3))
        assert store.count_evaluations(rid) == evaluated  # counted by generation sizes, whatever is kept
        if retention == "all":
            assert len(store.evaluations(rid)) == evaluated
        else:  # only each generation's best per deme keeps its evaluation
            kept_evals = {(e.generation, e.individual_id) for e in store.evaluations(rid)}
            assert kept_evals == {(a.generation, st.best_id) for a in advs for st in a.stats if st.best_id is not None}
        assert len(store.deme_stats(rid)) == sum(len(a.stats) for a in advs)  # always kept
        best_rec = store.best(rid, 0)
        assert best_rec is not None
        ind, ev = best_rec
        assert ind.genome is not None and ev.generation == 2 and ind.deme == 0
        assert ev.score == max(e.score for e in store.evaluations(rid, 2) if e.deme == 0)


def test_two_runs_share_one_file(tmp_path: Path) -> None:
    other = CFG.model_copy(update={"seed": 7})
    with Store(tmp_path / "s.sqlite") as store:
        a = store.create_run("a", CFG, founders())
        b = store.create_run("b", other, found(LADDER, LAYOUT, CFG.evolution, founders_rng(7)))
        one_generation(store, a, founders())
        assert store.run(a).generation == 1 and store.run(b).generation == 0
        assert store.evaluations(b) == () and store.deme_stats(b) == ()
        assert store.population(a, 0)[0].genome != store.population(b, 0)[0].genome
        assert [r.name for r in store.runs()] == ["a", "b"]
        assert store.run_by_name("b").id == b
        with pytest.raises(StoreError, match="already exists"):
            store.create_run("a", CFG, founders())
        with pytest.raises(StoreError, match="no run"):
            store.run(99)


def test_config_changes_are_recorded(tmp_path: Path) -> None:
    new = RunConfig.model_validate(
        {"evolution": {"n_demes": 4, "deme_size": 6, "max_alive": 18}, "trial": small_ladder(4)}
    )
    with Store(tmp_path / "s.sqlite") as store:
        rid = store.create_run("r", CFG, founders())
        store.change_config(rid, new, note="bigger")
        store.change_config(rid, CFG, note="back")
        ch, back = store.config_changes(rid)
        assert (ch.old_digest, ch.new_digest) == (CFG.digest(), new.digest())
        assert (ch.generation, ch.note) == (0, "bigger")
        assert (ch.old_config(), ch.config()) == (CFG, new)  # both configs, not only the old one's digest
        assert (back.old_config(), back.config()) == (new, CFG)
        assert store.run(rid).config() == CFG


def _lose_old_configs(path: Path) -> None:
    """What a store of schema 2 held of its config changes: no old config."""
    con = sqlite3.connect(path)
    with con:
        con.execute("UPDATE config_changes SET old_config_json = NULL")
    con.close()


def test_a_lost_old_config_is_taken_back_only_from_a_config_of_its_digest(tmp_path: Path) -> None:
    new = RunConfig.model_validate(
        {"evolution": {"n_demes": 4, "deme_size": 6, "max_alive": 18}, "trial": small_ladder(4)}
    )
    path = tmp_path / "s.sqlite"
    with Store(path) as store:
        a, b = store.create_run("a", CFG, founders()), store.create_run("b", CFG, founders())
        for rid in (a, b):
            store.change_config(rid, new)
    _lose_old_configs(path)
    with Store(path, create=False) as store:
        assert [c.old_config_json for rid in (a, b) for c in store.config_changes(rid)] == [None, None]
        before = [store.config_changes(rid) for rid in (a, b)]
        with pytest.raises(StoreError, match=f"no config change of run 'a' left config {new.digest()[:12]}.*"
                                             f"the changes left {CFG.digest()[:12]}"):
            store.supply_old_config(new, a)
        assert [store.config_changes(rid) for rid in (a, b)] == before  # refused: nothing written
        (filled,) = store.supply_old_config(CFG, a)
        assert (filled.run_id, filled.old_config()) == (a, CFG)
        assert store.config_changes(b) == before[1]  # another run's change is left alone with --run
        assert [c.run_id for c in store.supply_old_config(CFG)] == [b]  # the whole file: the one still lacking it
        assert store.supply_old_config(CFG) == ()  # nothing left to fill
        assert [c.old_config() for rid in (a, b) for c in store.config_changes(rid)] == [CFG, CFG]
        with pytest.raises(StoreError, match="no run with id 99"):
            store.supply_old_config(CFG, 99)


def test_the_file_is_in_wal_mode(tmp_path: Path) -> None:
    with Store(tmp_path / "s.sqlite") as store:
        store.create_run("r", CFG, founders())
    con = sqlite3.connect(tmp_path / "s.sqlite")
    try:
        assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    finally:
        con.close()


def test_a_newer_schema_is_refused(tmp_path: Path) -> None:
    Store(tmp_path / "s.sqlite").close()
    con = sqlite3.connect(tmp_path / "s.sqlite")
    with con:
        newer = str(SCHEMA_VERSION + 1)
        con.execute("UPDATE demewalk_meta SET value = ? WHERE key = 'schema_version'", (newer,))
    con.close()
    with pytest.raises(StoreError, match="newer"):
        Store(tmp_path / "s.sqlite")


def test_a_file_that_is_not_sqlite_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "notes.sqlite"
    p.write_text("these are my notes, not a database\n" * 20)
    with pytest.raises(StoreError, match="not a SQLite database"):
        Store(p)
    assert p.read_text().startswith("these are my notes")  # and it is left alone


def test_a_corrupt_sqlite_file_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "s.sqlite"
    with Store(p) as store:
        store.create_run("r", CFG, founders())
    data = bytearray(p.read_bytes())
    data[100:] = b"\xff" * (len(data) - 100)  # keep the header, destroy the pages
    p.write_bytes(bytes(data))
    for side in (p.with_name("s.sqlite-wal"), p.with_name("s.sqlite-shm")):
        side.unlink(missing_ok=True)
    with pytest.raises(StoreError) as err, Store(p) as store:
        store.runs()
    assert str(p) in str(err.value)


def test_another_applications_database_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "other.sqlite"
    con = sqlite3.connect(p)
    with con:
        con.execute("CREATE TABLE photos (id INTEGER PRIMARY KEY)")
    con.close()
    with pytest.raises(StoreError, match="not a demewalk store"):
        Store(p)


def test_a_missing_file_is_refused_without_create(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match="does not exist"):
        Store(tmp_path / "nope.sqlite", create=False)
    assert not (tmp_path / "nope.sqlite").exists()


# A full-size genome (2,452 float32, ~9.8 KB) over a few demes of many individuals: most of each
# generation is pruned, so what is kept differs widely from what was ever born.
BIG_SIZES = (111,) * 21 + (121,)
BIG_LAYOUT = GenomeLayout({}, ("walk_right",) * 22, BIG_SIZES, tuple(int(x) for x in np.cumsum((0, *BIG_SIZES[:-1]))),
                          sum(BIG_SIZES))
BIG_CFG = RunConfig.model_validate(
    {"evolution": {"n_demes": 4, "deme_size": 20, "max_alive": 80}, "trial": small_ladder(4)}
)
BIG_LADDER = Ladder.from_config(BIG_CFG.evolution, (NO_THRESHOLD,) * 4)
GENOME_BYTES = 4 * 2452
#: The growth is measured over the second half of this many generations. At 30 (from 15 to 30) every
#: ratio the test bounds is within 2 % of what 60 (from 30 to 60) gave: 20 born per genome kept when
#: pruned, 1.35 (1.33) kept genomes' bytes grown, 662 (650) bytes per individual born.
GROWTH_GENERATIONS = 30


def file_size(path: Path) -> int:
    """The store file's size in bytes once its WAL is checkpointed into it."""
    con = sqlite3.connect(path)
    try:
        assert con.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()[0] == 0  # not blocked
    finally:
        con.close()
    return path.stat().st_size


@pytest.mark.parametrize("retention", ["population_and_best", "all"])
def test_the_file_grows_with_the_genomes_it_keeps(tmp_path: Path, retention: str) -> None:
    path = tmp_path / "s.sqlite"
    pop = found(BIG_LADDER, BIG_LAYOUT, BIG_CFG.evolution, founders_rng(BIG_CFG.seed))
    assert BIG_LAYOUT.n_weights == 2452
    points = {}
    with Store(path) as store:
        rid = store.create_run("r", BIG_CFG, pop)
        for g in range(GROWTH_GENERATIONS):
            scores = score_all(store, rid, pop)
            adv = advance(pop, scores, BIG_LADDER, BIG_LAYOUT, BIG_CFG.evolution, lifecycle_rng(BIG_CFG.seed, g))
            store.commit_generation(rid, adv, retention=retention)
            pop = adv.population
            if g + 1 in (GROWTH_GENERATIONS // 2, GROWTH_GENERATIONS):
                born = pop.next_id
                kept = sum(r.genome is not None for h in range(g + 2) for r in store.population(rid, h))
                points[g + 1] = (file_size(path), born, kept)
    (size_a, born_a, kept_a), (size_b, born_b, kept_b) = points[GROWTH_GENERATIONS // 2], points[GROWTH_GENERATIONS]
    grown, born, kept = size_b - size_a, born_b - born_a, kept_b - kept_a
    if retention == "all":
        assert kept == born
    else:
        assert born > 10 * kept  # the case that matters: most of what is born is pruned
    # Each kept genome costs its bytes plus at most half again (B-tree pages, its evaluation); every
    # individual ever born costs its small row (~100 bytes with its index entry and statistics),
    # not the ~1.6 KB a pruned genome used to leave behind in the individuals table.
    assert kept * GENOME_BYTES <= grown < 1.5 * kept * GENOME_BYTES + 300 * born
    assert size_b < 1.5 * kept_b * GENOME_BYTES + 300 * born_b + 500_000
    if retention == "population_and_best":
        assert grown < 1600 * born  # what the genome-in-the-individuals-row layout left, pruned or not


def test_a_reader_never_creates_the_schema_of_a_file_being_created(tmp_path: Path) -> None:
    db = tmp_path / "new.db"
    db.touch()  # what a reader polling a run's file can meet before the run made its tables
    with pytest.raises(StoreError, match="no tables yet"):
        Store(db, create=False)
    assert sqlite3.connect(db).execute("select count(*) from sqlite_master").fetchone() == (0,)
    with Store(db) as store:  # the creator then makes it as usual
        assert store.runs() == ()


def test_processes_creating_one_new_file_at_once_all_open_it(tmp_path: Path) -> None:
    db = tmp_path / "raced.db"
    code = ("import sys; from demewalk.master.store import Store\n"
            "with Store(sys.argv[1]) as s: print(len(s.runs()))")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(db)], cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(6)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0] * 6, [err[-500:] for _, err in outs]
    assert sqlite3.connect(db).execute("select value from demewalk_meta where key='schema_version'").fetchall() == [
        (str(SCHEMA_VERSION),)]
