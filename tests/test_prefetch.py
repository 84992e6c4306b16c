"""Workers hold their next job while they evaluate: seen in the dispatcher's events, with real processes.

A held (prefetched) job is leased like any other: it comes back to the queue when its worker's token
goes or its lease runs out, and a late copy of its result is dropped. A run whose worker is killed
while holding one ends identical to a single-process run, each evaluation stored once.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import zenoh
from fake_eval import CFG, ROOT, Collector, Events, check_results, kind, make_jobs, pid_tag, worker_env

from demewalk.common.genome import GenomeLayout
from demewalk.common.zconf import free_port, loopback_endpoint, loopback_master_config
from demewalk.master.dispatch import Dispatcher, DispatchEvent
from demewalk.master.engine import Engine
from demewalk.master.run_cmd import open_or_start
from demewalk.master.store import Store
from demewalk.worker.prefetch import MAX_PREFETCH, prefetch_for
from tests.cluster_helpers import cheap_config, history

RUN = "pf-run"


class Holdings:
    """Which jobs each worker holds (leased, no result yet), replayed from a dispatcher's events."""

    def __init__(self) -> None:
        self.holder: dict[str, str] = {}
        self.accepted: dict[str, int] = {}

    def apply(self, e: DispatchEvent) -> None:
        if e.kind == "submitted":
            self.holder.clear()  # a new batch: the old one is done
        elif e.kind == "leased":
            self.holder[e.job_id] = e.worker
        elif e.kind in ("accepted", "reissued"):
            self.holder.pop(e.job_id, None)
            if e.kind == "accepted":
                self.accepted[e.worker] = self.accepted.get(e.worker, 0) + 1

    def held_by(self, worker: str) -> int:
        return sum(1 for w in self.holder.values() if w == worker)


def test_prefetch_is_one_job_at_least_and_covers_a_pull_for_fast_evaluations() -> None:
    assert prefetch_for(None) == 1  # nothing timed yet
    assert prefetch_for(0.3) == 1  # a real evaluation: the next one is enough
    assert prefetch_for(600.0) == 1
    assert prefetch_for(0.01, cover_s=0.05) == 5
    assert prefetch_for(0.011, cover_s=0.05) == 5
    assert prefetch_for(1e-5) == MAX_PREFETCH  # no-op evaluations: as many as a pull may bring
    assert prefetch_for(float("nan")) == 1


def test_a_worker_is_leased_its_next_job_while_it_evaluates_one(master, procs) -> None:
    s, ep, _ = master
    ev = Events()
    with Dispatcher(s, RUN, CFG, lease_s=600, observer=ev) as d:
        w = procs.start(ep, 0.2)
        ev.wait(kind("worker-joined", pid_tag(w)))
        jobs = make_jobs(RUN, 6)
        check_results(jobs, Collector(d, jobs).join())
        # Each result rode on the request for a job (an evaluation is four times the worker's flush
        # time, so alone each would be a query of its own), but perhaps the last: its worker, idle,
        # sends it alone when the request for another job is still on its way.
        assert d.queries["results"] <= 1
    seen = Holdings()
    held_at_lease: list[int] = []
    for e in ev.events:
        if e.kind == "leased":
            held_at_lease.append(seen.held_by(e.worker))
        seen.apply(e)
    # Its first pull takes the job to evaluate and the next one. Every later job was leased while it
    # still held one it had not delivered (without prefetch: while it held none).
    assert held_at_lease[:2] == [0, 1]
    assert len(held_at_lease) == 6 and all(n >= 1 for n in held_at_lease[2:])
    assert ev.matching(kind("reissued")) == [] and ev.matching(kind("duplicate")) == []


