"""TLS, mTLS, users/passwords and the access-control list of deploy/zenoh/router-tls.json5.

A router on 127.0.0.1 runs the shipped router-tls.json5 itself (only its /etc/demewalk paths are
pointed at a tmp dir), with certificates from deploy/zenoh/make-certs.sh and the users of
users.txt.example. Clients are built from the shipped client-tls.json5 with a role's user,
password and certificate. The master side is a real Dispatcher, so what is allowed is the real
protocol (keys from common/keys.py); a client without good credentials is refused at zenoh.open,
and what the ACL denies gets no reply at all (a get with no route ends at once, so the short
timeout only bounds a failure), each beside a positive control that the same get gets through.
"""

from __future__ import annotations

import json
import os
import select
import shutil
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh
from fake_eval import CFG, Collector, Events, WorkerProcs, check_results, kind, make_jobs

from demewalk.common import keys, wire
from demewalk.common.protocol import BestGenome, ConfigReply, JobBatch, JobRequest, ResultAck, ResultBatch
from demewalk.common.zconf import free_port, make_config
from demewalk.master.dispatch import Dispatcher
from demewalk.master.status_client import fetch_best, fetch_status, list_runs

ROOT = Path(__file__).resolve().parents[1]
ZENOH_DIR = ROOT / "deploy" / "zenoh"
ETC = "/etc/demewalk/"  # where the shipped configs expect certificates and users.txt
ABSENT_S = 2.0  # get timeout when a reply must not come
GENOME = b"\x00\x00\x80?" * 4

PASSWORDS: dict[str, str] = dict(
    line.split(":", 1) for line in (ZENOH_DIR / "users.txt.example").read_text().splitlines() if line
)


def _set(conf: zenoh.Config, key: str, value: Any) -> None:
    conf.insert_json5(key, json.dumps(value))


def _deployed(src: Path, dest: Path, etc: Path) -> Path:
    """src with its /etc/demewalk/ paths moved under etc, written to dest."""
    text = src.read_text()
    assert ETC in text, f"{src.name} names no {ETC} path: update this test"
    dest.write_text(text.replace(ETC, f"{etc}/"))
    return dest


@dataclass(frozen=True)
class Site:
    """The running TLS router and what a client needs to reach it."""

    endpoint: str
    port: int
    etc: Path  # holds tls/ (make-certs.sh output) and users.txt, as /etc/demewalk would
    client_file: Path  # client-tls.json5, its paths under etc

    def client(
        self, user: str | None, *, password: str | None = None, cert: str | None = "", ca: bool = True
    ) -> zenoh.Config:
        """client-tls.json5 as user (None: no user/password) with cert's pair ("": the user's; None: none)."""
        conf = make_config("client", connect=[self.endpoint], config_file=self.client_file)
        _set(conf, "transport/auth/usrpwd/user", user)
        _set(conf, "transport/auth/usrpwd/password", PASSWORDS.get(user or "") if password is None else password)
        tls = self.etc / "tls"
        pair = user if cert == "" else cert
        _set(conf, "transport/link/tls/connect_private_key", f"{tls}/{pair}.key" if pair else None)
        _set(conf, "transport/link/tls/connect_certificate", f"{tls}/{pair}.pem" if pair else None)
        _set(conf, "transport/link/tls/enable_mtls", bool(pair))
        if not ca:
            _set(conf, "transport/link/tls/root_ca_certificate", None)
        return conf


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Site]:
    etc = tmp_path_factory.mktemp("etc-demewalk")
    subprocess.run(["sh", str(ZENOH_DIR / "make-certs.sh"), str(etc / "tls")], check=True, timeout=60,
                   capture_output=True)
    shutil.copy(ZENOH_DIR / "users.txt.example", etc / "users.txt")
    router_file = _deployed(ZENOH_DIR / "router-tls.json5", etc / "router.json5", etc)
    client_file = _deployed(ZENOH_DIR / "client-tls.json5", etc / "client.json5", etc)
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    with zenoh.open(make_config("router", listen=[endpoint], config_file=router_file)):
        yield Site(endpoint, port, etc, client_file)


@contextmanager
def served(site: Site, run: str) -> Iterator[tuple[Dispatcher, Events]]:
    """A master (user master) serving run with a real Dispatcher; its best genome of deme 0 is GENOME."""

    def best(deme: int) -> BestGenome | None:
        return BestGenome(run_id=run, deme=deme, generation=3, score=1.5, genome=GENOME) if deme == 0 else None

    ev = Events()
    with zenoh.open(site.client("master")) as s, \
            Dispatcher(s, run, CFG, lease_s=60, best_fn=best, observer=ev, early_hold_s=0) as d:
        _barrier(s, keys.run_info(run))
        yield d, ev


