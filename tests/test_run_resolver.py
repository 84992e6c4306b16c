"""One run resolver for every command that takes a database: without --run, the file's only run; a
file of several runs is refused with their names and left as it was.

A real SQLite store with two runs, and every command that reads or evolves a run in it, through the
real `demewalk` entry point in this process (fast: no run gets as far as an evaluation). `replay`
is left out: it asks for a display before it opens the database, and picks its run as `animate`
does (walk_cli._stored_best).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from demewalk.common.config import RunConfig
from demewalk.common.genome import GenomeLayout
from demewalk.common.zconf import free_port, loopback_endpoint
from demewalk.master.cli import main
from demewalk.master.engine import start_run
from demewalk.master.store import Store

RUNS = ("alpha", "beta")


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A store holding runs alpha and beta, their founders made and nothing evaluated."""
    db = tmp_path_factory.mktemp("resolver") / "two.db"
    cfg = RunConfig()
    with Store(db) as store:
        for name in RUNS:
            start_run(store, cfg, GenomeLayout.from_config(cfg.trajectory, cfg.network), name)
    return db


def _digest(db: Path) -> str:
    return hashlib.sha256(db.read_bytes()).hexdigest()


def _one_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


#: Every command that takes a database, as (argv after the command and the database, the file it
#: would write, relative to the test's folder, or None).
COMMANDS: list[tuple[str, tuple[str, ...], str | None]] = [
    ("plot", ("--out", "fig.png"), "fig.png"),
    ("filmstrip", ("--deme", "0", "--out", "strip.png"), "strip.png"),
    ("animate", ("--deme", "0", "--out", "walk.gif"), "walk.gif"),
    ("export", ("--deme", "0", "--out", "best.json"), "best.json"),
    ("export", ("--deme", "0", "--select", "3", "--out", "best.json"), "best.json"),
    ("report", ("--out", "report"), "report"),
    ("progress", ("--csv", "points.csv"), "points.csv"),
    ("verify", (), None),
    ("archive", ("--out", "two.dwa"), "two.dwa"),
]


@pytest.mark.parametrize(("command", "rest", "written"), COMMANDS, ids=[" ".join(c[:1] + c[1][:3]) for c in COMMANDS])
def test_a_command_that_reads_a_run_refuses_a_file_of_several_without_run(
    two_runs: Path, tmp_path: Path, command: str, rest: tuple[str, ...], written: str | None,
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.chdir(tmp_path)
    before = _digest(two_runs)
    assert main([command, str(two_runs), *rest]) == 2
    line = _one_line(capsys)
    assert line.startswith(f"demewalk {command}: "), line
    assert all(f"'{name}'" in line for name in RUNS) and "--run" in line, line
    assert written is None or not (tmp_path / written).exists()
    assert _digest(two_runs) == before


@pytest.mark.parametrize("command", ["run", "master"])
def test_a_command_that_evolves_a_run_refuses_a_file_of_several_without_run(
    two_runs: Path, command: str, capsys: pytest.CaptureFixture[str]
) -> None:
    where = ["--single-process"] if command == "run" else ["--listen", loopback_endpoint(free_port())]
    before = _digest(two_runs)
    assert main([command, "--db", str(two_runs), "--generations", "1", *where]) == 2
    line = _one_line(capsys)
    assert line.startswith(f"demewalk {command}: ") and "holds 2 runs ('alpha', 'beta')" in line, line
    assert _digest(two_runs) == before
    with Store(two_runs, create=False) as store:
        assert [(r.name, r.generation) for r in store.runs()] == [("alpha", 0), ("beta", 0)]


def test_run_names_the_one_meant_and_a_name_not_there_is_told_the_names(
    two_runs: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Named, the run is the one read: beta's own state is what the refusal speaks of.
    assert main(["verify", str(two_runs), "--run", "beta"]) == 2
    assert "run 'beta' has no completed generation yet" in _one_line(capsys)
    assert main(["export", str(two_runs), "--run", "gamma", "--deme", "0", "--out", str(tmp_path / "b.json")]) == 2
    line = _one_line(capsys)
    assert "no run named 'gamma'" in line and "runs: alpha, beta" in line, line
    assert not (tmp_path / "b.json").exists()


def test_config_history_without_run_shows_every_run_by_name(two_runs: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # It picks none: it lists each run's config changes under the run's name, so no run is mistaken
    # for another.
    assert main(["config-history", str(two_runs)]) == 0
    out = capsys.readouterr().out
    assert all(f"'{name}'" in out for name in RUNS), out
