"""Shared pre-walks: the master's book as plain code, snapshots moved between worlds, and runs over
real Zenoh with real physics in which a pre-walk's claimant is killed or its bytes are damaged.

Whatever happens to a shared pre-walk, every result is the one a single process computes alone.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import zlib
from pathlib import Path

import pytest
import zenoh
from fake_eval import CFG, make_jobs

from demewalk.common import keys, wire
from demewalk.common.config import RunConfig, apply_overrides
from demewalk.common.genome import GenomeLayout
from demewalk.common.messages import EvalJob
from demewalk.common.protocol import (
    JobBatch,
    JobRequest,
    PrewalkAck,
    PrewalkReply,
    PrewalkRequest,
    PrewalkSnapshot,
    snapshot_digest,
)
from demewalk.common.seeding import trial_seeds
from demewalk.common.zconf import free_port, loopback_endpoint, loopback_master_config, loopback_worker_config
from demewalk.master.dispatch import Dispatcher
from demewalk.master.dispatch.prewalks import PrewalkBook
from demewalk.worker.shared_prewalks import SharedPrewalks
from demewalk.worker.simulate import local_workers
from demewalk.worker.trial import TrialRunner
from tests.cluster_helpers import cheap_config

ROOT = Path(__file__).resolve().parents[1]
DIGEST = "d" * 64
ROBOT = "r" * 64


def _snap(seed: int, digest: str = DIGEST, robot: str = ROBOT, bullet: bytes = b"bullet", extra: bytes = b"npy",
          worker: str = "w") -> PrewalkSnapshot:
    return PrewalkSnapshot(run_id="r", config_digest=digest, robot_sha256=robot, seed=seed, attempt=0, fell=False,
                           bullet_z=zlib.compress(bullet), extra=extra,
                           digest=snapshot_digest(digest, robot, seed, 0, False, bullet, extra), worker_id=worker)


# -- the book ------------------------------------------------------------------------------------
def test_askers_share_out_the_claims_one_at_a_time_and_then_get_the_bytes() -> None:
    book = PrewalkBook(DIGEST, ROBOT, claim_s=5.0)
    book.expect({1, 2, 3})
    a = book.ask("A", [1, 2, 3], now=0.0)
    assert a.compute == (1,) and a.pending == (2, 3) and not a.ready
    b = book.ask("B", [1, 2, 3], now=0.1)
    assert b.compute == (2,) and b.pending == (1, 3)
    again = book.ask("A", [1, 3], now=0.2)
    assert again.compute == (1,) and again.pending == (3,), "a claim is kept by its holder, and is its one"
    assert book.offer("A", _snap(1)) == ("stored", "")
    b = book.ask("B", [1, 2, 3], now=0.3)
    assert [s.seed for s in b.ready] == [1] and b.compute == (2,) and b.pending == (3,)
    assert book.offer("B", _snap(1)) == ("known", "")  # a second copy is not kept twice
    assert book.stats.stored == 1 and book.stats.claimed == 2 and book.stats.served == 1


def test_a_claim_ends_when_its_worker_leaves_or_its_time_runs_out() -> None:
    book = PrewalkBook(DIGEST, ROBOT, claim_s=5.0)
    book.expect({1, 2})
    book.ask("A", [1], now=0.0)
    book.ask("A", [2], now=0.0)
    assert book.worker_left("A") == (1, 2)
    assert book.ask("B", [1], now=0.1).compute == (1,)
    assert book.ask("C", [1], now=5.0).pending == (1,)  # B's claim holds until 5.1
    assert book.ask("C", [1], now=5.2).compute == (1,)
    assert book.claimed_by(1) == "C"


@pytest.mark.parametrize("what", ["config", "robot", "bytes", "extra", "seed", "unexpected"])
def test_a_foreign_or_damaged_snapshot_is_refused_and_never_served(what: str) -> None:
    book = PrewalkBook(DIGEST, ROBOT)
    book.expect({7})
    good = _snap(7)
    bad = {
        "config": _snap(7, digest="e" * 64),
        "robot": _snap(7, robot="f" * 64),
        "bytes": good.model_copy(update={"bullet_z": zlib.compress(b"bullEt")}),
        "extra": good.model_copy(update={"extra": b"npY"}),
        "seed": good.model_copy(update={"seed": 8}),  # another condition's bytes under this seed's digest
        "unexpected": _snap(99),
    }[what]
    book.expect({7, 8} if what == "seed" else {7})
    status, reason = book.offer("evil", bad)
    assert status == "rejected" and reason, reason
    assert not book.has(bad.seed)
    assert book.ask("A", [bad.seed], now=0.0).compute == (bad.seed,)


def test_a_sound_snapshot_of_the_batch_before_is_dropped_as_late_not_refused() -> None:
    """A worker may finish a pre-walk after its batch ended (its lease ran out, or a check's other
    copy settled the job): dropped without a warning; a seed of no batch is still refused."""
    book = PrewalkBook(DIGEST, ROBOT)
    book.expect({7})
    book.expect({8})
    assert book.offer("slow", _snap(7))[0] == "late" and not book.has(7)
    assert (book.stats.late, book.stats.rejected) == (1, 0)
    assert book.offer("evil", _snap(99))[0] == "rejected"
    book.expect({9})  # two batches on, a seed of the first is no batch's
    assert book.offer("slow", _snap(7))[0] == "rejected"


@pytest.mark.parametrize("order", ["foreseen first", "batch first"])
def test_a_hinted_seed_the_next_generation_did_not_need_is_late_not_refused(order: str) -> None:
    """An idle worker hinted a foreseen seed that the next generation then did not need (its demes came
    out otherwise) offers it after that generation began: dropped as late, whichever of the engine's
    two calls came first; a generation later it is refused like any seed of no batch."""
    book = PrewalkBook(DIGEST, ROBOT)
    book.expect({7})
    book.expect({8, 9}, foreseen=True)
    assert book.hint("idle", 2, now=0.0) == (8, 9)
    calls = [lambda: book.expect({10}, foreseen=True), lambda: book.expect({8})]
    for call in calls if order == "foreseen first" else calls[::-1]:
        call()
    assert book.offer("idle", _snap(9))[0] == "late" and not book.has(9)
    assert book.offer("idle", _snap(8))[0] == "stored"
    assert (book.stats.late, book.stats.rejected) == (1, 0)
    book.expect({11}, foreseen=True)
    book.expect({10})
    book.expect({12}, foreseen=True)
    book.expect({11})
    assert book.offer("idle", _snap(9))[0] == "rejected"


def test_truncated_or_oversized_compressed_bytes_are_refused() -> None:
    book = PrewalkBook(DIGEST, ROBOT)
    book.expect({7})
    good = _snap(7)
    assert book.offer("x", good.model_copy(update={"bullet_z": good.bullet_z[:-3]}))[0] == "rejected"
    bomb = zlib.compress(b"\0" * (17 * 1024 * 1024))
    status, reason = book.offer("x", good.model_copy(update={"bullet_z": bomb}))
    assert status == "rejected" and "decompress" in reason


def test_idle_workers_are_handed_the_foreseen_seeds_once_each_and_a_new_batch_keeps_them() -> None:
    book = PrewalkBook(DIGEST, ROBOT)
    book.expect({1, 2})
    book.expect([3, 4, 5], foreseen=True)
    assert book.hint("A", 1, now=0.0) == (3,)
    assert book.hint("B", 2, now=0.0) == (4, 5)
    assert book.hint("C", 1, now=0.0) == ()
    book.offer("A", _snap(3))
    book.offer("x", _snap(1))
    book.expect({3, 4})  # the next batch: 3 and 4 were foreseen right, 1 and 5 are not needed now
    assert book.has(3) and not book.has(1)
    assert book.claimed_by(4) == "B"
    book.expect([6], foreseen=True)  # the generation after: 5 was a wrong guess
    book.expect({3, 4})
    assert book.claimed_by(5) is None and book.claimed_by(4) == "B"


def test_jobs_come_with_the_snapshots_held_of_their_seeds_that_their_worker_was_not_sent_or_claimed() -> None:
    book = PrewalkBook(DIGEST, ROBOT)
    book.expect({1, 2, 3, 4})
    assert book.ask("A", [1], now=0.0).compute == (1,)
    for seed in (1, 2, 3):
        book.offer("B", _snap(seed))
    assert [s.seed for s in book.for_jobs("A", [1, 2, 3, 4])] == [2, 3], "1 it computed, 4 nobody has"
    assert book.for_jobs("A", [2, 3]) == (), "sent once"
    assert book.for_jobs("B", [1, 2]) == (), "its own offers"
    assert book.ask("A", [2, 4], now=0.1).compute == (4,), "asking still works as before"
    book.worker_left("A")
    assert [s.seed for s in book.for_jobs("A", [2])] == [2]
    book.expect({2})  # a new batch: what C was sent of seeds no longer expected is forgotten too
    assert [s.seed for s in book.for_jobs("C", [2, 3])] == [2]


def test_a_job_batch_carries_its_seeds_snapshots_and_the_worker_asks_no_more_for_them(master) -> None:
    s, _, port = master
    digest, robot = CFG.digest(), CFG.world.urdf_sha256
    with Dispatcher(s, "t", CFG, lease_s=60.0) as disp, zenoh.open(loopback_worker_config(port)) as c:
        jobs = make_jobs("t", 2)  # seeds 0-2 and 1-3
        disp.evaluate_batch(jobs)
        for seed in (1, 2):
            (r,) = list(c.get(keys.prewalk_offer("t"), payload=wire.encode(_snap(seed, digest, robot, worker="x")),
                              timeout=10))
            assert wire.decode(r.ok.payload, PrewalkAck).status == "stored"

        def pull(worker: str, prewalks: bool) -> JobBatch:
            req = JobRequest(worker_id=worker, capacity=1, prewalks=prewalks)
            (r,) = list(c.get(keys.jobs("t"), payload=wire.encode(req), timeout=10))
            return wire.decode(r.ok.payload, JobBatch)

        first = pull("w", prewalks=True)
        assert first.jobs == (jobs[0],) and [p.seed for p in first.prewalks] == [1, 2]
        assert pull("v", prewalks=False).prewalks == ()  # a worker that did not ask gets none
        share = SharedPrewalks(c, "t", "w")
        for snap in first.prewalks:
            share.stock(snap)
        reply = share.ask(digest, [1, 2])
        assert reply is not None and [p.seed for p in reply.ready] == [1, 2] and share.asked == 0
        reply = share.ask(digest, [0, 1])  # 1 was taken from the stock: both are asked of the master now
        assert reply is not None and reply.compute == (0,) and [p.seed for p in reply.ready] == [1]
        assert share.asked == 1
        assert disp.queries["prewalks"] == 1


# -- snapshots between worlds --------------------------------------------------------------------
def _jobs(cfg: RunConfig, deme: int, n: int, generation: int = 0) -> list[EvalJob]:
    layout = GenomeLayout.from_config(cfg.trajectory, cfg.network)
    import numpy as np

    rng = np.random.default_rng(deme)
    seeds = trial_seeds(cfg.seed, generation, deme, 0, common_random_numbers=True, n=cfg.trial.n_trials)
    return [EvalJob(run_id="t", job_id=f"t:{generation}:{deme}:{i}", generation=generation, deme=deme,
                    genome=layout.to_bytes(rng.normal(0, 0.2, layout.n_weights).astype(np.float32)),
                    trial_seeds=seeds, config_digest=cfg.digest()) for i in range(n)]


def _same(a, b) -> None:
    """Two lists of results equal in everything but who made them and how long it took."""
    assert [x.model_dump(exclude={"worker", "wall_time_s"}) for x in a] == \
        [x.model_dump(exclude={"worker", "wall_time_s"}) for x in b]


def test_a_snapshot_made_in_one_world_gives_another_world_the_same_trials_and_a_damaged_one_is_not_used() -> None:
    cfg = cheap_config()
    jobs = _jobs(cfg, deme=2, n=2)
    seeds = jobs[0].trial_seeds
    with TrialRunner(cfg) as maker, TrialRunner(cfg) as taker, TrialRunner(cfg) as alone:
        snaps = [maker.snapshot(s) for s in seeds]
        assert maker.prewalk_sims >= len(seeds)
        damaged = snaps[0].model_copy(update={"extra": snaps[0].extra[:-1] + bytes([snaps[0].extra[-1] ^ 1])})
        assert not taker.install(damaged) and taker.shared_refused == 1
        for s in snaps[1:]:
            assert taker.install(s)
        got = [taker.evaluate(j) for j in jobs]
        want = [alone.evaluate(j) for j in jobs]
        _same(got, want)
        assert taker.prewalk_sims == 1, "only the seed whose snapshot was damaged is simulated by the taker"
        assert taker.shared_used == len(seeds) - 1


# -- over Zenoh --------------------------------------------------------------------------------------
_CLAIMER = r"""
import sys, time, zenoh
from demewalk.common import keys, wire
from demewalk.common.protocol import PrewalkReply, PrewalkRequest
from demewalk.common.zconf import loopback_worker_config
run, port, digest, seeds = sys.argv[1], int(sys.argv[2]), sys.argv[3], [int(s) for s in sys.argv[4].split(",")]
with zenoh.open(loopback_worker_config(port)) as s:
    token = s.liveliness().declare_token(keys.worker_token("claimer"))
    claimed = []
    for seed in seeds:  # one claim per request: ask for each seed alone
        req = PrewalkRequest(worker_id="claimer", config_digest=digest, seeds=(seed,))
        reply = [wire.decode(r.ok.payload, PrewalkReply) for r in s.get(keys.prewalks(run),
                 payload=wire.encode(req), timeout=10) if r.ok is not None][0]
        claimed += reply.compute
    print("claimed", ",".join(map(str, claimed)), flush=True)
    time.sleep(3600)  # holding the claims, computing nothing, until killed
