"""Hostile bytes: random and mutated messages to every queryable of a live master, and to a worker's config fetch.

The master is the real `demewalk master` (a process) running a run with one fake-evaluating worker
process over loopback; a hostile client sends, for each of its queryables, at least MESSAGES
messages drawn by hypothesis: random bytes, valid msgpack of any shape, valid messages with fields
deleted, retyped, added, inflated or of another protocol version, unknown run and job ids, and
truncated frames. Each must get a clear error reply (or the reply its request asks for); the master
must stay up and log what it dropped, and its run must be the run an undisturbed single-process
run of the same config and seed has, row for row. A worker's config fetch is answered by a hostile
master with such bytes: each job it fetched them for must come back failed, and the worker must
live on and still evaluate a job whose config is sound.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import queue
import shutil
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from demewalk.common import keys, wire
from demewalk.common.messages import EvalJob, EvalResult, TrialResult
from demewalk.common.protocol import (
    BestGenome,
    ConfigReply,
    JobBatch,
    JobFailure,
    JobRequest,
    ResultAck,
    ResultBatch,
    RunInfo,
)
from demewalk.common.wire import MSGPACK, WireError
from demewalk.common.zconf import free_port, loopback_endpoint, make_config, open_session
from demewalk.master.store import Store
from tests.cluster_helpers import cheap_config, fake_reference, tables
from tests.fake_eval import WorkerProcs, fake_score

ROOT = Path(__file__).resolve().parents[1]
RUN = "main"
MESSAGES = 1000  # per queryable, and to the worker's config fetch
BATCH = 10  # messages per hypothesis example, sent at once (an example costs ~3 ms of hypothesis' own time)
REPLY_TIMEOUT_S = 5.0
CFG = cheap_config()
HYPO = settings(max_examples=MESSAGES // BATCH, deadline=None, derandomize=True, database=None,
                suppress_health_check=list(HealthCheck))

# -- what hostile bytes look like -------------------------------------------------------------------
_scalar = st.one_of(st.none(), st.booleans(), st.integers(min_value=-(2**63), max_value=2**64 - 1), st.floats(),
                    st.text(max_size=30), st.binary(max_size=30))
_tree = st.recursive(_scalar, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=10), c, max_size=4),
                     max_leaves=10)
#: A few messages far from the usual sizes: 4 MB of zeros, headers that promise gigabytes, deep nesting.
_HUGE = (b"\x00" * (4 << 20), b"\xc6\xff\xff\xff\xff" + b"x" * 16, b"\xdd\xff\xff\xff\xff\x90",
         b"\x91" * 100_000, msgpack.packb({"protocol": 1, "worker_id": "w" * (1 << 20)}))


def _packb(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _mutate(base: dict[str, Any], ops: list[tuple[str, Any, Any]]) -> dict[Any, Any]:
    d: dict[Any, Any] = dict(base)
    for op, k, v in ops:
        if op == "del":
            d.pop(k, None)
        elif op == "set":
            d[k] = v
        elif op == "inflate":
            d[k] = "x" * v
        elif op == "nest":  # a valid message where a field should be, or the other way round
            d[k] = [d.get(k)] * 3
    return d


def hostile(base: dict[str, Any]) -> st.SearchStrategy[bytes]:
    """Bytes made from a valid message `base` (its wire dict) and from nothing at all."""
    fields = sorted(base)
    op = st.one_of(
        st.tuples(st.just("del"), st.sampled_from(fields), st.none()),
        st.tuples(st.just("set"), st.sampled_from(fields), _tree),
        st.tuples(st.just("set"), st.text(min_size=1, max_size=10), _tree),  # an unknown field
        st.tuples(st.just("set"), st.just("protocol"), st.integers(-3, 10**6)),  # another version
        st.tuples(st.just("inflate"), st.sampled_from(fields), st.integers(201, 300_000)),
        st.tuples(st.just("nest"), st.sampled_from(fields), st.none()),
    )
    packed = _packb(base)
    return st.one_of(
        st.binary(max_size=200),
        _tree.map(_packb),
        st.lists(op, min_size=1, max_size=3).map(lambda ops: _packb(_mutate(base, ops))),
        st.integers(0, len(packed) - 1).map(lambda n: packed[:n]),  # a truncated frame
        st.sampled_from(_HUGE),
    )


def _result(job_id: str, run_id: str = RUN, seeds: tuple[int, ...] = (-1, -2)) -> EvalResult:
    trials = tuple(TrialResult(seed=s, time_survived_s=1.0, test_length_s=1.0, fell=False, diverged=False,
                               terms={"time": 1.0}, total=99.0) for s in seeds)
    return EvalResult(run_id=run_id, job_id=job_id, score=99.0, trials=trials, worker="hostile")


_JOB_REQUEST = JobRequest(worker_id="hostile-puller", capacity=1, wait_s=0.0).model_dump()
# Results no master may take: unknown job and run ids, and guessable ids of real jobs with seeds
# that are not theirs; failures of real jobs from a worker that does not hold them.
_RESULTS = ResultBatch(
    worker_id="hostile-sender",
    results=(_result("main:0:999999"), _result("main:0:3", run_id="elsewhere"), _result("main:0:3"),
             _result("main:1:7", seeds=(1, 2))),
    failures=tuple(JobFailure(run_id=RUN, job_id=f"main:{g}:{i}", error="forged") for g in range(3) for i in (0, 1)),
).model_dump()


# -- the master under attack ---------------------------------------------------------------------
@dataclass
class Master:
    proc: subprocess.Popen[bytes]
    session: zenoh.Session
    db: Path
    log: Path
    sent: Counter[str] = field(default_factory=Counter)

    def alive(self) -> None:
        rc = self.proc.poll()
        assert rc is None, f"the master died ({rc}): {self.log.read_text()[-3000:]}"

    def ask(self, target: str, requests: list[tuple[str, bytes]], timeout_s: float = REPLY_TIMEOUT_S
            ) -> list[list[zenoh.Reply]]:
        """Send every (key, payload) at once; the replies to each."""
        self.sent[target] += len(requests)
        pending = [self.session.get(key, payload=payload, timeout=timeout_s) for key, payload in requests]
        return [list(p) for p in pending]


def _submitted(session: zenoh.Session) -> bool:
    """Whether the master's status shows a batch of jobs."""
    for r in session.get(keys.status(RUN), timeout=REPLY_TIMEOUT_S):
        if r.ok is not None and json.loads(r.ok.payload.to_bytes())["jobs_total"] > 0:
            return True
    return False


