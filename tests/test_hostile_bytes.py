"""Hostile bytes: random and mutated messages to every queryable of a live master, and to a worker's config fetch.

The master is the real `demewalk master` (a process) running a run with one fake-evaluating worker
process over loopback. Which queryables it has is read from the master itself (its Zenoh admin
space, turned on for this test), so a queryable added to it is fuzzed as soon as it exists. A
hostile client sends each of them at least MESSAGES messages (PLAIN_MESSAGES to the three that read
neither payload nor parameters, PLAIN) drawn by hypothesis: random bytes,
valid msgpack of any shape, valid messages with fields deleted, retyped, added, inflated or of
another protocol version, unknown run and job ids, and truncated frames; each on a selector whose
wildcard chunks and parameters (those the master reads, master/dispatch/queries.py PARAMETERS, and
others) are hypothesis-made strings and numbers, Unicode digits among them. Each must get one
reply: a clear error (one that names the parameter, for a bad value of one the key reads) or the
reply its request asks for. No input may put a traceback in the master's log; the master must stay
up and log what it dropped, and its run must be the run an undisturbed single-process run of the
same config and seed has, row for row. A worker's config fetch is answered by a hostile
master with such bytes: each job it fetched them for must come back failed, and the worker must
live on and still evaluate a job whose config is sound.
"""

from __future__ import annotations

import contextlib
import functools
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
from demewalk.common.messages import PROTOCOL_VERSION, EvalJob, EvalResult, TrialResult
from demewalk.common.protocol import (
    BestGenome,
    ConfigReply,
    HistoryReport,
    JobBatch,
    JobFailure,
    JobRequest,
    ResultAck,
    ResultBatch,
    RunInfo,
)
from demewalk.common.wire import MSGPACK, WireError
from demewalk.common.zconf import free_port, loopback_endpoint, make_config, open_session
from demewalk.master.dispatch.queries import PARAMETERS
from demewalk.master.store import Store
from tests.cluster_helpers import cheap_config, fake_reference, tables
from tests.fake_eval import WorkerProcs, fake_score

ROOT = Path(__file__).resolve().parents[1]
RUN = "main"
MESSAGES = 1000  # per queryable, and to the worker's config fetch
BATCH = 10  # messages per hypothesis example, sent at once (an example costs ~3 ms of hypothesis' own time)
#: The queryables whose answer depends on neither payload nor parameters (only their key, whose
#: wildcard-free pattern leaves nothing to draw there): the run's config, its info and its status.
#: The fuzz still gives each of them PLAIN_MESSAGES hostile payloads and selectors, checked as all.
PLAIN_MESSAGES = 200
PLAIN_BATCH = BATCH * PLAIN_MESSAGES // MESSAGES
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
         b"\x91" * 100_000, msgpack.packb({"protocol": PROTOCOL_VERSION, "worker_id": "w" * (1 << 20)}))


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
    sent: Counter[str] = field(default_factory=Counter)  # messages sent, by the key expression asked

    log_seen: int = 0  # bytes of the log already checked for tracebacks

    def alive(self) -> None:
        rc = self.proc.poll()
        assert rc is None, f"the master died ({rc}): {self.log.read_text()[-3000:]}"

    def no_traceback(self) -> None:
        """No traceback in what the master logged since the last call (it logs before it replies)."""
        with self.log.open("rb") as fh:
            fh.seek(self.log_seen)
            new = fh.read()
        self.log_seen += len(new)
        at = new.find(b"Traceback")
        assert at < 0, new[at:at + 3000].decode(errors="replace")

    def declared(self) -> list[str]:
        """The key expressions of the master's queryables, as its admin space lists them
        (@/<zid>/<mode>/queryable/<key>): the only session here that declares any."""
        found = set()
        for r in self.session.get("@/*/*/queryable/**", timeout=REPLY_TIMEOUT_S):
            if r.ok is not None:
                found.add("/".join(str(r.ok.key_expr).split("/")[4:]))
        return sorted(found)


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
    # The admin space, read only: where the test learns which queryables the master declared.
    zenoh_file = tmp / "zenoh.json5"
    zenoh_file.write_text("{ adminspace: { enabled: true, permissions: { read: true, write: false } } }\n")
    # Lease 2 s: jobs that hostile but valid requests take are issued again soon.
    with open(log, "wb") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "demewalk.master.cli", "master", "--db", str(db), "--config",
                                 str(cfg_file), "--listen", ep, "--generations", "1000", "--lease", "2",
                                 "--zenoh-config", str(zenoh_file)],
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


