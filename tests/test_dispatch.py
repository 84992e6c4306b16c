"""The dispatcher over real Zenoh sessions on loopback, with real worker processes (fake evaluator).

Every test waits on dispatcher events or replies; the lease is set so that only the mechanism
under test can explain what happens within the wait.
"""

from __future__ import annotations

import json
import os
import signal
import time

import msgpack
import pytest
import zenoh
from fake_eval import (
    CFG,
    Collector,
    Events,
    FakeEvaluator,
    check_results,
    kind,
    make_jobs,
    pid_tag,
)

from demewalk.common import keys, wire
from demewalk.common.messages import PROTOCOL_VERSION, EvalJob
from demewalk.common.protocol import (
    BestGenome,
    DemeStatus,
    EngineStatus,
    JobBatch,
    JobFailure,
    JobRequest,
    ResultAck,
    ResultBatch,
)
from demewalk.common.zconf import loopback_worker_config
from demewalk.master.dispatch import Dispatcher, JobFailedError, StatusBoard
from demewalk.master.status_client import QueryError, fetch_best, fetch_status, list_runs

RUN = "t-run"


def _get(session: zenoh.Session, key: str, payload: bytes | None = None) -> list[zenoh.Reply]:
    return list(session.get(key, payload=payload, timeout=10))


def test_every_job_once_over_two_workers_and_two_batches(master, procs) -> None:
    s, ep, _ = master
    ev = Events()
    with Dispatcher(s, RUN, CFG, lease_s=120, observer=ev) as d:
        procs.start(ep, 0.01)
        procs.start(ep, 0.01)
        ev.wait(kind("worker-joined"), count=2)
        for gen in range(2):
            jobs = make_jobs(RUN, 40, generation=gen)
            check_results(jobs, Collector(d, jobs).join())
        # each process fetched the config once and kept it
        assert len(ev.matching(kind("config-served"))) == 2
        assert ev.matching(kind("reissued")) == []
        # no job went to two workers: one lease per job
        assert len(ev.matching(kind("leased"))) == 80


def test_bad_input_is_dropped_and_a_normal_job_still_served(master) -> None:
    s, _, port = master
    ev = Events()
    with Dispatcher(s, RUN, CFG, lease_s=120, observer=ev) as d, zenoh.open(loopback_worker_config(port)) as c:
        jobs = make_jobs(RUN, 1)
        col = Collector(d, jobs)
        ev.wait(kind("submitted"))

        def err_of(key: str, payload: bytes | None) -> str:
            (r,) = _get(c, key, payload)
            assert r.err is not None
            return r.err.payload.to_bytes().decode()

        assert "bad job request" in err_of(keys.jobs(RUN), b"\xc1\x00garbage")
        assert "bad job request" in err_of(keys.jobs(RUN), None)
        other_version = msgpack.packb({"protocol": 99, "worker_id": "x", "capacity": 1, "wait_s": 0.0})
        assert "protocol version 99" in err_of(keys.jobs(RUN), other_version)
        assert "bad result batch" in err_of(keys.results(RUN), b"\x81\xa1a")
        assert "bad result batch" in err_of(keys.results(RUN), wire.encode(JobRequest(worker_id="x")))

        # results for an unknown job, an unknown run, and with the wrong trial seeds
        fake = FakeEvaluator(CFG, 0.0)
        stranger = make_jobs(RUN, 1, tag="stranger")[0]
        other_run = make_jobs("other-run", 1)[0]
        wrong_seeds = jobs[0].model_copy(update={"trial_seeds": (7, 8, 9)})
        rb = ResultBatch(worker_id="intruder", results=tuple(fake.evaluate(j) for j in (stranger, other_run)))
        (r,) = _get(c, keys.results(RUN), wire.encode(rb))
        ack = wire.decode(r.ok.payload, ResultAck)
        assert ack.acks == {stranger.job_id: "unknown-job", other_run.job_id: "unknown-run"}
        rb = ResultBatch(worker_id="intruder", results=(fake.evaluate(wrong_seeds),))
        (r,) = _get(c, keys.results(RUN), wire.encode(rb))
        assert wire.decode(r.ok.payload, ResultAck).acks == {jobs[0].job_id: "rejected"}
        assert len(ev.matching(kind("dropped"))) == 8

        # the master still serves: pull the job, deliver it twice
        (r,) = _get(c, keys.jobs(RUN), wire.encode(JobRequest(worker_id="tester", capacity=5)))
        batch = wire.decode(r.ok.payload, JobBatch)
        assert batch.jobs == tuple(jobs)
        rb = ResultBatch(worker_id="tester", results=(fake.evaluate(batch.jobs[0], "tester"),))
        for expected in ("accepted", "duplicate"):
            (r,) = _get(c, keys.results(RUN), wire.encode(rb))
            assert wire.decode(r.ok.payload, ResultAck).acks == {jobs[0].job_id: expected}
        results = col.join()
        check_results(jobs, results)
        assert results[0].worker == "tester"


