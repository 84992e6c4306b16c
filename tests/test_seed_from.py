"""--seed-from: a new run grows from another run's exported best, in the deme it came from."""

import io

import numpy as np

from demewalk.master.export import export_controller, open_store, pick_best, pick_run, read_controller
from demewalk.master.run_cmd import run_local
from demewalk.master.store import Store
from tests.cluster_helpers import cheap_config


def test_a_run_seeded_from_an_export_starts_from_that_genome(tmp_path, cheap_run):
    src = cheap_run("all", 2)
    with open_store(src) as store:
        best = pick_best(store, pick_run(store, "main"), 0)
    path = export_controller(best, tmp_path / "best.json")
    exported = read_controller(path).genome
    assert np.abs(exported).max() > 0

    dst = tmp_path / "dst.db"
    run_local(dst, cheap_config(), name="main", generations=0, processes=1, single_process=True,
              seed_from=[path], out=io.StringIO())
    with Store(dst, create=False) as s:
        run = s.run_by_name("main")
        founders = s.population(run.id, 0)
    assert len(founders) == cheap_config().evolution.deme_size
    genomes = [np.frombuffer(f.genome, dtype="<f4") for f in founders]
    np.testing.assert_array_equal(genomes[0], exported)
    assert sum(np.array_equal(g, exported) for g in genomes) < len(genomes), "the other founders are mutants"
    assert {f.deme for f in founders} == {0}

    # The same command again resumes the run (the seeds are not used twice).
    # (deme 0 is the home deme: a seed from a higher deme founds that deme, which then is not
    # reported as invaded later; see test_a_seeded_deme_is_founded_not_invaded.)
    run_local(dst, None, name="main", generations=1, processes=1, single_process=True, seed_from=[path],
              out=io.StringIO())
    with Store(dst, create=False) as s:
        run = s.run_by_name("main")
        assert run.generation == 1
        assert [f.id for f in s.population(run.id, 0)] == [f.id for f in founders]


def test_a_seeded_deme_is_founded_not_invaded(tmp_path):
    from demewalk.common.genome import GenomeLayout
    from demewalk.master.engine import Engine, start_run
    from demewalk.master.store import Store as _Store
    from tests.test_engine import fake_result

    cfg = cheap_config()
    cfg = cfg.model_copy(update={"evolution": cfg.evolution.model_copy(update={"max_alive": 60})})
    layout = GenomeLayout.from_config(cfg.trajectory, cfg.network)
    genome = np.full(layout.n_weights, 0.05, dtype=np.float32)
    with _Store(tmp_path / "f.db") as s:
        run_id = start_run(s, cfg, layout, "main", seeds=[(genome, 2)])
        assert {r.deme for r in s.population(run_id, 0)} == {2}
        Engine(s, run_id, cfg, layout, lambda jobs: (fake_result(j) for j in jobs)).run(3)
        assert 2 not in {i.deme for i in s.invasions(run_id)}


def test_the_command_line_seeds_a_run_from_the_shipped_walker(tmp_path):
    from demewalk.common.resources import WALKER_FILE
    from tests.test_resume import _demewalk

    walker = read_controller(WALKER_FILE)
    db = tmp_path / "w.db"
    res = _demewalk(tmp_path, "run", "--db", str(db), "--seed-from", "walker", "--generations", "0", "--single-process")
    assert res.returncode == 0, res.stderr
    with Store(db, create=False) as s:
        run = s.run_by_name("main")
        founders = s.population(run.id, 0)
    seeded = [f for f in founders if np.array_equal(np.frombuffer(f.genome, dtype="<f4"), walker.genome)]
    assert seeded, "the walker's genome is among the founders"
    assert len(seeded) < len(founders), "the other founders are its mutants"
    assert {f.deme for f in founders} == {walker.provenance["deme"]} == {18}


def test_walker_robust_is_one_line_while_not_shipped_and_the_file_once_it_is(tmp_path, monkeypatch):
    import shutil

    import pytest

    from demewalk.common import resources
    from demewalk.common.resources import WALKER_FILE
    from demewalk.master.export import ControllerFileError, controller_path
    from tests.test_resume import _demewalk

    missing = tmp_path / "walker-robust.json"
    monkeypatch.setitem(resources.CONTROLLER_NAMES, "walker-robust", missing)
    with pytest.raises(ControllerFileError, match="'walker-robust' is not shipped yet"):
        controller_path("walker-robust")
    # Once shipped, the name is its file (here a copy of the walker stands in for it).
    shutil.copy(WALKER_FILE, missing)
    assert controller_path("walker-robust") == missing
    robust = read_controller(controller_path("walker-robust"))
    assert robust.genome.tobytes() == read_controller(WALKER_FILE).genome.tobytes()

    if not resources.WALKER_ROBUST_FILE.is_file():
        # The command line, with the real (not yet shipped) file: one line, exit code 2, no database made.
        db = tmp_path / "r.db"
        res = _demewalk(tmp_path, "run", "--db", str(db), "--seed-from", "walker-robust", "--generations", "0",
                        "--single-process")
        assert res.returncode == 2, res.stderr
        assert res.stderr.strip().count("\n") == 0 and "walker-robust" in res.stderr
        assert not db.exists()
