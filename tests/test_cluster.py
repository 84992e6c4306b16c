"""A real cluster on loopback: router, master and workers as separate demewalk processes, with faults.

One worker is killed (SIGKILL) mid-generation, another hung (SIGSTOP), a third joins; the run must
finish with every stored result equal to an undisturbed single-process run of the same config. The
master's dispatcher events (tests/netns_helpers.py runs the real command with an observer) show that
each victim held a lease when it was hit and which re-issue path brought its jobs back. A real
`demewalk master` SIGKILLed while workers are live and started again with the same command finishes
the same run.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import pytest
import zenoh

from demewalk.common import keys
from demewalk.common.zconf import free_port, make_config
from demewalk.master.store import Store, StoreError
from tests.cluster_helpers import cheap_config, default_stop_signals, fake_reference, history, tables
from tests.fake_eval import WorkerProcs
from tests.netns_helpers import Event, read_events

ROOT = Path(__file__).resolve().parents[1]
GENERATIONS = 2


def _spawn(*args: str, log: Path, module: Sequence[str] = ("demewalk.master.cli",)) -> subprocess.Popen[bytes]:
    """`python -m <module> args` (the demewalk command by default), its output to log."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with open(log, "wb") as fh:
        return subprocess.Popen([sys.executable, "-m", *module, *args], cwd=ROOT, env=env, stdout=fh,
                                stderr=subprocess.STDOUT, preexec_fn=default_stop_signals)


def _held(events: list[Event], worker: str, t: float) -> set[str]:
    """Jobs the master had leased to `worker` (a pid tag) and not yet taken back or accepted, at time t."""
    held: set[str] = set()
    for e in events:
        if e.t > t:
            break
        if e.kind == "leased" and worker in e.worker:
            held.add(e.job_id)
        elif e.kind in ("accepted", "reissued"):
            held.discard(e.job_id)
    return held


def _fates(events: list[Event], jobs: set[str], t: float) -> dict[str, str]:
    """What first became of each job after t: "accepted from <worker>" or "reissued <reason>"."""
    out: dict[str, str] = {}
    for e in events:
        if e.t >= t and e.job_id in jobs and e.job_id not in out and e.kind in ("accepted", "reissued"):
            out[e.job_id] = f"{e.kind} {e.worker if e.kind == 'accepted' else e.detail}"
    return out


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


def test_cluster_survives_killed_hung_and_joining_workers(tmp_path, cheap_run):
    cfg = cheap_config()
    reference = history(cheap_run("all", GENERATIONS))

    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(cfg.canonical_json())
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    db = tmp_path / "cluster.db"
    events = tmp_path / "events.jsonl"
    procs: list[subprocess.Popen[bytes]] = []
    try:
        router = _spawn("router", "--listen", ep, log=tmp_path / "router.log")
        procs.append(router)
        # the real `demewalk master` command, with an observer on its dispatcher
        master = _spawn(str(events), "--", "--db", str(db), "--config", str(cfg_file), "--connect", ep,
                        "--generations", str(GENERATIONS), "--lease", "4", log=tmp_path / "master.log",
                        module=("tests.netns_helpers", "master"))
        procs.append(master)
        w1 = _spawn("worker", "--connect", ep, "--processes", "1", log=tmp_path / "w1.log")
        w2 = _spawn("worker", "--connect", ep, "--processes", "1", log=tmp_path / "w2.log")
        procs += [w1, w2]
        tag1, tag2 = f"-{w1.pid}-", f"-{w2.pid}-"

        def both_hold_a_lease() -> bool:
            assert master.poll() is None, f"master exited early: {(tmp_path / 'master.log').read_text()[-3000:]}"
            ev, now = read_events(events), time.time()
            return (sum(e.kind == "accepted" for e in ev) >= 5
                    and bool(_held(ev, tag1, now)) and bool(_held(ev, tag2, now)))

        _wait_for(both_hold_a_lease, 240, "the first results, and a lease held by each of w1 and w2", tmp_path)
        w2.send_signal(signal.SIGSTOP)  # its jobs come back when the lease runs out
        w1.send_signal(signal.SIGKILL)  # its jobs come back when its liveliness token goes
        t_hit = time.time()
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
    ev = read_events(events)
    held1, held2 = _held(ev, tag1, t_hit), _held(ev, tag2, t_hit)
    assert held1 and held2, "each victim held a lease when it was hit"
    fate1, fate2 = _fates(ev, held1, t_hit), _fates(ev, held2, t_hit)
    # SIGKILL: its token goes at once (worker-lost; reply-failed for a job in a reply to it); a result it
    # sent just before may still arrive. SIGSTOP: nothing goes, the job lease (4 s) runs out.
    assert set(fate1) == held1 and set(fate2) == held2, (fate1, fate2)
    assert all(f in ("reissued worker-lost", "reissued reply-failed") or tag1 in f for f in fate1.values()), fate1
    assert "reissued worker-lost" in fate1.values(), fate1
    assert all(f == "reissued lease-expired" or tag2 in f for f in fate2.values()), fate2
    assert "reissued lease-expired" in fate2.values(), fate2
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
            _wait_for(lambda: list(s.liveliness().get(keys.workers_all(), timeout=2.0)) == [], 10,
                      "its liveliness token to go with its closed session")
        router.terminate()
        assert router.wait(timeout=20) == 0, "the router, too, exits cleanly on SIGTERM"
    finally:
        router.terminate()
        router.wait(timeout=20)