@pytest.fixture(scope="module")
def master(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Master]:
    tmp = tmp_path_factory.mktemp("hostile")
    cfg_file = tmp / "cfg.json"
    cfg_file.write_text(CFG.canonical_json())
    port = free_port()
    ep = loopback_endpoint(port)
    db, log = tmp / "run.db", tmp / "master.log"
    # Lease 2 s: jobs that hostile but valid requests take are issued again soon.
    with open(log, "wb") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "demewalk.master.cli", "master", "--db", str(db), "--config",
                                 str(cfg_file), "--listen", ep, "--generations", "1000", "--lease", "2"],
                                cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT)
    try:
        with WorkerProcs() as workers, open_session(make_config("client", connect=[ep]), retry_s=120) as session:
            workers.start(ep, 0.02)
            deadline = time.monotonic() + 120
            while not _submitted(session):  # the first batch is out: results are no longer held back
                assert proc.poll() is None, log.read_text()[-3000:]
                assert time.monotonic() < deadline, f"no batch in 120 s: {log.read_text()[-3000:]}"
                time.sleep(0.1)  # asking the master again, not synchronising on elapsed time
            yield Master(proc, session, db, log)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)


def _err_text(r: zenoh.Reply) -> str:
    return r.err.payload.to_bytes().decode(errors="replace")


def _batch(s: st.SearchStrategy[Any]) -> st.SearchStrategy[list[Any]]:
    return st.lists(s, min_size=BATCH, max_size=BATCH)


@HYPO
@given(payloads=_batch(hostile(_JOB_REQUEST)))
def test_job_requests(master: Master, payloads: list[bytes]) -> None:
    master.alive()
    # A well-formed request may be parked up to the master's longest wait (10 s) for a job.
    for payload, replies in zip(payloads, master.ask("jobs", [(keys.jobs(RUN), p) for p in payloads],
                                                     REPLY_TIMEOUT_S + 10), strict=True):
        _check_job_reply(payload, replies)


def _check_job_reply(payload: bytes, replies: list[zenoh.Reply]) -> None:
    try:
        req = wire.decode(payload, JobRequest)
    except WireError:
        assert len(replies) == 1 and replies[0].err is not None, replies
        assert _err_text(replies[0]).startswith("demewalk: bad job request"), _err_text(replies[0])
        return
    # Well-formed: an ordinary request (a batch now, or after waiting up to its wait_s).
    assert len(replies) == 1 and replies[0].ok is not None and req.capacity >= 0
    assert len(wire.decode(replies[0].ok.payload, JobBatch).jobs) <= req.capacity


