"""`demewalk run` end to end with real physics: same config and seed, same run, however evaluated."""

import io

import pytest

from master.run_cmd import run_local
from master.store import Store
from tests.cluster_helpers import cheap_config, history

GENERATIONS = 3


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    db = tmp_path_factory.mktemp("ref") / "ref.db"
    out = run_local(db, cheap_config(), name="main", generations=GENERATIONS, processes=1, single_process=True,
                    out=io.StringIO())
    assert out.generation == GENERATIONS and not out.stopped
    return history(db)


@pytest.mark.parametrize("processes", [1, 2])
def test_worker_processes_do_not_change_the_run(tmp_path, reference, processes):
    db = tmp_path / "run.db"
    log = io.StringIO()
    run_local(db, cheap_config(), name="main", generations=GENERATIONS, processes=processes, single_process=False,
              out=log)
    got = history(db)
    assert got["evaluations"] == reference["evaluations"]
    assert got == reference
    assert len(got["evaluations"]) == 30 * GENERATIONS
    assert "gen     2" in log.getvalue(), "progress is printed per generation"


def test_resume_continues_to_the_same_run(tmp_path, reference):
    db = tmp_path / "resume.db"
    run_local(db, cheap_config(), name="main", generations=1, processes=1, single_process=True, out=io.StringIO())
    # Resuming without a config uses the stored one.
    run_local(db, None, name="main", generations=GENERATIONS, processes=1, single_process=True, out=io.StringIO())
    assert history(db) == reference


def test_a_changed_config_is_refused_unless_asked_for(tmp_path):
    from common.config import ConfigError, apply_overrides

    db = tmp_path / "c.db"
    cfg = cheap_config()
    run_local(db, cfg, name="main", generations=1, processes=1, single_process=True, out=io.StringIO())
    other = apply_overrides(cfg, ["score.yaw_weight=0.5"])
    with pytest.raises(ConfigError, match="allow-config-change"):
        run_local(db, other, name="main", generations=2, processes=1, single_process=True, out=io.StringIO())
    run_local(db, other, name="main", generations=2, processes=1, single_process=True, allow_change=True,
              out=io.StringIO())
    with Store(db, create=False) as s:
        run = s.run_by_name("main")
        assert run.generation == 2
        assert len(s.config_changes(run.id)) == 1