def _check_plain_reply(key: str, replies: list[zenoh.Reply]) -> None:
    (reply,) = replies
    assert reply.ok is not None, _err_text(reply)  # these ignore what is sent and answer as always
    body = reply.ok.payload.to_bytes()
    if key == keys.config(RUN, CFG.digest()):
        assert body == _CONFIG_REPLY  # the run's config, byte for byte
    elif key == keys.run_info(RUN):
        assert wire.decode(body, RunInfo).run_id == RUN
    else:
        assert b'"run_id":"main"' in body


_CONFIG_REPLY = wire.encode(ConfigReply.of(RUN, CFG))
#: The queryables that answer as always, whatever is sent (_check_plain_reply).
_PLAIN = frozenset({keys.config(RUN, CFG.digest()), keys.run_info(RUN), keys.status(RUN)})


def _check_best_reply(deme: str, replies: list[zenoh.Reply]) -> None:
    (reply,) = replies
    if reply.ok is not None:
        assert deme.isascii() and deme.isdigit(), f"best/{deme} answered"
        assert wire.decode(reply.ok.payload, BestGenome).deme == int(deme)
    else:
        assert _err_text(reply).startswith("demewalk: "), _err_text(reply)


def _batch(s: st.SearchStrategy[Any]) -> st.SearchStrategy[list[Any]]:
    return st.lists(s, min_size=BATCH, max_size=BATCH)


@pytest.fixture(scope="module")
def declared(master: Master) -> list[str]:
    """What the master serves, read from the master; checked only to be a reading of it at all."""
    found = master.declared()
    assert keys.status(RUN) in found and keys.jobs(RUN) in found, found
    assert not [k for k in _PLAIN if _reads(k)], "a key of _PLAIN reads parameters: fuzz it with MESSAGES"
    return found


# -- selectors: the key's wildcard chunks and its parameters ----------------------------------------
#: Digits that are not a number's ASCII digits: "²".isdigit() holds and int("²") fails; int("١٢")
#: is 12; and the other spellings a parser might let through.
_ODD_NUMBERS = ("²", "¹⁰", "١٢", "٣", "𝟙", "１", "Ⅻ", "½", "", " 1", "1 ", "+1", "-1", "-0", "1_000", "0x1f", "1e3",
                "1.0", "007", str(2**63 - 1), str(2**63), "9" * 40)
_numbers = st.one_of(
    st.integers(-(10**30), 10**30).map(str),
    st.text(alphabet=st.characters(categories=("Nd", "No", "Nl")), min_size=1, max_size=5),  # any script's digits
    st.sampled_from(_ODD_NUMBERS),
)
#: What a parameter's value may hold and still be one value (";" separates parameters).
_text = st.text(alphabet=st.characters(exclude_categories=("Cs", "Cc"), exclude_characters=";"), max_size=12)
_name = st.text(alphabet=st.characters(exclude_categories=("Cs", "Cc"), exclude_characters=";="), min_size=1,
                max_size=8)


def _valid_key(key: str) -> bool:
    try:
        zenoh.KeyExpr(key)
    except zenoh.ZError:
        return False
    return True


#: A chunk in place of a wildcard: numbers of every spelling, or any text a key chunk may hold.
_chunk = st.one_of(_numbers, st.text(alphabet=st.characters(exclude_categories=("Cs", "Cc"),
                                                            exclude_characters="/*$?#"), min_size=1, max_size=12))


@dataclass(frozen=True)
class Ask:
    """One message to a declared key: the key with its wildcards filled, parameters, payload."""

    pattern: str
    key: str
    params: dict[str, str]
    payload: bytes

    @property
    def selector(self) -> str:
        return f"{self.key}?{';'.join(f'{k}={v}' for k, v in self.params.items())}" if self.params else self.key


def _suffix(pattern: str) -> str:
    """The key after the run's root ("history", "best/*"), or the whole key outside it."""
    return pattern.removeprefix(keys.run_root(RUN) + "/")


def _reads(pattern: str) -> dict[str, str]:
    """The parameters the master reads on this key (its own table)."""
    return PARAMETERS.get(_suffix(pattern), {})


