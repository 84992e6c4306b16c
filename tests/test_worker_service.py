"""The worker service as processes: clean exit on signals, routers, restarts, several runs, in-process mode."""

from __future__ import annotations

import json
import os
import re
import select
import signal
import subprocess
import sys

import pytest
import zenoh
from fake_eval import (
    CFG,
    ROOT,
    Collector,
    Events,
    check_results,
    kind,
    make,
    make_jobs,
    pid_tag,
    worker_env,
)

from demewalk.common.zconf import embedded_config, free_port, loopback_endpoint, loopback_master_config, make_config
from demewalk.master.dispatch import Dispatcher
from demewalk.worker.service import InProcessWorker
from tests.cluster_helpers import descendants, kill_left, wait_gone

RUN = "svc-run"
#: What worker.service and master.router return after SIGTERM or SIGINT (their handlers close the session
#: and return); death by the signal's default action (-15, 143, 130) is not a clean exit.
EXIT_CLEAN = 0


def _exit_code(p: subprocess.Popen[bytes], timeout_s: float = 15.0) -> int:
    return p.wait(timeout=timeout_s)  # raises TimeoutExpired if the process hangs at exit


def test_sigterm_stops_a_multi_process_worker_cleanly(master, procs, tmp_path) -> None:
    s, ep, _ = master
    ev = Events()
    with Dispatcher(s, RUN, CFG, lease_s=600, observer=ev):
        log = tmp_path / "w.log"
        w = procs.start(ep, 0.0, 2, "-v", stderr=log)
        joined = ev.wait(kind("worker-joined"), count=2)
        assert len({e.worker for e in joined}) == 2  # one token per evaluating process
        w.send_signal(signal.SIGTERM)
        assert _exit_code(w) == EXIT_CLEAN
        assert {e.worker for e in ev.wait(kind("worker-left"), count=2)} == {e.worker for e in joined}
        # each evaluating process left its session's block (logged after the session is closed)
        assert len(re.findall(r"worker process \d+ stopped", log.read_text())) == 2, log.read_text()[-2000:]


def test_evaluating_processes_die_with_a_killed_supervisor(master, procs) -> None:
    s, ep, _ = master
    ev = Events()
    with Dispatcher(s, RUN, CFG, lease_s=600, observer=ev):
        w = procs.start(ep, 0.0, 2)
        joined = {e.worker for e in ev.wait(kind("worker-joined"), count=2)}
        w.kill()
        left = {e.worker for e in ev.wait(kind("worker-left"), count=2)}
        assert left == joined


def test_ctrl_c_mid_job_exits_and_the_job_is_issued_again(master, procs) -> None:
    s, ep, _ = master
    ev = Events()
    with Dispatcher(s, RUN, CFG, lease_s=600, observer=ev) as d:
        w = procs.start(ep, 600.0)
        jobs = make_jobs(RUN, 1)
        col = Collector(d, jobs)
        ev.wait(kind("leased", pid_tag(w)))
        w.send_signal(signal.SIGINT)
        assert _exit_code(w) == EXIT_CLEAN
        ev.wait(kind("worker-left", pid_tag(w)))
        ev.wait(kind("reissued", job_id=jobs[0].job_id, detail="worker-lost"))
        procs.start(ep, 0.0)
        check_results(jobs, col.join())


#: A master stand-in: a process that holds local_workers (the fake evaluator's) open until it is killed.
_HOLDS_LOCAL_WORKERS = """
import sys, threading
from demewalk.worker.simulate import local_workers
with local_workers([sys.argv[1]], int(sys.argv[2]), "fake_eval:make"):
    threading.Event().wait()
"""


@pytest.mark.parametrize("processes", [1, 2])
def test_local_workers_die_with_a_killed_master(master, tmp_path, processes) -> None:
    """A SIGKILLed master runs no `finally`: its local workers' service (the supervisor, or with one
    process the evaluating process itself) and every process under it stop all the same."""
    s, ep, _ = master
    ev = Events()
    with Dispatcher(s, RUN, CFG, lease_s=600, observer=ev):
        holder = subprocess.Popen([sys.executable, "-c", _HOLDS_LOCAL_WORKERS, ep, str(processes)], cwd=ROOT,
                                  env=worker_env(), start_new_session=True)
        tree = []
        try:
            joined = {e.worker for e in ev.wait(kind("worker-joined"), count=processes)}
            tree = descendants(holder.pid)
            service = [p for p in tree if p.ppid == holder.pid]
            assert len(service) == 1 and "demewalk.worker.service" in service[0].cmdline, tree
            assert f"--parent {holder.pid}" in service[0].cmdline
            holder.kill()
            assert holder.wait(timeout=30) == -signal.SIGKILL
            assert wait_gone(tree, 60) == [], "the local workers outlived their master"
            assert {e.worker for e in ev.wait(kind("worker-left"), count=processes)} == joined
        finally:
            if holder.poll() is None:
                holder.kill()
                holder.wait(timeout=30)
            kill_left(tree)