def test_results_ride_on_a_job_request_and_are_acked_in_its_reply_even_when_it_is_parked(master) -> None:
    s, _, port = master
    ev = Events()
    fake = FakeEvaluator(CFG, 0.0)
    with Dispatcher(s, RUN, CFG, lease_s=120, observer=ev) as d, zenoh.open(loopback_worker_config(port)) as c:
        jobs = make_jobs(RUN, 3)
        col = Collector(d, jobs)
        ev.wait(kind("submitted"))
        (r,) = _get(c, keys.jobs(RUN), wire.encode(JobRequest(worker_id="w", capacity=2)))
        first = wire.decode(r.ok.payload, JobBatch)
        assert [j.job_id for j in first.jobs] == [jobs[0].job_id, jobs[1].job_id] and first.acks == {}
        # The next request carries the first result (twice: the second copy is a duplicate) and
        # takes the last job; the one after carries the other two and, nothing being queued, waits.
        again = fake.evaluate(first.jobs[0], "w")
        req = JobRequest(worker_id="w", capacity=1, results=(again,))
        (r,) = _get(c, keys.jobs(RUN), wire.encode(req))
        second = wire.decode(r.ok.payload, JobBatch)
        assert second.jobs == (jobs[2],) and second.acks == {jobs[0].job_id: "accepted"}
        (r,) = _get(c, keys.jobs(RUN), wire.encode(req))
        assert wire.decode(r.ok.payload, JobBatch).acks == {jobs[0].job_id: "duplicate"}
        rest = (fake.evaluate(first.jobs[1], "w"), fake.evaluate(second.jobs[0], "w"))
        pull = c.get(keys.jobs(RUN), payload=wire.encode(JobRequest(worker_id="w", capacity=1, wait_s=30,
                                                                    results=rest)), timeout=40)
        results = col.join()  # taken as the request came, while it is parked
        check_results(jobs, results)
        assert d.queries["results"] == 0 and ev.matching(kind("parked", "w"))
        d.evaluate_batch(make_jobs(RUN, 1, generation=1))  # the parked request gets it, with the acks
        (r,) = list(pull)
        last = wire.decode(r.ok.payload, JobBatch)
        assert [j.generation for j in last.jobs] == [1]
        assert last.acks == {jobs[1].job_id: "accepted", jobs[2].job_id: "accepted"}


def test_parked_workers_each_take_their_fair_share_of_a_batch_that_arrives(master) -> None:
    s, _, port = master
    ev = Events()
    with Dispatcher(s, RUN, CFG, lease_s=120, observer=ev) as d, zenoh.open(loopback_worker_config(port)) as c:
        pulls = [c.get(keys.jobs(RUN), payload=wire.encode(JobRequest(worker_id=f"w{i}", capacity=4, wait_s=30)),
                       timeout=40) for i in range(3)]
        ev.wait(kind("parked"), count=3)
        jobs = make_jobs(RUN, 4)
        d.evaluate_batch(jobs)
        got = [len(wire.decode(r.ok.payload, JobBatch).jobs) for p in pulls for r in p]
        # four jobs for three workers: one each (the fourth goes to whoever asks next), not all four
        # to the first parked, which asked for four
        assert got == [1, 1, 1]