"""


def test_a_worker_killed_while_it_holds_a_pre_walk_claim_leaves_it_to_the_others_and_the_results_stand() -> None:
    """A process claims every pre-walk of a batch and is SIGKILLed without offering one: its token goes,
    the claims end (claim_s is far longer than the test's waits, so only the kill explains it), a real
    worker computes them, and every result equals the one a lone TrialRunner computes."""
    cfg = apply_overrides(cheap_config(), ["trial.n_trials=3"])
    jobs = _jobs(cfg, deme=1, n=4)
    seeds = jobs[0].trial_seeds
    port = free_port()
    with zenoh.open(loopback_master_config(port)) as session, \
            Dispatcher(session, "t", cfg, lease_s=120.0, claim_s=600.0) as disp:
        results = disp.evaluate_batch(jobs)
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        claimer = subprocess.Popen([sys.executable, "-c", _CLAIMER, "t", str(port), cfg.digest(),
                                    ",".join(map(str, seeds))], stdout=subprocess.PIPE, env=env, cwd=ROOT)
        try:
            line = claimer.stdout.readline().decode()
            assert line.split() == ["claimed", ",".join(map(str, seeds))], line
            with local_workers([loopback_endpoint(port)], 1):
                # The worker takes a job and waits on the claimed pre-walks; then the claimant dies.
                first = _wait_for(disp, lambda st: st.jobs_in_flight > 0)
                assert first
                os.kill(claimer.pid, signal.SIGKILL)
                got = sorted(results, key=lambda r: r.job_id)
        finally:
            claimer.kill()
            claimer.wait()
        stats = disp.prewalk_stats()
    assert stats is not None and stats.stored == len(seeds) and stats.claimed == 2 * len(seeds)
    with TrialRunner(cfg) as alone:
        want = [alone.evaluate(j) for j in sorted(jobs, key=lambda j: j.job_id)]
    _same(got, want)


def _wait_for(disp: Dispatcher, cond, timeout_s: float = 120.0) -> bool:
    import time

    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond(disp.stats()):
            return True
        time.sleep(0.05)
    return False


def test_bad_offers_over_zenoh_get_a_refusal_naming_why_and_the_job_is_still_done_right() -> None:
    cfg = cheap_config()
    jobs = _jobs(cfg, deme=0, n=2)
    seeds = jobs[0].trial_seeds
    with TrialRunner(cfg) as maker:
        good = maker.snapshot(seeds[0]).model_copy(update={"run_id": "t", "worker_id": "evil"})
    damaged = good.model_copy(update={"bullet_z": zlib.compress(zlib.decompress(good.bullet_z)[:-1] + b"x")})
    foreign = good.model_copy(update={"config_digest": "0" * 64})
    robot = good.model_copy(update={"robot_sha256": "1" * 64})
    relabelled = good.model_copy(update={"seed": seeds[1]})  # another condition's bytes
    raw = zlib.decompress(good.bullet_z)
    other = good.model_copy(update={"seed": 12345, "digest": snapshot_digest(
        good.config_digest, good.robot_sha256, 12345, good.attempt, good.fell, raw, good.extra)})
    port = free_port()
    with zenoh.open(loopback_master_config(port)) as session, \
            Dispatcher(session, "t", cfg, lease_s=60.0, claim_s=2.0) as disp, \
            zenoh.open(loopback_worker_config(port)) as client:
        results = disp.evaluate_batch(jobs)
        acks = {}
        for name, snap in [("damaged", damaged), ("foreign", foreign), ("robot", robot),
                           ("relabelled", relabelled), ("other", other)]:
            replies = list(client.get(keys.prewalk_offer("t"), payload=wire.encode(snap), timeout=10))
            acks[name] = wire.decode(replies[0].ok.payload, PrewalkAck)
        junk = list(client.get(keys.prewalk_offer("t"), payload=b"\x93junk", timeout=10))
        assert junk[0].err is not None and b"bad pre-walk offer" in junk[0].err.payload.to_bytes()
        req = PrewalkRequest(worker_id="probe", config_digest=cfg.digest(), seeds=seeds)
        reply = wire.decode(next(iter(client.get(keys.prewalks("t"), payload=wire.encode(req), timeout=10))).ok.payload,
                            PrewalkReply)
        assert not reply.ready, "nothing refused is ever served"
        wrong = PrewalkRequest(worker_id="probe", config_digest="0" * 64, seeds=seeds)
        err = next(iter(client.get(keys.prewalks("t"), payload=wire.encode(wrong), timeout=10))).err
        assert err is not None and b"not served here" in err.payload.to_bytes()
        # The probe never had a token: its claims run out after claim_s, and the worker computes them.
        with local_workers([loopback_endpoint(port)], 1):
            got = sorted(results, key=lambda r: r.job_id)
    assert all(a.status == "rejected" for a in acks.values()), acks
    assert "digest" in acks["damaged"].reason and "config" in acks["foreign"].reason
    assert "robot" in acks["robot"].reason and "not a trial seed" in acks["other"].reason
    assert "not this condition's" in acks["relabelled"].reason
    with TrialRunner(cfg) as alone:
        want = [alone.evaluate(j) for j in sorted(jobs, key=lambda j: j.job_id)]
    _same(got, want)
