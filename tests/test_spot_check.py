"""Spot checks on a real cluster: a `demewalk master` process and fake-evaluating worker processes
over real Zenoh on loopback (multicast scouting off, a port of their own).

Two honest workers checking each other leave a history equal to a single-process run's, with checks
in the status and none mismatched. A worker whose evaluator alters its results (tests/fake_eval.py
make_altered: 1e-9 on a trial's total) beside an honest one is caught: under --on-mismatch stop the
master stops with one line naming both workers and keeps what it committed, so that the same command
with honest workers finishes the undisturbed run; under warn the run finishes and the status counts
the mismatches and names the workers.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time
from pathlib import Path

import zenoh

from demewalk.common.protocol import StatusReport
from demewalk.common.zconf import free_port, make_config, open_session
from demewalk.master.dispatch.spot import selected
from demewalk.master.status_client import QueryError, fetch_status
from demewalk.master.store import Store, StoreError
from tests.cluster_helpers import cheap_config, fake_reference, tables
from tests.fake_eval import WorkerProcs, pid_tag
from tests.netns_helpers import read_events, wait_for

ROOT = Path(__file__).resolve().parents[1]
DELAY_S = 0.05  # the fake evaluation's CPU time (s)
#: The honest worker of a pair with an odd one is slower, so that, alone at first, it cannot finish
#: the run before the odd one has started (a process start takes seconds on a loaded machine).
SLOW_S = 0.2


class Master:
    """The real `demewalk master` (its dispatcher's events written to events.jsonl), listening on a
    port of its own, with --spot-check and --on-mismatch as given."""

    def __init__(self, tmp: Path, generations: int, *spot: str) -> None:
        cfg = cheap_config()
        self.tmp, self.generations = tmp, generations
        self.ref = tmp / "ref.db"
        if not self.ref.exists():
            fake_reference(self.ref, cfg, generations)
        (tmp / "cfg.json").write_text(cfg.canonical_json())
        self.ep = f"tcp/127.0.0.1:{free_port()}"
        self.db, self.events = tmp / "master.db", tmp / "events.jsonl"
        self.args = ("--db", str(self.db), "--config", str(tmp / "cfg.json"), "--listen", self.ep,
                     "--generations", str(generations), "--lease", "60", *spot)
        self.proc: subprocess.Popen[bytes] | None = None
        self.session: zenoh.Session | None = None
        self.log = tmp / "master.log"

    def start(self, log: str = "master.log") -> None:
        """Start the master and return once it answers a status query (so that workers started
        next find it at their first try and begin together)."""
        self.log = self.tmp / log
        with open(self.tmp / f"{log}.err", "wb") as err, open(self.log, "wb") as out:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "tests.netns_helpers", "master", str(self.events), "--", *self.args],
                cwd=ROOT, env={**os.environ, "PYTHONUNBUFFERED": "1"}, stdout=out, stderr=err)
        self.session = open_session(make_config("client", connect=[self.ep]), retry_s=120, max_delay_s=0.5)
        deadline = time.monotonic() + 120
        while True:
            assert self.proc.poll() is None, f"the master exited:\n{self.output()}"
            assert time.monotonic() < deadline, f"the master does not answer:\n{self.output()}"
            with contextlib.suppress(QueryError):
                fetch_status(self.session, "main", timeout_s=2.0)
                return
            time.sleep(0.1)  # the pace of asking, not a synchronisation

    @property
    def stderr(self) -> str:
        return (self.tmp / f"{self.log.name}.err").read_text()

    def output(self) -> str:
        return f"{self.log.read_text()[-2000:]}\n-- stderr\n{self.stderr[-3000:]}"

    def watch(self, timeout_s: float = 300.0) -> tuple[int, list[StatusReport]]:
        """Ask for the run's status until the master exits; its exit code and every status it gave."""
        assert self.proc is not None and self.session is not None
        seen: list[StatusReport] = []
        deadline = time.monotonic() + timeout_s
        while self.proc.poll() is None:
            assert time.monotonic() < deadline, f"the master did not finish:\n{self.output()}"
            with contextlib.suppress(QueryError):  # it may be gone since
                seen.append(fetch_status(self.session, "main", timeout_s=2.0))
            time.sleep(0.1)  # the pace of asking, not a synchronisation
        self.session.close()
        self.session = None
        return self.proc.returncode, seen

    def kill(self) -> None:
        if self.session is not None:
            self.session.close()
            self.session = None
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=30)


def _committed(m: Master) -> int:
    """Evaluations in the master's store so far."""
    assert m.proc is not None and m.proc.poll() is None, m.output()
    try:
        with Store(m.db, create=False) as s:
            return s.count_evaluations(s.run_by_name("main").id)
    except StoreError:
        return 0  # not made yet


def _asked(m: Master, worker: subprocess.Popen[bytes]) -> bool:
    """Whether `worker` has asked the master for jobs (so that it can take a spot check)."""
    assert m.proc is not None and m.proc.poll() is None, m.output()
    return any(e.kind in ("leased", "parked") and pid_tag(worker) in e.worker for e in read_events(m.events))