def test_killed_worker_jobs_are_reissued_when_its_token_goes(master, procs) -> None:
    s, ep, _ = master
    ev = Events()
    # The lease is far longer than the test: only the liveliness token can explain a re-issue.
    with Dispatcher(s, RUN, CFG, lease_s=600, observer=ev) as d:
        slow = procs.start(ep, 600.0)
        ev.wait(kind("worker-joined", pid_tag(slow)))
        jobs = make_jobs(RUN, 3)
        col = Collector(d, jobs)
        # the job it evaluates and the one it holds next (its prefetch)
        held = ev.wait(kind("leased", pid_tag(slow)), count=2)
        os.kill(slow.pid, signal.SIGKILL)
        for e in held:
            ev.wait(kind("reissued", job_id=e.job_id, detail="worker-lost"), timeout_s=30)
        fast = procs.start(ep, 0.0)
        results = col.join()
        check_results(jobs, results)
        assert all(pid_tag(fast) in r.worker for r in results)
        assert len(ev.matching(kind("leased", pid_tag(slow)))) == 2


def test_stopped_worker_jobs_are_reissued_when_the_lease_expires_and_its_late_result_is_ignored(
    master, procs
) -> None:
    s, ep, _ = master
    ev = Events()
    with Dispatcher(s, RUN, CFG, lease_s=2.0, observer=ev) as d:
        hung = procs.start(ep, 3.0)
        ev.wait(kind("worker-joined", pid_tag(hung)))
        jobs = make_jobs(RUN, 1)
        col = Collector(d, jobs)
        ev.wait(kind("leased", pid_tag(hung)))
        os.kill(hung.pid, signal.SIGSTOP)  # its socket stays open: its token does not go
        try:
            ev.wait(kind("reissued", job_id=jobs[0].job_id, detail="lease-expired"), timeout_s=30)
            fresh = procs.start(ep, 0.0)
            results = col.join()
        finally:
            os.kill(hung.pid, signal.SIGCONT)
        check_results(jobs, results)
        assert pid_tag(fresh) in results[0].worker
        # the hung worker wakes, finishes and delivers: acked as a duplicate, not taken
        ev.wait(kind("duplicate", pid_tag(hung), job_id=jobs[0].job_id), timeout_s=30)
        assert [e.worker for e in ev.matching(kind("accepted"))] == [results[0].worker]
        assert ev.matching(kind("worker-left", pid_tag(hung))) == []


def test_worker_joining_mid_batch_gets_work_at_once(master, procs) -> None:
    s, ep, _ = master
    ev = Events()
    with Dispatcher(s, RUN, CFG, lease_s=600, observer=ev) as d:
        jobs = make_jobs(RUN, 40)
        col = Collector(d, jobs)  # submitted before any worker exists
        first = procs.start(ep, 0.5)  # 20 s for all alone: the late one must find work
        ev.wait(kind("accepted", pid_tag(first)))
        late = procs.start(ep, 0.0)
        ev.wait(kind("leased", pid_tag(late)), timeout_s=60)
        results = col.join(120)
        check_results(jobs, results)
        assert ev.matching(kind("reissued")) == []


def test_a_job_failing_everywhere_raises_after_max_failures(master, procs) -> None:
    s, ep, _ = master
    ev = Events()
    with Dispatcher(s, RUN, CFG, lease_s=600, observer=ev, max_failures=3) as d:
        procs.start(ep, 0.0)
        bad = make_jobs(RUN, 1)[0].model_copy(update={"genome": b"FAIL" + bytes(84), "job_id": f"{RUN}:0:bad"})
        with pytest.raises(JobFailedError) as info:
            Collector(d, [bad]).join()
        assert info.value.job_id == bad.job_id
        assert len(info.value.errors) == 3 and all("fake failure" in e for e in info.value.errors)
        # and the dispatcher serves the next batch
        jobs = make_jobs(RUN, 3, generation=1)
        check_results(jobs, Collector(d, jobs).join())