@functools.cache
def _asks(pattern: str) -> st.SearchStrategy[Ask]:
    base = _RESULTS if pattern == keys.results(RUN) else _JOB_REQUEST
    chunks = pattern.split("/")
    filled = st.tuples(*(_chunk if c in ("*", "**", "$*") else st.just(c) for c in chunks)).map("/".join)
    read = sorted(_reads(pattern))
    names = st.one_of(st.sampled_from(read), _name) if read else _name
    params = st.dictionaries(names, st.one_of(_numbers, _text), max_size=3)
    return st.builds(Ask, st.just(pattern), filled.filter(_valid_key), params, hostile(base))


@HYPO
@given(data=st.data())
def test_every_queryable_the_master_declared(master: Master, declared: list[str], data: st.DataObject) -> None:
    master.alive()
    asks = [data.draw(_asks(p), label=p) for p in declared for _ in range(PLAIN_BATCH if p in _PLAIN else BATCH)]
    # A well-formed job request may be parked up to the master's longest wait (10 s) for a job.
    pending = [master.session.get(a.selector, payload=a.payload, timeout=REPLY_TIMEOUT_S + 10) for a in asks]
    for a, p in zip(asks, pending, strict=True):
        master.sent[a.pattern] += 1
        _check_reply(a, list(p))
    master.no_traceback()


def _check_reply(a: Ask, replies: list[zenoh.Reply]) -> None:
    assert len(replies) == 1, (a.selector, replies)
    (reply,) = replies
    if reply.err is not None:
        assert _err_text(reply).startswith("demewalk: "), _err_text(reply)
    bad = [n for n in _reads(a.pattern) if n in a.params and not _good_value(a.pattern, n, a.params[n])]
    if bad:  # a bad value of a parameter the key reads: one error, naming it
        assert reply.err is not None and f"parameter {bad[0]}=" in _err_text(reply), (a.selector, _err_text(reply))
        return
    if a.pattern == keys.jobs(RUN):
        _check_job_reply(a.payload, replies)
    elif a.pattern == keys.results(RUN):
        _check_result_reply(a.payload, replies)
    elif a.pattern in _PLAIN:
        _check_plain_reply(a.pattern, replies)  # these ignore payload and parameters and answer as always
    elif a.pattern == keys.best_all(RUN):
        _check_best_reply(a.key.rsplit("/", 1)[1], replies)
    elif a.pattern == keys.history(RUN):
        assert reply.ok is not None, (a.selector, _err_text(reply))
        report = HistoryReport.model_validate_json(reply.ok.payload.to_bytes())
        assert report.since == int(a.params.get("since", "0"))
    # Any other (a queryable this test does not know yet) is held to what all are held to above:
    # one reply, an error in our words, and no traceback.


def _good_value(pattern: str, name: str, value: str) -> bool:
    """Whether value is good for that parameter of that key: the one the master reads is a
    generation number, ASCII digits only, within SQLite's integers."""
    assert (_suffix(pattern), name) == ("history", "since"), f"no rule here for {pattern}?{name}: add one"
    return value.isascii() and value.isdigit() and int(value) <= 2**63 - 1


def test_the_master_lived_logged_and_its_run_is_unchanged(master: Master, tmp_path: Path) -> None:
    """After the barrage (the tests above run first, in file order): the run is still the undisturbed one."""
    master.alive()
    for key in master.declared():  # every queryable the master has, asked again now
        assert master.sent[key] >= (PLAIN_MESSAGES if key in _PLAIN else MESSAGES), (key, master.sent)
    # One of each kind the log must name, sent on purpose: whether the draws above held one is chance.
    for key, payload in ((keys.jobs(RUN), b"\xc1"), (keys.results(RUN), b"\xc1"),
                         (keys.results(RUN), _packb(_RESULTS))):
        (reply,) = master.session.get(key, payload=payload, timeout=REPLY_TIMEOUT_S)
        assert reply.ok is not None or _err_text(reply).startswith("demewalk: bad "), _err_text(reply)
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
    assert out.stderr.startswith("demewalk run: --run: run id 'bad/name' is not a valid key chunk"), out.stderr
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
    assert len(lines) == 1 and lines[0].startswith(f"demewalk {args[0]}: "), err
    assert not db.exists(), "a refused command made no database"