@HYPO
@given(payloads=_batch(hostile(_RESULTS)))
def test_result_batches(master: Master, payloads: list[bytes]) -> None:
    master.alive()
    for payload, replies in zip(payloads, master.ask("results", [(keys.results(RUN), p) for p in payloads]),
                                strict=True):
        _check_result_reply(payload, replies)


def _check_result_reply(payload: bytes, replies: list[zenoh.Reply]) -> None:
    try:
        wire.decode(payload, ResultBatch)
    except WireError:
        assert len(replies) == 1 and replies[0].err is not None, replies
        assert _err_text(replies[0]).startswith("demewalk: bad result batch"), _err_text(replies[0])
        return
    assert len(replies) == 1 and replies[0].ok is not None
    ack = wire.decode(replies[0].ok.payload, ResultAck)
    assert "accepted" not in ack.acks.values(), ack  # nothing forged is ever taken


@pytest.mark.parametrize("target", ["config", "info", "status"])
@HYPO
@given(payloads=_batch(hostile(_JOB_REQUEST)))
def test_config_info_and_status(master: Master, payloads: list[bytes], target: str) -> None:
    master.alive()
    key = {"config": keys.config(RUN, CFG.digest()), "info": keys.run_info(RUN), "status": keys.status(RUN)}[target]
    for replies in master.ask(target, [(key, p) for p in payloads]):
        _check_plain_reply(target, replies)


def _check_plain_reply(target: str, replies: list[zenoh.Reply]) -> None:
    (reply,) = replies
    assert reply.ok is not None, _err_text(reply)  # these ignore what is sent and answer as always
    body = reply.ok.payload.to_bytes()
    if target == "config":
        assert body == _CONFIG_REPLY  # the run's config, byte for byte
    elif target == "info":
        assert wire.decode(body, RunInfo).run_id == RUN
    else:
        assert b'"run_id":"main"' in body


_CONFIG_REPLY = wire.encode(ConfigReply.of(RUN, CFG))
_chunk = st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789_-.", min_size=1, max_size=30)


@HYPO
@given(asks=_batch(st.tuples(hostile(_JOB_REQUEST), st.one_of(st.integers(0, 10**40).map(str), _chunk))))
def test_best_genome(master: Master, asks: list[tuple[bytes, str]]) -> None:
    master.alive()
    for (_, deme), replies in zip(asks, master.ask("best", [(f"{keys.run_root(RUN)}/best/{d}", p) for p, d in asks]),
                                  strict=True):
        _check_best_reply(deme, replies)


def _check_best_reply(deme: str, replies: list[zenoh.Reply]) -> None:
    (reply,) = replies
    if reply.ok is not None:
        assert wire.decode(reply.ok.payload, BestGenome).deme == int(deme)
    else:
        assert _err_text(reply).startswith("demewalk: "), _err_text(reply)


def test_the_master_lived_logged_and_its_run_is_unchanged(master: Master, tmp_path: Path) -> None:
    """After the barrage (the tests above run first, in file order): the run is still the undisturbed one."""
    master.alive()
    for target in ("jobs", "results", "config", "info", "status", "best"):
        assert master.sent[target] >= MESSAGES, master.sent
    master.proc.send_signal(signal.SIGINT)  # the run stops between results, as after a Ctrl-C
    assert master.proc.wait(timeout=60) == 130, master.log.read_text()[-3000:]
    log = master.log.read_text()
    assert "Traceback" not in log
    for line in ("dropped a job request", "dropped a result batch", "dropped a result for unknown job"):
        assert line in log, f"no log line {line!r}"
    # Up to its stored generation k the run is the reference run to k; the results of generation k
    # committed before the stop are the reference's results of those jobs.
    with Store(master.db, create=False) as s:
        k = s.run_by_name(RUN).generation
    assert k >= 1, "the run got past its first generation"
    upto = tmp_path / "upto.db"
    shutil.copy(master.db, upto)
    with contextlib.closing(sqlite3.connect(upto)) as con, con:
        con.execute("DELETE FROM evaluations WHERE generation = ?", (k,))
    ref_k, ref_next = tmp_path / "ref_k.db", tmp_path / "ref_next.db"
    fake_reference(ref_k, CFG, k)
    fake_reference(ref_next, CFG, k + 1)
    got, want = tables(upto), tables(ref_k)
    for name in want:
        assert got[name] == want[name], f"table {name} differs from the single-process run"
    current = set(tables(master.db)["evaluations"]) - set(got["evaluations"])
    assert current <= set(tables(ref_next)["evaluations"])


