"""A cluster of separate hosts (network namespaces on one bridge) whose links fail, lose and lag.

The router, the master (the real `demewalk master`) and two workers each live in a namespace of
their own with their own address and talk only across the bridge. The workers evaluate with the
fake evaluator (tests/fake_eval.py): what is under test is the transport, not the physics. Every
run must finish with every table of its file equal to an undisturbed single-process run of the
same config and seed. What happened is asserted from the master's dispatcher events.
"""

from __future__ import annotations

import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from demewalk.common.genome import GenomeLayout
from tests.cluster_helpers import cheap_config, fake_reference, tables
from tests.helpers import require
from tests.netns_helpers import LEASE_S, PORT, Cluster, Hosts, relay_stats, unavailable, wait_for


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    why = unavailable()
    # Skipped only off CI; .ci/run installs iproute2 and nftables, so there a missing tool is a failure.
    require(why is None, f"network namespaces ({why})")
    with Hosts(["router", "master", "w1", "w2"]) as h:
        yield h


def _reference(tmp: Path, generations: int) -> dict[str, list[tuple[object, ...]]]:
    ref = tmp / "reference.db"
    fake_reference(ref, cheap_config(), generations)
    return tables(ref)


def _in_flight(c: Cluster, worker: str) -> set[str]:
    """Jobs leased to `worker` and not yet accepted from anyone, by the events so far."""
    held: set[str] = set()
    for e in c.ev():
        if e.kind == "leased" and worker in e.worker:
            held.add(e.job_id)
        elif e.kind == "accepted":
            held.discard(e.job_id)
    return held


def test_cut_links_and_a_killed_router(hosts: Hosts, tmp_path: Path) -> None:
    generations = 3
    c = Cluster(hosts, tmp_path, generations)
    c.start_router()
    c.start_master()
    c.start_worker("w1", delay_s=1.0)  # slow, so that it is evaluating when its link goes
    c.start_worker("w2")
    wait_for(lambda: c.master_alive() and c.count("accepted") >= 3, 120, "the first results", tmp_path)

    # 1. w1's cable pulled while it holds a job, for longer than the lease, then plugged back.
    n_leased = c.count("leased", c.tag("w1"))
    wait_for(lambda: c.master_alive() and c.count("leased", c.tag("w1")) > n_leased, 30, "a lease to w1", tmp_path)
    hosts.cut("w1")
    t_cut = time.time()
    held = _in_flight(c, c.tag("w1"))
    assert held, "w1 held a job when its link went down"

    def reissued() -> bool:
        ids = {e.job_id for e in c.ev() if e.kind == "reissued" and e.t >= t_cut}
        return c.master_alive() and held <= ids

    wait_for(reissued, 4 * LEASE_S + 10, "the re-issue of w1's jobs", tmp_path)
    c.hold(t_cut + LEASE_S + 1.0 - time.time())
    hosts.mend("w1")
    t_mend = time.time()

    def late_dropped() -> bool:
        return c.master_alive() and any(
            e.kind in ("duplicate", "dropped") and e.job_id in held and c.tag("w1") in e.worker and e.t >= t_mend
            for e in c.ev())

    wait_for(late_dropped, 90, "w1's late results, dropped", tmp_path)

    # 2. The master's cable pulled for 20 s with jobs out, then plugged back: the run goes on.
    n_accepted = c.count("accepted")
    wait_for(lambda: c.master_alive() and c.count("accepted") > n_accepted, 30, "more results", tmp_path)
    hosts.cut("master")
    c.hold(20.0)
    hosts.mend("master")
    t_back = time.time()
    wait_for(lambda: c.master_alive() and c.count("accepted", after=t_back) >= 3, 120,
             "results after the master's link came back", tmp_path)

    # 3. The router killed and restarted.
    assert c.router is not None
    c.router.send_signal(signal.SIGKILL)
    c.router.wait(timeout=20)
    t_restart = time.time()
    c.start_router()
    wait_for(lambda: c.master_alive() and c.count("accepted", after=t_restart) >= 3, 120,
             "results after the router's restart", tmp_path)
    for w in ("w1", "w2"):  # the workers waited through both outages and came back by themselves
        assert c.workers[w].poll() is None, f"{w} is still running"
    c.finish(300)

    events = c.ev()
    for w in ("w1", "w2"):
        assert c.count("accepted", c.tag(w), after=t_back) > 0, f"{w} served after the master's link came back"
        assert c.count("worker-joined", c.tag(w), after=t_restart) > 0, f"{w} rejoined through the new router"
    # The cut worker's jobs were re-issued at the lease (its token could not go: its zenoh session
    # outlived the cut), each was accepted once, from the other worker, and never from w1 after the cut.
    for job in held:
        re = [e for e in events if e.kind == "reissued" and e.job_id == job and e.t >= t_cut]
        assert re and re[0].detail == "lease-expired", re
        acc = [e for e in events if e.kind == "accepted" and e.job_id == job]
        assert len(acc) == 1 and c.tag("w1") not in acc[0].worker, acc
    assert_every_table(c.db, _reference(tmp_path, generations))