def test_a_held_job_past_its_lease_is_issued_again_and_its_late_result_dropped(master, procs) -> None:
    s, ep, _ = master
    ev = Events()
    stopped: list[int] = []
    box: dict[str, subprocess.Popen[bytes]] = {}

    def freeze_at_second_lease(e: DispatchEvent) -> None:
        ev(e)
        # Frozen before it gets its reply: it holds both jobs and can deliver neither.
        if e.kind == "leased" and len(ev.matching(kind("leased"))) == 2 and not stopped:
            os.kill(box["slow"].pid, signal.SIGSTOP)
            stopped.append(box["slow"].pid)

    with Dispatcher(s, RUN, CFG, lease_s=2.0, observer=freeze_at_second_lease) as d:
        box["slow"] = slow = procs.start(ep, 1.0)
        ev.wait(kind("worker-joined", pid_tag(slow)))
        jobs = make_jobs(RUN, 2)
        col = Collector(d, jobs)
        try:
            held = ev.wait(kind("leased", pid_tag(slow)), count=2)
            fresh = procs.start(ep, 0.0)  # nothing is queued for it until the leases run out
            for e in held:
                ev.wait(kind("reissued", job_id=e.job_id, detail="lease-expired"))
            results = col.join()
        finally:
            os.kill(slow.pid, signal.SIGCONT)
        check_results(jobs, results)
        assert all(pid_tag(fresh) in r.worker for r in results)
        # it wakes, evaluates what it held and delivers both: acked as duplicates, not taken
        for j in jobs:
            ev.wait(kind("duplicate", pid_tag(slow), job_id=j.job_id))
        assert sorted(e.job_id for e in ev.matching(kind("accepted"))) == sorted(j.job_id for j in jobs)
        assert all(pid_tag(fresh) in e.worker for e in ev.matching(kind("accepted")))


def _real_worker(endpoint: str, log: Path) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "demewalk.worker.service", "--connect", endpoint, "--processes", "1", "--factory",
           "demewalk.worker.service:trial_runner_factory"]
    with open(log, "wb") as fh:
        return subprocess.Popen(cmd, cwd=ROOT, env=worker_env(), stdout=subprocess.DEVNULL, stderr=fh)


def test_worker_killed_holding_a_prefetched_job_the_run_equals_a_single_process_run(tmp_path, cheap_run) -> None:
    generations = 2
    cfg = cheap_config()
    reference = history(cheap_run("all", generations))

    port = free_port()
    ep = loopback_endpoint(port)
    victim = _real_worker(ep, tmp_path / "victim.log")
    other = _real_worker(ep, tmp_path / "other.log")
    seen = Holdings()
    killed: list[str] = []  # the job it was leased while evaluating another, when it was killed
    ev = Events()
    lock = threading.Lock()

    def observe(e: DispatchEvent) -> None:
        with lock:
            ours = pid_tag(victim) in e.worker
            # In its stride (it has delivered a result): a job leased to it while it holds another.
            if (e.kind == "leased" and ours and not killed and seen.accepted.get(e.worker, 0) >= 1
                    and seen.held_by(e.worker) >= 1):
                os.kill(victim.pid, signal.SIGKILL)
                killed.append(e.job_id)
            seen.apply(e)
        ev(e)

    db = tmp_path / "cluster.db"
    try:
        with Store(db) as store, zenoh.open(loopback_master_config(port)) as session:
            run_id, run_cfg = open_or_start(store, cfg, "main", False)
            layout = GenomeLayout.from_config(run_cfg.trajectory, run_cfg.network)
            with Dispatcher(session, "main", run_cfg, 120.0, observer=observe) as d:
                Engine(store, run_id, run_cfg, layout, d.evaluate_batch).run(generations)
    finally:
        for p in (victim, other):
            with contextlib.suppress(ProcessLookupError):
                p.kill()
            p.wait(timeout=30)
    logs = (tmp_path / "victim.log").read_text()[-2000:]
    assert killed, f"the victim never held a prefetched job: {logs}"
    (back,) = [e for e in ev.matching(kind("reissued", job_id=killed[0]))]
    assert back.detail in ("worker-lost", "reply-failed")
    got = history(db)
    assert got == reference
    with Store(db, create=False) as s:
        stored = s.evaluations(s.run_by_name("main").id)
    ids = [e.job_id for e in stored]
    assert len(ids) == len(set(ids)) == len(reference["evaluations"])  # type: ignore[arg-type]
    assert pid_tag(other) in {e.job_id: e.worker for e in stored}[killed[0]]

