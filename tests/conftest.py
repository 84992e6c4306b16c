"""What every test file may share: a master's Zenoh session, fake worker processes, and cheap real
runs, each computed once per session.

A single-process run of the cheap config (tests/cluster_helpers.cheap_config) costs seconds of
real physics per generation, and several files compare against the same one. `cheap_run` hands
out the finished file; a test reads it (tables, history) or copies it before changing it.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh
from fake_eval import WorkerProcs

from demewalk.common.zconf import free_port, loopback_endpoint, loopback_master_config
from tests.cluster_helpers import cheap_config


@pytest.fixture
def master() -> Iterator[tuple[zenoh.Session, str, int]]:
    """A master's session listening on a free loopback port: (session, its endpoint, the port)."""
    port = free_port()
    with zenoh.open(loopback_master_config(port)) as s:
        yield s, loopback_endpoint(port), port


@pytest.fixture
def procs() -> Iterator[WorkerProcs]:
    """Worker processes started by the test, every one stopped at its end."""
    with WorkerProcs() as wp:
        yield wp


@pytest.fixture(scope="session")
def cheap_run(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Path]:
    """get(retention="all", generations=2): the SQLite file of run "main", the cheap config with
    that genome retention run single-process to that generation; made at the first call."""
    made: dict[tuple[str, int], Path] = {}

    def get(retention: str = "all", generations: int = 2) -> Path:
        from demewalk.master.run_cmd import run_local

        key = (retention, generations)
        if key not in made:
            db = tmp_path_factory.mktemp("cheap-run") / f"{retention}-{generations}.db"
            out = run_local(db, cheap_config(retention), name="main", generations=generations, processes=1,
                            single_process=True, out=io.StringIO())
            assert out.generation == generations and not out.stopped
            made[key] = db
        return made[key]

    return get