def test_a_service_whose_parent_is_already_gone_starts_no_workers(master, procs, tmp_path) -> None:
    """--parent names a process that is not (any more) the parent, as after a master that died
    before the service asked to die with it: it returns at once instead of serving forever."""
    s, ep, _ = master
    ev = Events()
    with Dispatcher(s, RUN, CFG, lease_s=600, observer=ev):
        log = tmp_path / "w.log"
        not_the_parent = 1
        w = procs.start(ep, 0.0, 2, "--parent", str(not_the_parent), stderr=log)
        assert _exit_code(w, 60) == EXIT_CLEAN
        assert "parent process 1 is gone" in log.read_text()
        assert ev.matching(kind("worker-joined")) == []


class Router:
    """A `python -m demewalk.master.router` process on one endpoint."""

    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self.proc: subprocess.Popen[str] | None = None

    def start(self) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "demewalk.master.router", "--listen", self.endpoint],
                                     cwd=ROOT, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], 30)
        assert ready, "router did not start"
        assert json.loads(self.proc.stdout.readline())["router"] == "ready"

    def kill(self) -> None:
        assert self.proc is not None
        self.proc.kill()
        self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            assert _exit_code(self.proc) == EXIT_CLEAN  # type: ignore[arg-type]


def test_router_down_at_start_and_restarted_mid_run_loses_nothing(procs) -> None:
    ep = loopback_endpoint(free_port())
    router = Router(ep)
    w = procs.start(ep, 0.05)  # before the router: it retries its open
    router.start()
    try:
        ev = Events()
        with zenoh.open(make_config("client", connect=[ep])) as s, \
                Dispatcher(s, RUN, CFG, lease_s=600, observer=ev) as d:
            ev.wait(kind("worker-joined", pid_tag(w)))
            jobs = make_jobs(RUN, 60)
            col = Collector(d, jobs)
            ev.wait(kind("accepted"), count=5)
            router.kill()
            router.start()
            results = col.join(120)
            check_results(jobs, results)
            ev.wait(kind("worker-joined", pid_tag(w)), count=2)  # it came back after the restart
    finally:
        router.stop()


def test_master_restart_results_retried_until_acked(procs) -> None:
    port = free_port()
    ep = loopback_endpoint(port)
    jobs = make_jobs(RUN, 1)
    ev1 = Events()
    with zenoh.open(loopback_master_config(port)) as s, Dispatcher(s, RUN, CFG, lease_s=600, observer=ev1) as d:
        w = procs.start(ep, 1.0)
        Collector(d, jobs)
        ev1.wait(kind("leased", pid_tag(w)))
    # the master is gone while the worker evaluates; a new one serves the same run and jobs, and
    # holds the result that arrives before its engine submits the batch
    ev2 = Events()
    with zenoh.open(loopback_master_config(port)) as s, Dispatcher(s, RUN, CFG, lease_s=600, observer=ev2) as d:
        ev2.wait(kind("held", pid_tag(w)))
        results = Collector(d, jobs).join(60)
        check_results(jobs, results)
        assert pid_tag(w) in results[0].worker  # the result computed before the restart
        assert ev2.matching(kind("leased")) == []  # it was delivered, not computed again


def test_one_worker_serves_two_runs(master, procs) -> None:
    s, ep, _ = master
    ev_a, ev_b = Events(), Events()
    with Dispatcher(s, "run-a", CFG, lease_s=600, observer=ev_a) as da, \
            Dispatcher(s, "run-b", CFG, lease_s=600, observer=ev_b) as db:
        procs.start(ep, 0.0)
        jobs_a, jobs_b = make_jobs("run-a", 10), make_jobs("run-b", 10)
        col_a, col_b = Collector(da, jobs_a), Collector(db, jobs_b)
        check_results(jobs_a, col_a.join())
        check_results(jobs_b, col_b.join())
        # the same config serves both runs: fetched once, by its digest
        assert len(ev_a.matching(kind("config-served")) + ev_b.matching(kind("config-served"))) == 1


def test_in_process_worker_over_an_embedded_session() -> None:
    os.environ.pop("DEMEWALK_FAKE_DELAY_S", None)
    ev = Events()
    with zenoh.open(embedded_config()) as s, Dispatcher(s, RUN, CFG, lease_s=600, observer=ev) as d, \
            InProcessWorker(s, make):
        for gen in range(2):
            jobs = make_jobs(RUN, 20, generation=gen)
            check_results(jobs, Collector(d, jobs).join())
        assert len(ev.matching(kind("config-served"))) == 1