def test_two_honest_workers_checking_each_other_give_the_single_process_history(tmp_path: Path) -> None:
    m = Master(tmp_path, 2, "--spot-check", "0.5")  # two generations: checks across a generation boundary
    try:
        m.start()
        with WorkerProcs() as procs:
            procs.start(m.ep, DELAY_S)
            procs.start(m.ep, DELAY_S)
            rc, seen = m.watch()
    finally:
        m.kill()
    assert rc == 0, m.output()
    assert tables(m.db) == tables(m.ref)  # every table: individuals, evaluations, statistics, events
    ev = read_events(m.events)
    ok = {e.job_id for e in ev if e.kind == "spot-check-ok"}
    chosen = {e.job_id for e in ev if e.kind == "accepted" and selected("main", e.job_id, 0.5)}
    assert ok and ok <= chosen and len(ok) + sum(e.kind == "spot-unchecked" for e in ev) == len(chosen)
    assert [e for e in ev if e.kind == "spot-check-mismatch"] == []
    assert {e.job_id for e in ev if e.kind == "accepted"} - chosen, "not every job is checked at 0.5"
    assert seen and max(st.spot_checked for st in seen) > 0, "the status shows the checks"
    assert all(st.spot_fraction == 0.5 and st.spot_mismatches == 0 and st.spot_mismatch_workers == ()
               for st in seen)
    assert f"spot checks: {len(ok)} compared, 0 mismatched" in m.log.read_text()


def test_an_altering_worker_stops_the_run_under_stop_and_the_same_command_then_finishes_it(
        tmp_path: Path) -> None:
    m = Master(tmp_path, 2, "--spot-check", "1.0", "--on-mismatch", "stop")
    try:
        m.start()
        with WorkerProcs() as procs:
            honest = procs.start(m.ep, SLOW_S)
            # Alone, the honest worker's results go unchecked into the store; once it has some there,
            # the odd one joins (so none of the odd one's results goes in unchecked).
            wait_for(lambda: _committed(m) >= 5, 120, "the honest worker's first results", tmp_path)
            odd = procs.start(m.ep, DELAY_S, factory="fake_eval:make_altered")
            rc, _ = m.watch()
        lines = [ln for ln in m.stderr.splitlines() if ln.strip()]
        assert rc == 2, m.output()
        assert "Traceback" not in m.stderr, m.output()
        last = lines[-1]
        assert last.startswith("demewalk master: spot check of job main:"), m.output()
        assert pid_tag(odd) in last and pid_tag(honest) in last and "trials[0].total" in last, last
        assert "--on-mismatch stop" in last and "committed results are kept" in last
        warned = [ln for ln in lines if ln.startswith("spot check mismatch")]
        assert warned and pid_tag(odd) in warned[0] and "trials[0].total" in warned[0]
        first = read_events(m.events)
        assert any(e.kind == "spot-check-mismatch" for e in first)
        with Store(m.db, create=False) as store:
            kept = {e.job_id for e in store.evaluations(store.run_by_name("main").id)}
        assert len(kept) >= 5

        # Nothing committed is lost or wrong: the same command, with honest workers only, finishes
        # the run as the single-process one did.
        m.start("master2.log")
        with WorkerProcs() as procs:
            procs.start(m.ep, DELAY_S)
            procs.start(m.ep, DELAY_S)
            rc, _ = m.watch()
    finally:
        m.kill()
    assert rc == 0, m.output()
    assert tables(m.db) == tables(m.ref)
    again = read_events(m.events)[len(first):]
    assert not any(e.kind == "spot-check-mismatch" for e in again)
    assert not kept & {e.job_id for e in again if e.kind == "accepted"}, "what was committed is not evaluated again"


def test_an_altering_worker_under_warn_is_counted_and_named_and_the_run_finishes(tmp_path: Path) -> None:
    m = Master(tmp_path, 2, "--spot-check", "1.0", "--on-mismatch", "warn")
    try:
        m.start()
        with WorkerProcs() as procs:
            honest = procs.start(m.ep, SLOW_S)
            wait_for(lambda: _asked(m, honest), 120, "the honest worker's first request", tmp_path)
            odd = procs.start(m.ep, DELAY_S, factory="fake_eval:make_altered")
            rc, seen = m.watch()
    finally:
        m.kill()
    assert rc == 0, m.output()
    ev = read_events(m.events)
    mismatches = [e for e in ev if e.kind == "spot-check-mismatch"]
    assert mismatches and all(pid_tag(odd) in e.detail and pid_tag(honest) in e.detail for e in mismatches)
    assert all("trials[0].total" in e.detail for e in mismatches)
    last = max(seen, key=lambda st: st.spot_mismatches)
    assert last.spot_mismatches > 0 and last.spot_checked >= last.spot_mismatches
    assert any(pid_tag(odd) in w for w in last.spot_mismatch_workers)
    assert f"spot checks: {sum(e.kind.startswith('spot-check-') and e.kind != 'spot-check-queued' for e in ev)} " \
           f"compared, {len(mismatches)} mismatched" in m.log.read_text()
    warned = [ln for ln in m.stderr.splitlines() if ln.startswith("spot check mismatch")]
    assert len(warned) == len(mismatches) and all(pid_tag(odd) in ln for ln in warned)
