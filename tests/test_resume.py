"""Resuming through the real `demewalk` command: which run a file resumes, and what --set and --config do to it.

--set alone is laid on the resumed run's stored config (never on the defaults); --config FILE is a
whole config. Without --run a file's only run is resumed, a file of several is refused with their
names, and a file without runs starts "main".
"""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

import pytest

from demewalk.common.config import ConfigError, RunConfig, apply_overrides, changed_fields
from demewalk.common.genome import GenomeLayout
from demewalk.master.engine import start_run
from demewalk.master.run_cmd import open_or_start, run_local
from demewalk.master.store import Store
from tests.cluster_helpers import cheap_config

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = Path(sys.executable).parent / "demewalk"
ENTRY = [str(SCRIPT)] if SCRIPT.is_file() else [sys.executable, "-m", "demewalk.master.cli"]
SET = "evolution.threshold_fraction=0.7"


def _demewalk(cwd: Path, *argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*ENTRY, *argv], cwd=cwd, capture_output=True, text=True, timeout=300,
                          env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT), "HOME": str(cwd)})


def _control() -> RunConfig:
    """A stored single-deme run's config, apart from the defaults in more than the one field --set changes."""
    return apply_overrides(cheap_config(), ["evolution.single_deme=true", "evolution.threshold_fraction=0.8"])


def _store_runs(db: Path, *names: str, cfg: RunConfig | None = None) -> None:
    """A file holding new runs of these names (generation 0, deme populated, nothing evaluated)."""
    cfg = cfg or _control()
    with Store(db) as store:
        for name in names:
            start_run(store, cfg, GenomeLayout.from_config(cfg.trajectory, cfg.network), name)


def _runs(db: Path) -> list[tuple[str, int, str, int]]:
    """(name, generation, config digest, config changes) of every run in db."""
    with Store(db, create=False) as s:
        return [(r.name, r.generation, r.config_digest, len(s.config_changes(r.id))) for r in s.runs()]


def _stored_config(db: Path, name: str) -> RunConfig:
    with Store(db, create=False) as s:
        return s.run_by_name(name).config()


def test_set_on_a_resume_changes_only_its_field_of_the_stored_config(tmp_path):
    db = tmp_path / "control.db"
    _store_runs(db, "control-r6")
    before = _stored_config(db, "control-r6")
    res = _demewalk(tmp_path, "run", "--db", str(db), "--run", "control-r6", "--set", SET, "--allow-config-change",
                    "--generations", "0", "--single-process")
    assert res.returncode == 0, res.stderr[-2000:]
    after = _stored_config(db, "control-r6")
    assert after.evolution.single_deme is True
    assert changed_fields(before, after) == [("evolution.threshold_fraction", 0.8, 0.7)]
    assert after == apply_overrides(before, [SET])
    assert [(n, c) for n, _, _, c in _runs(db)] == [("control-r6", 1)], "the change is recorded, once"
    said = [ln for ln in res.stdout.splitlines() if "config changed" in ln]
    assert said == ["run 'control-r6': config changed from generation 0 on (recorded): "
                    "evolution.threshold_fraction: 0.8 -> 0.7"], res.stdout


def test_a_set_refused_on_a_resume_names_the_field_and_changes_nothing(tmp_path):
    db = tmp_path / "control.db"
    _store_runs(db, "control-r6")
    before = _runs(db)
    res = _demewalk(tmp_path, "run", "--db", str(db), "--run", "control-r6", "--set", SET,
                    "--generations", "0", "--single-process")
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2 and len(lines) == 1 and lines[0].startswith("demewalk"), res.stderr[-2000:]
    assert "evolution.threshold_fraction: 0.8 -> 0.7" in lines[0] and "--allow-config-change" in lines[0]
    assert "single_deme" not in lines[0], "only the field that --set changes differs"
    assert _runs(db) == before


def test_a_set_that_leaves_the_stored_value_resumes_without_a_change(tmp_path):
    db = tmp_path / "control.db"
    _store_runs(db, "control-r6")
    before = _runs(db)
    res = _demewalk(tmp_path, "run", "--db", str(db), "--set", "evolution.single_deme=true",
                    "--generations", "0", "--single-process")
    assert res.returncode == 0, res.stderr[-2000:]
    assert _runs(db) == before


def test_a_config_file_is_the_whole_config_and_set_is_laid_on_it(tmp_path):
    """--config replaces the stored config: fields it leaves at their defaults are changed too."""
    db = tmp_path / "control.db"
    _store_runs(db, "control-r6")
    whole = apply_overrides(cheap_config(), [SET])  # the stored config but multi-deme, threshold 0.7
    with Store(db) as store, pytest.raises(ConfigError) as refused:
        open_or_start(store, whole, "control-r6", allow_change=False)
    assert "evolution.single_deme: true -> false" in str(refused.value)
    assert "evolution.threshold_fraction: 0.8 -> 0.7" in str(refused.value)
    with Store(db) as store:
        _, cfg = open_or_start(store, cheap_config(), "control-r6", allow_change=True, overrides=[SET],
                               out=io.StringIO())
    assert cfg == whole


def test_a_file_of_one_run_is_resumed_without_run(tmp_path):
    db = tmp_path / "one.db"
    # The control run at a tenth of the physics (10 individuals, one trial each): which run is
    # resumed, and that it goes on, do not depend on its size.
    small = apply_overrides(_control(), ["evolution.max_alive=10", "evolution.deme_size=10", "trial.n_trials=1"])
    run_local(db, small, name="control-r6", generations=1, processes=1, single_process=True, out=io.StringIO())
    (name, generation, digest, changes), = _runs(db)
    assert (name, generation) == ("control-r6", 1)
    with Store(db, create=False) as s:
        evaluated = s.count_evaluations(s.run_by_name(name).id)
    res = _demewalk(tmp_path, "run", "--db", str(db), "--generations", "2", "--single-process")
    assert res.returncode == 0, res.stderr[-2000:]
    assert f"no --run given: resuming 'control-r6', the only run in {str(db)!r}" in res.stdout.splitlines()
    assert _runs(db) == [("control-r6", 2, digest, changes)], "the same run went on; no run 'main' beside it"
    with Store(db, create=False) as s:
        assert s.count_evaluations(s.run_by_name(name).id) > evaluated


@pytest.mark.parametrize("command", [("run", "--single-process"), ("master",)])
def test_a_file_of_several_runs_without_run_is_refused_and_left_alone(tmp_path, command):
    db = tmp_path / "two.db"
    _store_runs(db, "control-r6", "full-r6")
    before = _runs(db)
    res = _demewalk(tmp_path, command[0], "--db", str(db), "--generations", "1", *command[1:])
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2 and len(lines) == 1 and lines[0].startswith("demewalk"), res.stderr[-2000:]
    assert "holds 2 runs ('control-r6', 'full-r6')" in lines[0] and "--run NAME" in lines[0]
    assert _runs(db) == before


def test_a_file_without_runs_starts_main(tmp_path):
    db = tmp_path / "empty.db"
    Store(db).close()
    res = _demewalk(tmp_path, "run", "--db", str(db), "--generations", "0", "--single-process",
                    "--set", "trial.n_trials=2")
    assert res.returncode == 0, res.stderr[-2000:]
    ((name, generation, digest, _),) = _runs(db)
    assert (name, generation) == ("main", 0) and "no --run given" not in res.stdout
    assert digest == apply_overrides(RunConfig(), ["trial.n_trials=2"]).digest(), "--set on the defaults"
