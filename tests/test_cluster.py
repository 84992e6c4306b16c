"""A real cluster on loopback: router, master and workers as separate demewalk processes, with faults.

One worker is killed (SIGKILL) mid-generation, another hung (SIGSTOP), a third joins; the run must
finish with every stored result equal to an undisturbed single-process run of the same config.
"""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from common import keys
from common.zconf import free_port, make_config
from master.run_cmd import run_local
from master.store import Store, StoreError
from tests.cluster_helpers import cheap_config, history

ROOT = Path(__file__).resolve().parents[1]
GENERATIONS = 2


def _spawn(*args: str, log: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with open(log, "wb") as fh:
        return subprocess.Popen([sys.executable, "-m", "common.cli", *args], cwd=ROOT, env=env, stdout=fh,
                                stderr=subprocess.STDOUT)


def _count(db: Path) -> int:
    try:
        with Store(db, create=False) as s:
            return s.count_evaluations(s.run_by_name("main").id)
    except StoreError:
        return 0


def _wait_for(pred, timeout_s: float, what: str, logs: Path | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            found = sorted(logs.glob("*.log")) if logs else []
            tails = "".join(f"\n== {p.name}\n{p.read_text()[-1500:]}" for p in found)
            raise AssertionError(f"timed out waiting for {what}{tails}")
        time.sleep(0.2)  # polling the database file, not synchronising on elapsed time


def test_cluster_survives_killed_hung_and_joining_workers(tmp_path):
    cfg = cheap_config()
    ref_db = tmp_path / "ref.db"
    run_local(ref_db, cfg, name="main", generations=GENERATIONS, processes=1, single_process=True, out=io.StringIO())
    reference = history(ref_db)

    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(cfg.canonical_json())
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    db = tmp_path / "cluster.db"
    procs: list[subprocess.Popen[bytes]] = []
    try:
        router = _spawn("router", "--listen", ep, log=tmp_path / "router.log")
        procs.append(router)
        master = _spawn("master", "--db", str(db), "--config", str(cfg_file), "--connect", ep, "--generations",
                        str(GENERATIONS), "--lease", "4", log=tmp_path / "master.log")
        procs.append(master)
        w1 = _spawn("worker", "--connect", ep, "--processes", "1", log=tmp_path / "w1.log")
        w2 = _spawn("worker", "--connect", ep, "--processes", "1", log=tmp_path / "w2.log")
        procs += [w1, w2]
        def first_results() -> bool:
            assert master.poll() is None, f"master exited early: {(tmp_path / 'master.log').read_text()[-3000:]}"
            return _count(db) >= 5

        _wait_for(first_results, 240, "the first results", tmp_path)
        w1.send_signal(signal.SIGKILL)  # its job comes back when its liveliness token goes
        w2.send_signal(signal.SIGSTOP)  # its job comes back when the lease runs out
        w3 = _spawn("worker", "--connect", ep, "--processes", "1", log=tmp_path / "w3.log")
        procs.append(w3)
        master.wait(timeout=600)
        assert master.returncode == 0, (tmp_path / "master.log").read_text()[-3000:]
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
    got = history(db)
    assert got["generation"] == GENERATIONS
    assert got["evaluations"] == reference["evaluations"]
    assert got == reference
    workers = set()
    with Store(db, create=False) as s:
        workers = {e.worker for e in s.evaluations(s.run_by_name("main").id)}
    assert len(workers) >= 2, "more than one worker served the run"


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_worker_exits_cleanly_on_signals(tmp_path, sig):
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = _spawn("router", "--listen", ep, log=tmp_path / "router.log")
    try:
        w = _spawn("worker", "--connect", ep, "--processes", "1", log=tmp_path / "w.log")
        _wait_for(lambda: "ready" in (tmp_path / "router.log").read_text(), 60, "the router")
        with zenoh.open(make_config("client", connect=[ep])) as s:
            _wait_for(lambda: len(list(s.liveliness().get(keys.workers_all(), timeout=2.0))) > 0, 60,
                      "the worker's liveliness token")
        w.send_signal(sig)
        rc = w.wait(timeout=30)
        # its handler closes the session and returns 0; the signal's default action would give -sig
        assert rc == 0, (tmp_path / "w.log").read_text()[-2000:]
        with zenoh.open(make_config("client", connect=[ep])) as s:
            assert list(s.liveliness().get(keys.workers_all(), timeout=2.0)) == [], "its token is gone"
        router.terminate()
        assert router.wait(timeout=20) == 0, "the router, too, exits cleanly on SIGTERM"
    finally:
        router.terminate()
        router.wait(timeout=20)