def test_failure_report_requeues_the_job(master) -> None:
    s, _, port = master
    ev = Events()
    with Dispatcher(s, RUN, CFG, lease_s=600, observer=ev) as d, zenoh.open(loopback_worker_config(port)) as c:
        jobs = make_jobs(RUN, 1)
        col = Collector(d, jobs)
        ev.wait(kind("submitted"))
        req = wire.encode(JobRequest(worker_id="flaky", capacity=1))
        (r,) = _get(c, keys.jobs(RUN), req)
        (job,) = wire.decode(r.ok.payload, JobBatch).jobs
        fail = ResultBatch(worker_id="flaky", failures=(JobFailure(run_id=RUN, job_id=job.job_id, error="boom"),))
        (r,) = _get(c, keys.results(RUN), wire.encode(fail))
        assert wire.decode(r.ok.payload, ResultAck).acks == {job.job_id: "accepted"}
        ev.wait(kind("reissued", job_id=job.job_id, detail="failed"))
        (r,) = _get(c, keys.jobs(RUN), req)
        assert wire.decode(r.ok.payload, JobBatch).jobs == (job,)
        ok = ResultBatch(worker_id="flaky", results=(FakeEvaluator(CFG, 0).evaluate(job, "flaky"),))
        _get(c, keys.results(RUN), wire.encode(ok))
        check_results(jobs, col.join())


def test_spot_checks_over_two_workers_go_to_the_other_one_and_deliver_each_job_once(master, procs) -> None:
    s, ep, _ = master
    ev = Events()
    with Dispatcher(s, RUN, CFG, lease_s=120, observer=ev, spot_fraction=1.0) as d:
        procs.start(ep, 0.01)
        procs.start(ep, 0.01)
        ev.wait(kind("worker-joined"), count=2)
        jobs = make_jobs(RUN, 30)
        check_results(jobs, Collector(d, jobs).join())
        queued = {e.job_id: e.worker for e in ev.matching(kind("spot-check-queued"))}
        assert sorted(queued) == sorted(j.job_id for j in jobs)
        ok = {e.job_id: (e.worker, e.detail) for e in ev.matching(kind("spot-check-ok"))}
        assert sorted(ok) == sorted(queued)
        assert all(b != a and a == queued[j] for j, (b, a) in ok.items()), "each check by the other worker"
        leases: dict[str, list[str]] = {}
        for e in ev.matching(kind("leased")):
            leases.setdefault(e.job_id, []).append(e.worker)
        assert all(len(ws) == 2 and ws[0] != ws[1] for ws in leases.values()), leases
        deadline = time.monotonic() + 10.0  # the snapshot follows the dispatcher's loop (at most 0.5 s behind)
        while (st := d.status_report()).spot_checked < 30 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert (st.spot_fraction, st.spot_checked, st.spot_mismatches, st.spot_unchecked) == (1.0, 30, 0, 0)


def test_a_parked_worker_is_not_answered_while_only_checks_of_its_own_results_wait(master) -> None:
    """Answering it with nothing would bring its request straight back, over and over; it stays
    parked, and gets the next batch's jobs the moment they come."""
    s, _, port = master
    ev = Events()
    with Dispatcher(s, RUN, CFG, lease_s=600, observer=ev, spot_fraction=1.0) as d, \
            zenoh.open(loopback_worker_config(port)) as c:
        tokens = [c.liveliness().declare_token(keys.worker_token(w)) for w in ("wA", "wB")]
        ev.wait(kind("worker-joined"), count=2)
        jobs = make_jobs(RUN, 1)
        col = Collector(d, jobs)
        ev.wait(kind("submitted"))

        def ask(worker: str, capacity: int, wait_s: float = 0.0) -> tuple[EvalJob, ...]:
            (r,) = _get(c, keys.jobs(RUN), wire.encode(JobRequest(worker_id=worker, capacity=capacity,
                                                                    wait_s=wait_s)))
            return wire.decode(r.ok.payload, JobBatch).jobs

        def deliver(worker: str, job: EvalJob) -> None:
            rb = ResultBatch(worker_id=worker, results=(FakeEvaluator(CFG, 0).evaluate(job, worker),))
            (r,) = _get(c, keys.results(RUN), wire.encode(rb))
            assert wire.decode(r.ok.payload, ResultAck).acks == {job.job_id: "accepted"}

        assert ask("wB", 0) == ()  # wB asks for jobs too: it can take a check
        (job,) = ask("wA", 1)
        deliver("wA", job)
        ev.wait(kind("spot-check-queued", "wA"))
        parked = c.get(keys.jobs(RUN), payload=wire.encode(JobRequest(worker_id="wA", capacity=5, wait_s=10.0)),
                       timeout=20)
        ev.wait(kind("parked", "wA"))
        assert ask("wB", 1) == (job,)  # the check, to the other worker
        deliver("wB", job)
        check_results(jobs, col.join())
        nxt = make_jobs(RUN, 2, generation=1)
        col = Collector(d, nxt)
        (r,) = list(parked)
        assert wire.decode(r.ok.payload, JobBatch).jobs == tuple(nxt)  # still parked when they came
        for j in nxt:
            deliver("wA", j)
        for t in tokens:
            t.undeclare()
        ev.wait(kind("worker-left", "wB"))
        ev.wait(kind("spot-unchecked"), count=2)  # wA alone: the checks are given up
        check_results(nxt, col.join())


