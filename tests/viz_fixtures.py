"""Shared fixtures of the visualisation tests: a tiny real run, an empty run, image checks, a CLI runner.

The tiny run is made once per test session (about 5 s: 3 generations of 10-20 cheap evaluations)
and only read afterwards; thresholds of zero and long migration steps let it reach a few demes.
"""

from __future__ import annotations

import io
import sqlite3
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from demewalk.common.cli_args import OneLineParser
from demewalk.common.config import RunConfig, apply_overrides
from demewalk.common.genome import GenomeLayout
from demewalk.master import viz_cli
from demewalk.master.cli_support import run_command
from demewalk.master.engine import start_run
from demewalk.master.run_cmd import run_local
from demewalk.master.store import Store

TINY_OVERRIDES = [
    "evolution.deme_size=10", "evolution.max_alive=20", "trial.n_trials=1",
    "evolution.migration_step_sd=1.0", "evolution.threshold_fraction=0.0",
]
TINY_RUN = "tiny"
TINY_GENERATIONS = 3
CHROMIUM = Path("/usr/bin/chromium")


def need_chromium() -> None:
    """Skip a browser test where Chromium is not installed; fail it in CI, whose run installs it (.ci/run)."""
    from tests.helpers import require

    require(CHROMIUM.exists(), f"{CHROMIUM} (apt-get install -y chromium)")

_made: dict[str, Path] = {}


def tiny_config() -> RunConfig:
    """A cheap config whose run reaches a few demes in three generations."""
    return apply_overrides(RunConfig(), TINY_OVERRIDES)


def tiny_db_path(factory: pytest.TempPathFactory) -> Path:
    """The tiny run's database, made on first use in this session."""
    if "tiny" not in _made:
        db = factory.mktemp("viz") / "tiny.db"
        run_local(db, tiny_config(), name=TINY_RUN, generations=TINY_GENERATIONS, processes=1,
                  single_process=True, out=io.StringIO())
        _made["tiny"] = db
    return _made["tiny"]


@pytest.fixture(scope="module")
def tiny_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_db_path(tmp_path_factory)


@pytest.fixture(scope="module")
def tiny_store(tiny_db: Path):
    with Store(tiny_db, create=False) as store:
        yield store


@pytest.fixture
def empty_db(tmp_path: Path) -> Path:
    """A database whose only run has its founders (generation 0) and nothing evaluated."""
    db = tmp_path / "empty.db"
    cfg = tiny_config()
    with Store(db) as store:
        start_run(store, cfg, GenomeLayout.from_config(cfg.trajectory, cfg.network), "fresh")
    return db


@pytest.fixture
def foreign_db(tmp_path: Path) -> Path:
    """A SQLite file that is not a demewalk store."""
    db = tmp_path / "foreign.db"
    con = sqlite3.connect(db)
    con.execute("create table birds (name text)")
    con.commit()
    con.close()
    return db


@dataclass(frozen=True)
class CliResult:
    code: int
    out: str
    err: str


def run_cli(*argv: Any) -> CliResult:
    """Run a visualisation command through a parser built like demewalk's and its one guard, capturing
    its output."""
    parser = OneLineParser(prog="demewalk")
    viz_cli.register(parser.add_subparsers(dest="command", required=True))
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        try:
            args = parser.parse_args([str(a) for a in argv])
            code = run_command(args)
        except SystemExit as stop:  # a usage error: the parser's one line and exit code
            code = int(stop.code or 0)
    return CliResult(code, out.getvalue(), err.getvalue())


def assert_clean_failure(res: CliResult, *fragments: str) -> None:
    """Exit code 2, one line on stderr holding every fragment, no traceback."""
    assert res.code == 2, res
    lines = [ln for ln in res.err.splitlines() if ln.strip()]
    assert len(lines) == 1, res.err
    assert "Traceback" not in res.err
    for f in fragments:
        assert f in lines[0], (f, lines[0])


def pixel_std(img: np.ndarray) -> float:
    """Standard deviation of all pixel values (0 for a blank image)."""
    return float(np.asarray(img, dtype=np.float64).std())


def changed_mask(a: np.ndarray, b: np.ndarray, tol: int = 12) -> np.ndarray:
    """(h, w) bool: pixels where two RGB images differ by more than tol in some channel."""
    diff = np.abs(np.asarray(a, dtype=np.int16) - np.asarray(b, dtype=np.int16))
    return diff.max(axis=2) > tol
