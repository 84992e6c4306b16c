"""A stand-in evaluator for `demewalk bench scale`: it waits out a job's modelled cost instead of
simulating, so that a few processes on a small machine can play a cluster of hundreds of workers.

A stand-in job carries its trials' times survived (s) as the first floats of its genome, in the
order of its trial seeds (a trial job "J#k" of split.py keeps its parent's genome: it is trial k).
Evaluating it sleeps walk_s_per_sim_s for each simulated second of walking, plus prewalk_s for
each pre-walk this worker does not have: taken from the run's shared pre-walks when the master
serves them (worker/shared_prewalks.gather, as a TrialRunner does), otherwise "computed" here and
kept. Offered snapshots are prewalk_bytes of noise under a valid digest, so the master checks,
stores and serves as many bytes as it would for real ones.

    python -m demewalk.worker.stand_in --connect tcp/127.0.0.1:7447 --workers 32 \\
        --walk-s-per-sim-s 0.0264 --prewalk-s 0.267

runs 32 WorkerLoops on threads of one process, sharing one Zenoh session, each with its own
worker id, liveliness token and pre-walk cache.
"""

from __future__ import annotations

import argparse
import hashlib
import logging
import os
import signal
import sys
import threading
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import zenoh

from demewalk.common import keys
from demewalk.common.config import RunConfig
from demewalk.common.messages import EvalJob, EvalResult, TrialResult, mean_score
from demewalk.common.protocol import PrewalkSnapshot, snapshot_digest
from demewalk.common.zconf import make_config
from demewalk.worker.job_loop import WorkerLoop, WorkerOptions
from demewalk.worker.shared_prewalks import PrewalkShare, gather

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Costs:
    """The stand-in's cost model (s of wall time)."""

    walk_s_per_sim_s: float = 0.0264  # per simulated second of walking, pre-walk cached
    prewalk_s: float = 0.267  # one condition's pre-walk
    prewalk_bytes: int = 10_000  # a compressed snapshot's size


def encode_times(times_s: Sequence[float], n_weights: int) -> bytes:
    """A stand-in genome: the trials' times survived first, zeros after (little-endian float32)."""
    g = np.zeros(n_weights, dtype="<f4")
    g[: len(times_s)] = times_s
    return g.tobytes()


class StandInEvaluator:
    """Sleeps for each job's modelled cost; keeps, shares and serves pre-walks like a TrialRunner."""

    def __init__(self, cfg: RunConfig, costs: Costs) -> None:
        self.cfg = cfg
        self.costs = costs
        self.digest = cfg.digest()
        self.robot = cfg.world.urdf_sha256
        self.share: PrewalkShare | None = None
        self._have: set[int] = set()
        self.prewalks_made = 0

    def share_prewalks(self, share: PrewalkShare | None) -> None:
        self.share = share

    def _make(self, seed: int) -> PrewalkSnapshot:
        """A pre-walk of this seed: its cost waited out (unless had), then its stand-in bytes."""
        if seed not in self._have:
            time.sleep(self.costs.prewalk_s)
            self._have.add(seed)
            self.prewalks_made += 1
        bullet = hashlib.shake_256(seed.to_bytes(8, "little")).digest(self.costs.prewalk_bytes)
        return PrewalkSnapshot(run_id="-", config_digest=self.digest, robot_sha256=self.robot, seed=seed, attempt=0,
                               fell=False, bullet_z=zlib.compress(bullet, 1), extra=b"",
                               digest=snapshot_digest(self.digest, self.robot, seed, 0, False, bullet, b""))

    def _install(self, snap: PrewalkSnapshot) -> bool:
        try:
            snap.check(self.digest, self.robot)
        except ValueError:
            return False
        self._have.add(snap.seed)
        return True

    def precompute(self, seeds: Sequence[int]) -> None:
        for seed in seeds:
            snap = self._make(seed)
            if self.share is not None:
                self.share.offer(snap)

    def evaluate(self, job: EvalJob, worker: str = "") -> EvalResult:
        t0 = time.perf_counter()
        if self.share is not None:
            gather(self.share, self.digest, job.trial_seeds, have=self._have.__contains__, install=self._install,
                   make=self._make)
        times = np.frombuffer(job.genome, dtype="<f4")
        _, sep, k = job.job_id.rpartition("#")
        first = int(k) if sep and k.isdigit() else 0
        trials = []
        for i, seed in enumerate(job.trial_seeds):
            self._make(seed)  # what the share did not give: computed here
            survived = float(times[first + i])
            time.sleep(survived * self.costs.walk_s_per_sim_s)
            trials.append(TrialResult(seed=seed, time_survived_s=survived, test_length_s=survived, fell=False,
                                      diverged=False, terms={"time": 9.0 * survived}, total=9.0 * survived))
        tr = tuple(trials)
        return EvalResult(run_id=job.run_id, job_id=job.job_id, score=mean_score(tr), trials=tr, worker=worker,
                          wall_time_s=time.perf_counter() - t0)


def serve(connect: Sequence[str], n_workers: int, costs: Costs, stop: threading.Event) -> None:
    """n_workers WorkerLoops of stand-in evaluators on one session, until stop is set."""
    opts = WorkerOptions(connect=tuple(connect), factory=lambda cfg: StandInEvaluator(cfg, costs), prefetch=1)
    with zenoh.open(make_config("client", connect=connect)) as session:
        loops = [WorkerLoop(session, opts, stop, f"{keys.make_worker_id()}-s{i}") for i in range(n_workers)]
        threads = [threading.Thread(target=lp.run, name=f"stand-in-{i}", daemon=True) for i, lp in enumerate(loops)]
        for t in threads:
            t.start()
        while not stop.wait(0.5):
            pass
        for t in threads:
            t.join(timeout=10)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="stand-in workers for demewalk bench scale")
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--walk-s-per-sim-s", type=float, default=Costs.walk_s_per_sim_s)
    ap.add_argument("--prewalk-s", type=float, default=Costs.prewalk_s)
    ap.add_argument("--prewalk-bytes", type=int, default=Costs.prewalk_bytes)
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    serve(a.connect, a.workers, Costs(a.walk_s_per_sim_s, a.prewalk_s, a.prewalk_bytes), stop)
    os._exit(0)  # threads of zenoh's may linger; everything of ours is closed


if __name__ == "__main__":
    sys.exit(main())