def _barrier(session: zenoh.Session, key: str) -> None:
    """A get through the router: it ends after the router handled what this session sent before it."""
    list(session.get(key, timeout=10))


def _replies(session: zenoh.Session, key: str, payload: bytes | None = None) -> list[bytes | str]:
    """Every reply to a get: ok payloads as bytes, errors as 'error: ...' text."""
    out: list[bytes | str] = []
    for r in session.get(key, payload=payload, timeout=ABSENT_S):
        out.append(r.ok.payload.to_bytes() if r.ok is not None else f"error: {r.err.payload.to_bytes()!r}")
    return out


def _one(session: zenoh.Session, key: str, payload: bytes | None = None) -> bytes:
    got = _replies(session, key, payload)
    assert len(got) == 1 and isinstance(got[0], bytes), f"{key}: {got}"
    return got[0]


def _job_request(worker: str) -> bytes:
    return wire.encode(JobRequest(worker_id=worker, capacity=1, wait_s=0))


# -- (a) the status role reads what the master serves ----------------------------------------------
def test_status_role_reads_status_best_and_runs_of_the_master(site: Site) -> None:
    run = "acl-status"
    with served(site, run), zenoh.open(site.client("status")) as st:
        assert run in [i.run_id for i in list_runs(st)]
        rep = fetch_status(st, run)
        assert (rep.run_id, rep.config_digest) == (run, CFG.digest())
        best = fetch_best(st, run, 0)
        assert (best.run_id, best.genome, best.score) == (run, GENOME, 1.5)


@pytest.mark.parametrize(("role", "allowed"), [("master", True), ("worker", False), ("status", False)])
def test_only_the_master_role_can_serve_the_status_key(site: Site, role: str, allowed: bool) -> None:
    key = keys.status(f"acl-serve-{role}")

    def answer(q: zenoh.Query) -> None:
        with q:
            q.reply(key, b"served by " + role.encode())

    control = keys.status(f"acl-serve-control-{role}")

    def answer_control(q: zenoh.Query) -> None:
        with q:
            q.reply(control, b"served by master")

    with zenoh.open(site.client(role)) as server, zenoh.open(site.client("master")) as master, \
            zenoh.open(site.client("status")) as st:
        assert server.info.routers_zid(), f"the {role} session is connected to the router"
        server.declare_queryable(key, answer)
        master.declare_queryable(control, answer_control)
        _barrier(server, key)  # the router has the declaration (or has dropped it)
        _barrier(master, control)
        got = _replies(st, key)
        # the positive control, same router and client, same moment: a master-role queryable is reached
        assert _replies(st, control) == [b"served by master"]
    assert got == ([b"served by " + role.encode()] if allowed else []), got


# -- (b) no credentials, no access -----------------------------------------------------------------
BAD_CLIENTS: dict[str, dict[str, Any]] = {
    "no user/password": {"user": None, "cert": "status"},
    "no client certificate": {"user": "status", "cert": None},
    "wrong password": {"user": "status", "password": PASSWORDS["worker"]},
    "unknown user": {"user": "guest", "password": "guest", "cert": "status"},
    "router not trusted (no CA)": {"user": "status", "ca": False},
}


@pytest.mark.parametrize("case", [*BAD_CLIENTS, "plain tcp"])
def test_clients_without_credentials_are_refused_at_open(site: Site, case: str) -> None:
    run = "acl-anon"
    if case == "plain tcp":
        conf = make_config("client", connect=[f"tcp/127.0.0.1:{site.port}"])
    else:
        conf = site.client(**BAD_CLIENTS[case])
    with served(site, run):
        # The positive control: the same router lets the well-configured status client in, now.
        with zenoh.open(site.client("status")) as good:
            assert fetch_status(good, run).run_id == run
        err = _refused_at_open(conf)
    # A client's open fails when no router would have it (zenoh.md (d)): the refusal, not a
    # session that got in and merely heard nothing back.
    assert "Unable to connect" in str(err) and str(site.port) in str(err), f"{case}: {err}"


def _refused_at_open(conf: zenoh.Config) -> zenoh.ZError:
    """The Zenoh error of zenoh.open(conf); a failure if the session opens."""
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as err:
        return err
    session.close()
    pytest.fail("the router accepted the session", pytrace=False)