def test_status_best_and_discovery_answer_any_client(master) -> None:
    s, _, port = master
    demes = (DemeStatus(deme=0, occupancy=30, threshold=None, best=4.5, mean=2.0),
             DemeStatus(deme=1, occupancy=12, threshold=3.2, best=5.0, mean=3.5))
    genome = bytes(range(40))

    def best(deme: int) -> BestGenome | None:
        return BestGenome(run_id=RUN, deme=deme, generation=7, score=5.0, genome=genome) if deme == 1 else None

    with Dispatcher(s, RUN, CFG, lease_s=60, best_fn=best,
                    status_fn=lambda: EngineStatus(generation=7, demes=demes, highest_deme=1)), \
            zenoh.open(loopback_worker_config(port)) as c:
        # a plain get, as any zenoh client would do it
        (r,) = list(c.get(f"demewalk/{RUN}/status", timeout=10))
        assert str(r.ok.encoding) == "application/json"
        data = json.loads(r.ok.payload.to_string())
        assert data["run_id"] == RUN and data["generation"] == 7 and data["highest_deme"] == 1
        assert data["demes"][1] == {"protocol": PROTOCOL_VERSION, "deme": 1, "occupancy": 12, "threshold": 3.2,
                                    "best": 5.0, "mean": 3.5}
        assert data["demes"][0]["threshold"] is None
        assert data["config_digest"] == CFG.digest() and data["jobs_in_flight"] == 0
        assert fetch_status(c, RUN).generation == 7
        got = fetch_best(c, RUN, 1)
        assert got.genome == genome and got.generation == 7
        with pytest.raises(QueryError, match="no best genome for deme 0"):
            fetch_best(c, RUN, 0)
        assert [i.run_id for i in list_runs(c)] == [RUN]


def test_status_board_reads_a_generation_report() -> None:
    from types import SimpleNamespace

    stats = (SimpleNamespace(deme=0, occupancy=20, threshold=float("-inf"), max=3.0, mean=1.0),
             SimpleNamespace(deme=2, occupancy=4, threshold=2.5, max=float("nan"), mean=None),
             SimpleNamespace(deme=3, occupancy=0, threshold=3.0, max=None, mean=None))
    board = StatusBoard(highest_invaded=1)
    board.update(SimpleNamespace(generation=4, stats=stats, invasions=()))
    st = board.status()
    # The highest deme reached is the highest ever invaded, not the highest occupied by migrants.
    assert st.generation == 5 and st.highest_deme == 1
    board.update(SimpleNamespace(generation=5, stats=stats, invasions=(SimpleNamespace(deme=2),)))
    board.update(SimpleNamespace(generation=6, stats=stats[:1], invasions=()))
    assert board.status().highest_deme == 2
    board.update(SimpleNamespace(generation=4, stats=stats, invasions=()))
    st = board.status()
    assert st.demes[0] == DemeStatus(deme=0, occupancy=20, threshold=None, best=3.0, mean=1.0)
    assert st.demes[1] == DemeStatus(deme=2, occupancy=4, threshold=2.5, best=None, mean=None)