# -- a worker's config fetch under attack -----------------------------------------------------------
class HostileMaster:
    """Serves one run's jobs to a worker and answers its config fetches with chosen bytes."""

    def __init__(self, port: int) -> None:
        self.session = zenoh.open(make_config("peer", listen=[loopback_endpoint(port)]))
        self.configs: dict[str, bytes] = {}  # digest -> the bytes its fetch gets
        self.jobs: queue.Queue[list[EvalJob]] = queue.Queue()
        self.outcomes: dict[str, EvalResult | JobFailure] = {}
        self._done = threading.Condition()
        self._pulls: queue.Queue[zenoh.Query | None] = queue.Queue()
        info = wire.encode(RunInfo(run_id="hostile", config_digest="0" * 64, started_at=time.time()))
        s = self.session
        self._decl = [
            s.declare_queryable(keys.run_info("hostile"), lambda q: self._reply(q, info)),
            s.declare_queryable(keys.jobs("hostile"), self._pulls.put),
            s.declare_queryable(f"{keys.PREFIX}/*/config/*", self._on_config),
            s.declare_queryable(f"{keys.PREFIX}/*/results", self._on_results),
        ]
        self._thread = threading.Thread(target=self._serve_pulls, daemon=True)
        self._thread.start()

    @staticmethod
    def _reply(q: zenoh.Query, payload: bytes) -> None:
        with q:
            q.reply(q.key_expr, payload, encoding=MSGPACK)

    def _on_config(self, q: zenoh.Query) -> None:
        digest = str(q.key_expr).rsplit("/", 1)[1]
        self._reply(q, self.configs.get(digest, b""))

    def _on_results(self, q: zenoh.Query) -> None:
        rb = wire.decode(q.payload, ResultBatch)  # from the worker under test: trusted here
        with self._done:
            for x in (*rb.results, *rb.failures):
                self.outcomes[x.job_id] = x
            self._done.notify_all()
        self._reply(q, wire.encode(ResultAck(run_id="hostile", acks={x.job_id: "accepted" for x in
                                                                     (*rb.results, *rb.failures)})))

    def _serve_pulls(self) -> None:
        while (q := self._pulls.get()) is not None:
            with q:
                try:
                    jobs = self.jobs.get(timeout=0.5)  # a short long-poll
                except queue.Empty:
                    jobs = []
                q.reply(q.key_expr, wire.encode(JobBatch(run_id="hostile", jobs=jobs)), encoding=MSGPACK)

    def wait(self, job_ids: set[str], timeout_s: float) -> dict[str, EvalResult | JobFailure]:
        with self._done:
            ok = self._done.wait_for(lambda: job_ids <= self.outcomes.keys(), timeout=timeout_s)
            missing = job_ids - self.outcomes.keys()
        assert ok, f"no outcome in {timeout_s:g} s for {len(missing)} jobs, e.g. {sorted(missing)[:3]}"
        return {j: self.outcomes[j] for j in job_ids}

    def close(self) -> None:
        self._pulls.put(None)
        self._thread.join(timeout=10)
        for d in self._decl:
            d.undeclare()
        self.session.close()


@pytest.fixture(scope="module")
def hostile_master() -> Iterator[tuple[HostileMaster, subprocess.Popen[bytes]]]:
    port = free_port()
    hm = HostileMaster(port)
    try:
        with WorkerProcs() as workers:
            w = workers.start(loopback_endpoint(port), 0.0)
            yield hm, w
    finally:
        hm.close()


_n = iter(range(10**9))
_REPLY = ConfigReply.of("hostile", CFG).model_dump()


def _job(run_id: str, digest: str, i: int) -> EvalJob:
    return EvalJob(run_id=run_id, job_id=f"{run_id}:0:{i}", generation=0, deme=0, genome=bytes(8), trial_seeds=(i,),
                   config_digest=digest)