# -- (c) each role only its keys -------------------------------------------------------------------
def test_worker_role_pulls_jobs_and_config_but_cannot_read_status(site: Site) -> None:
    run, wid = "acl-worker", "acl-w1"
    with served(site, run) as (d, ev), zenoh.open(site.client("worker")) as w:
        reply = wire.decode(_one(w, keys.config(run, d.digest)), ConfigReply)
        assert reply.config().digest() == CFG.digest()
        assert wire.decode(_one(w, keys.jobs(run), _job_request(wid)), JobBatch) == JobBatch(run_id=run)
        ack = wire.decode(_one(w, keys.results(run), wire.encode(ResultBatch(worker_id=wid))), ResultAck)
        assert ack == ResultAck(run_id=run)
        assert run in [i.run_id for i in list_runs(w)]
        with w.liveliness().declare_token(keys.worker_token(wid)):
            ev.wait(kind("worker-joined", worker=wid), timeout_s=15)

        assert _replies(w, keys.status(run)) == []
        assert _replies(w, keys.best(run, 0)) == []
        # the positive control: the same master answers both keys to the status role, now
        with zenoh.open(site.client("status")) as st:
            assert fetch_status(st, run).run_id == run
            assert fetch_best(st, run, 0).genome == GENOME


def test_status_role_cannot_pull_jobs_fetch_config_or_announce_a_worker(site: Site) -> None:
    run, sid, wid = "acl-nojobs", "acl-s1", "acl-w2"
    with served(site, run) as (d, ev), zenoh.open(site.client("status")) as st, \
            zenoh.open(site.client("worker")) as w:
        assert _replies(st, keys.jobs(run), _job_request(sid)) == []
        assert _replies(st, keys.results(run), wire.encode(ResultBatch(worker_id=sid))) == []
        assert _replies(st, keys.config(run, d.digest)) == []
        # the positive control: the same master answers the same three gets to the worker role, now
        assert wire.decode(_one(w, keys.jobs(run), _job_request(wid)), JobBatch) == JobBatch(run_id=run)
        ack = wire.decode(_one(w, keys.results(run), wire.encode(ResultBatch(worker_id=wid))), ResultAck)
        assert ack == ResultAck(run_id=run)
        assert wire.decode(_one(w, keys.config(run, d.digest)), ConfigReply).config().digest() == CFG.digest()
        with st.liveliness().declare_token(keys.worker_token(sid)), \
                w.liveliness().declare_token(keys.worker_token(wid)):
            fetch_status(st, run)  # a round trip after the declaration on the same link: the router has seen it
            ev.wait(kind("worker-joined", worker=wid), timeout_s=15)  # the master has seen the worker role's
            # a get ends when every route has answered, so this timeout only bounds a failure
            alive = [str(r.ok.key_expr) for r in d.session.liveliness().get(keys.workers_all(), timeout=10.0)
                     if r.ok is not None]
        assert keys.worker_token(sid) not in alive, alive
        assert keys.worker_token(wid) in alive, f"the worker role's token is seen: {alive}"
        assert ev.matching(kind("worker-joined", worker=sid)) == []
        assert d.stats().jobs_total == 0


# -- end to end: a worker process on client-tls.json5 ---------------------------------------------
def test_worker_process_with_client_tls_config_evaluates_a_batch(site: Site, tmp_path: Path) -> None:
    """`python -m demewalk.worker.service --zenoh-config` with the shipped client file (user worker, its cert)."""
    run = "acl-e2e"
    jobs = make_jobs(run, 12)
    with served(site, run) as (d, ev), WorkerProcs() as procs:
        procs.start(site.endpoint, 0.0, 1, "--zenoh-config", str(site.client_file))
        ev.wait(kind("worker-joined"), timeout_s=30)
        check_results(jobs, Collector(d, jobs).join(timeout_s=60))


# -- the Python router on the same config (deploy/zenoh/README.md) --------------------------------
def test_python_router_serves_the_tls_config(site: Site) -> None:
    """`python -m demewalk.master.router --zenoh-config router-tls.json5 --listen tls/...`: TLS, users, mTLS."""
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    cmd = [sys.executable, "-m", "demewalk.master.router", "--zenoh-config", str(site.etc / "router.json5"),
           "--listen", endpoint]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], 30)
        line = proc.stdout.readline() if ready else ""
        assert json.loads(line or "{}").get("router") == "ready", f"no ready line: {line!r}"
        other = Site(endpoint, port, site.etc, site.client_file)
        with zenoh.open(other.client("status")) as st:
            assert st.info.routers_zid(), "connected without a router?"
        with pytest.raises(zenoh.ZError):
            zenoh.open(other.client("status", cert=None))
        with pytest.raises(zenoh.ZError):
            zenoh.open(make_config("client", connect=[f"tcp/127.0.0.1:{port}"]))
    finally:
        proc.terminate()
        assert proc.wait(timeout=20) == 0
