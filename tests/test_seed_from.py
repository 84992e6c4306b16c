"""--seed-from: a new run grows from another run's exported best, in the deme it came from."""

import io

import numpy as np

from master.export import export_controller, open_store, pick_best, pick_run, read_controller
from master.run_cmd import run_local
from master.store import Store
from tests.cluster_helpers import cheap_config


def test_a_run_seeded_from_an_export_starts_from_that_genome(tmp_path):
    src = tmp_path / "src.db"
    run_local(src, cheap_config(), name="main", generations=2, processes=1, single_process=True, out=io.StringIO())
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
    run_local(dst, None, name="main", generations=1, processes=1, single_process=True, seed_from=[path],
              out=io.StringIO())
    with Store(dst, create=False) as s:
        run = s.run_by_name("main")
        assert run.generation == 1
        assert [f.id for f in s.population(run.id, 0)] == [f.id for f in founders]