def test_a_killed_master_started_again_with_the_same_command_finishes_the_same_run(tmp_path):
    """`demewalk master` SIGKILLed mid-generation while two (fake-evaluating) workers are live; the same
    command resumes it, the workers reconnect, and every table equals a single-process run's."""
    generations = 4
    cfg = cheap_config()
    fake_reference(tmp_path / "ref.db", cfg, generations)
    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(cfg.canonical_json())
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    db = tmp_path / "master.db"
    cmd = ("master", "--db", str(db), "--config", str(cfg_file), "--listen", ep, "--generations", str(generations),
           "--lease", "10")
    master = _spawn(*cmd, log=tmp_path / "master1.log")
    try:
        with WorkerProcs() as procs:
            workers = [procs.start(ep, 0.1) for _ in range(2)]

            def well_into_generation_1() -> bool:
                assert master.poll() is None, (tmp_path / "master1.log").read_text()[-3000:]
                return _count(db) >= 40

            _wait_for(well_into_generation_1, 120, "results of generation 1", tmp_path)
            master.send_signal(signal.SIGKILL)
            assert master.wait(timeout=30) == -signal.SIGKILL
            with Store(db, create=False) as s:
                assert s.run_by_name("main").generation < generations, "it was killed before the end"
            assert all(w.poll() is None for w in workers), "the workers live on without their master"
            master = _spawn(*cmd, log=tmp_path / "master2.log")
            assert master.wait(timeout=120) == 0, (tmp_path / "master2.log").read_text()[-3000:]
            assert all(w.poll() is None for w in workers), "the same workers served the resumed run"
    finally:
        if master.poll() is None:
            master.kill()
            master.wait(timeout=30)
    got, want = tables(db), tables(tmp_path / "ref.db")
    assert got["evaluations"] == want["evaluations"]
    assert got == want


@pytest.mark.parametrize("sig", [signal.SIGTERM])
def test_a_master_stopped_by_sigterm_stops_cleanly_and_resumes(tmp_path, sig):
    """`demewalk master` given SIGTERM (systemd, docker stop, kill) mid-generation while
    (fake-evaluating) workers are live: the Ctrl-C stop, exit code 128 + the signal, one line on
    how to resume; the same command finishes the run every table of which equals a single-process
    run's. SIGHUP takes the same handler (cli.py's _STOP_SIGNALS, for run and master alike): it is
    sent to `demewalk run` in test_run_local's closed-terminal test."""
    generations = 3
    cfg = cheap_config()
    fake_reference(tmp_path / "ref.db", cfg, generations)
    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(cfg.canonical_json())
    ep = f"tcp/127.0.0.1:{free_port()}"
    db = tmp_path / "master.db"
    cmd = ("master", "--db", str(db), "--config", str(cfg_file), "--listen", ep, "--generations", str(generations))
    master = _spawn(*cmd, log=tmp_path / "master1.log")
    try:
        with WorkerProcs() as procs:
            procs.start(ep, 0.1)

            def well_into_generation_1() -> bool:
                assert master.poll() is None, (tmp_path / "master1.log").read_text()[-3000:]
                return _count(db) >= 40

            _wait_for(well_into_generation_1, 120, "results of generation 1", tmp_path)
            master.send_signal(sig)
            assert master.wait(timeout=60) == 128 + sig, (tmp_path / "master1.log").read_text()[-3000:]
            log = (tmp_path / "master1.log").read_text()
            with Store(db, create=False) as s:
                g = s.run_by_name("main").generation
            assert 1 <= g < generations, "it was stopped before the end"
            assert "Traceback" not in log
            assert [ln for ln in log.splitlines() if ln.startswith("stopped")] == [
                f"stopped at generation {g}; run the same command again to resume"], log[-3000:]
            kept = tables(db)["evaluations"]
            master = _spawn(*cmd, log=tmp_path / "master2.log")
            assert master.wait(timeout=120) == 0, (tmp_path / "master2.log").read_text()[-3000:]
    finally:
        if master.poll() is None:
            master.kill()
            master.wait(timeout=30)
    got, want = tables(db), tables(tmp_path / "ref.db")
    assert set(kept) <= set(got["evaluations"]), "a result committed before the stop was lost"
    assert got["evaluations"] == want["evaluations"]
    assert got == want