def assert_every_table(db: Path, reference: dict[str, list[tuple[object, ...]]]) -> None:
    """Every table equal to the reference's, table by table so that a failure names its table."""
    got = tables(db)
    assert sorted(got) == sorted(reference)
    for name in reference:
        assert got[name] == reference[name], f"table {name} differs from the single-process run"
    assert len(got["evaluations"]) >= 30 and got["migrations"], "a run that did something"


#: The lossy run: long enough that each worker must deliver results through its fault.
LOSSY_GENERATIONS = 5
#: Results of each worker the lossy run must accept at the least: w1's came through 20 % loss,
#: w2's through 1 Mbit/s and 100 ms each way (a generation is 30 jobs; an even share is 75 each).
MIN_RESULTS = {"w1": 10, "w2": 10}
DELAY_MS = 100


def test_a_lossy_link_and_a_slow_one(hosts: Hosts, tmp_path: Path) -> None:
    c = Cluster(hosts, tmp_path, LOSSY_GENERATIONS)
    hosts.lose("w1", 20)  # 20 % of w1's packets dropped, each way
    hosts.shape("w2", 1000)  # w2's link: 1 Mbit/s each way (tc: "1Mbit") ...
    relay = f"127.0.0.1:{PORT}"  # ... and 100 ms more each way, through a relay on w2 in front of its link
    relay_log = tmp_path / "relay.log"
    relay_proc = hosts.spawn("w2", [sys.executable, "-m", "tests.netns_helpers", "relay", "--listen", relay, "--to",
                                    f"{hosts['router'].address}:{PORT}", "--delay-ms", str(DELAY_MS),
                                    "--max-s", "900"], relay_log)
    wait_for(lambda: b"relay ready" in relay_log.read_bytes(), 60, "the relay", tmp_path)
    c.start_router()
    c.start_worker("w1")
    c.start_worker("w2", connect=f"tcp/{relay}")
    # Both workers' tokens are at the router before the master starts, so before its first batch:
    # a worker slow to connect through its fault cannot sit out a run that ends without it.
    probe_log = tmp_path / "tokens.log"
    probe = hosts.spawn("master", [sys.executable, "-m", "tests.netns_helpers", "tokens", "--connect", c.router_ep,
                                   "--count", "2", "--timeout-s", "180"], probe_log)
    assert probe.wait(timeout=240) == 0, f"both workers joined: {probe_log.read_text()[-3000:]}"
    tokens = probe_log.read_text()
    assert all(c.tag(w) in tokens for w in ("w1", "w2")), tokens
    c.start_master()
    c.finish(600)

    for w in ("w1", "w2"):  # w2 can only have come through the relay: it knows no other way to the router
        assert c.count("worker-joined", c.tag(w)) > 0, f"{w} joined"
        got = c.count("accepted", c.tag(w))
        assert got >= MIN_RESULTS[w], f"{w} delivered {got} results, fewer than {MIN_RESULTS[w]}"
    assert hosts.lost("w1") > 0, "packets were lost on w1's link"

    # The slow link was slow: the shaper held packets back on their way to w2 (where the jobs go),
    # and the relay held every chunk at least its delay, each way.
    relay_proc.send_signal(signal.SIGTERM)
    assert relay_proc.wait(timeout=30) == 0, relay_log.read_text()[-2000:]
    stats = relay_stats(relay_log)
    shaped = hosts.shaper_counts("w2")
    assert shaped["host"].rate == shaped["bridge"].rate == "1Mbit", shaped
    assert shaped["bridge"].overlimits > 0, f"the rate limit held nothing back: {shaped}"
    for way, end in (("up", "host"), ("down", "bridge")):
        assert stats[way]["min_hold_s"] >= DELAY_MS / 1000, f"relay {way}: {stats}"
        # Everything the relay moved crossed the shaped link (tc counts the frames, headers and all).
        assert 0 < stats[way]["bytes"] <= shaped[end].bytes, (way, stats, shaped)
    # Each job leased to w2 carried its genome down through the relay.
    cfg = cheap_config()
    genome_bytes = 4 * GenomeLayout.from_config(cfg.trajectory, cfg.network).n_weights
    assert stats["down"]["bytes"] >= c.count("leased", c.tag("w2")) * genome_bytes, stats
    assert_every_table(c.db, _reference(tmp_path, LOSSY_GENERATIONS))