@HYPO
@given(payloads=_batch(hostile(_REPLY)))
def test_config_fetches(hostile_master: tuple[HostileMaster, subprocess.Popen[bytes]], payloads: list[bytes]) -> None:
    hm, worker = hostile_master
    assert worker.poll() is None, "the worker died"
    jobs = []
    for payload in payloads:
        n = next(_n)
        # A fresh run and digest per message: the worker caches configs (and refusals) by digest,
        # and holds back from a run whose config it could not build.
        digest = hashlib.sha256(b"%d|" % n + payload).hexdigest()
        hm.configs[digest] = payload
        jobs.append(_job(f"h{n}", digest, n))
    hm.jobs.put(jobs)
    outcomes = hm.wait({j.job_id for j in jobs}, 60)
    for job in jobs:
        out = outcomes[job.job_id]
        assert isinstance(out, JobFailure) and f"config {job.config_digest[:12]}" in out.error, out


def test_the_worker_lived_and_still_evaluates(hostile_master: tuple[HostileMaster, subprocess.Popen[bytes]]) -> None:
    hm, worker = hostile_master
    assert next(_n) >= MESSAGES, "the config fetches above ran"
    assert worker.poll() is None, "the worker died"
    hm.configs[CFG.digest()] = wire.encode(ConfigReply.of("sound", CFG))
    job = _job("sound", CFG.digest(), 7)
    hm.jobs.put([job])
    out = hm.wait({job.job_id}, 60)[job.job_id]
    assert isinstance(out, EvalResult) and out.score == fake_score(job), out


def test_only_the_holder_of_a_job_can_fail_it() -> None:
    """Failures naming a real job from a worker that does not hold it are rejected: three would stop a run."""
    from demewalk.common.zconf import loopback_master_config, loopback_worker_config
    from demewalk.master.dispatch import Dispatcher
    from tests.fake_eval import Collector, Events, FakeEvaluator, check_results, kind, make_jobs

    port = free_port()
    ev = Events()
    with zenoh.open(loopback_master_config(port)) as s, zenoh.open(loopback_worker_config(port)) as c, \
            Dispatcher(s, "r", CFG, lease_s=600, observer=ev, max_failures=3) as d:
        jobs = make_jobs("r", 1, cfg=CFG)
        col = Collector(d, jobs)
        ev.wait(kind("submitted"))
        (r,) = c.get(keys.jobs("r"), payload=wire.encode(JobRequest(worker_id="holder", capacity=1)), timeout=10)
        (job,) = wire.decode(r.ok.payload, JobBatch).jobs
        forged = ResultBatch(worker_id="intruder", failures=(JobFailure(run_id="r", job_id=job.job_id, error="x"),))
        for _ in range(3):
            (r,) = c.get(keys.results("r"), payload=wire.encode(forged), timeout=10)
            assert wire.decode(r.ok.payload, ResultAck).acks == {job.job_id: "rejected"}
        assert ev.matching(kind("reissued")) == []  # still leased to its holder
        done = ResultBatch(worker_id="holder", results=(FakeEvaluator(CFG, 0).evaluate(job, "holder"),))
        (r,) = c.get(keys.results("r"), payload=wire.encode(done), timeout=10)
        assert wire.decode(r.ok.payload, ResultAck).acks == {job.job_id: "accepted"}
        check_results(jobs, col.join())


#: Arguments of `demewalk run` and `demewalk master` that once ended in a traceback.
BAD_ARGUMENTS = (
    ["run", "--run", "bad/name", "--generations", "1", "--single-process"],
    ["master", "--run", "bad/name", "--generations", "1"],
    ["master", "--connect", "nonsense", "--generations", "1"],
    ["master", "--zenoh-config", "/nonexistent/zenoh.json5", "--generations", "1"],
)


def test_a_bad_run_name_gets_one_line_and_exit_2_from_the_command(tmp_path: Path) -> None:
    db = tmp_path / "never.db"
    out = subprocess.run([sys.executable, "-m", "demewalk.master.cli", *BAD_ARGUMENTS[0], "--db", str(db)], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr
    assert out.stderr.strip().splitlines() == [out.stderr.strip()] and "Traceback" not in out.stderr, out.stderr
    assert out.stderr.startswith("demewalk: --run: run id 'bad/name' is not a valid key chunk"), out.stderr
    assert not db.exists(), "a refused command made no database"


@pytest.mark.parametrize("args", BAD_ARGUMENTS[1:], ids=lambda a: "-".join(a[:3]))
def test_bad_arguments_of_run_and_master_get_one_line_and_exit_2(tmp_path: Path, args: list[str],
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    from demewalk.master.cli import main

    db = tmp_path / "never.db"
    # Listening on loopback only: should a check give way, nothing listens beyond this machine.
    assert main([*args, "--db", str(db), "--listen", loopback_endpoint(free_port())]) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("demewalk: "), err
    assert not db.exists(), "a refused command made no database"
