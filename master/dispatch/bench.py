"""Dispatch capacity: jobs per second through one master and worker processes with a no-op evaluator.

Used by bench/dispatch.py and `demewalk bench cluster`; never by a run.
"""

from __future__ import annotations

import queue
import subprocess
import sys
import time
from pathlib import Path

import zenoh

from demewalk.common.config import RunConfig
from demewalk.common.messages import EvalJob
from demewalk.master.dispatch.book import DispatchEvent
from demewalk.master.dispatch.server import Dispatcher


def measure_dispatch_jobs_per_s(
    n_jobs: int = 20_000,
    workers: int = 2,
    batch: int = 64,
    generations: int = 10,
    genome_bytes: int = 10_000,
    timeout_s: float = 180.0,
) -> float:
    """Jobs per second through one master and `workers` worker processes with a no-op evaluator.

    The workers pull `batch` jobs at a time; the jobs are submitted as `generations` batches, and
    the time runs from the first submit to the last result.
    """
    import numpy as np

    from demewalk.common.zconf import free_port, loopback_endpoint, loopback_master_config

    cfg = RunConfig()
    run_id = "bench-dispatch"
    port = free_port()
    rng = np.random.default_rng(0)
    per_gen = max(1, n_jobs // generations)

    def make_jobs(g: int, n: int) -> list[EvalJob]:
        genome = rng.standard_normal(genome_bytes // 4).astype("<f4").tobytes()
        return [EvalJob(run_id=run_id, job_id=f"{g}:{i}", generation=g, deme=0, genome=genome,
                        trial_seeds=(1, 2, 3, 4, 5), config_digest=cfg.digest()) for i in range(n)]

    warmup = make_jobs(0, 2 * workers * batch)
    gens = [make_jobs(g, per_gen) for g in range(1, generations + 1)]
    joined: queue.Queue[str] = queue.Queue()

    def observe(ev: DispatchEvent) -> None:
        if ev.kind == "worker-joined":
            joined.put(ev.worker)

    root = Path(__file__).resolve().parents[2]  # the checkout: worker.service runs from it
    cmd = [sys.executable, "-m", "demewalk.worker.service", "--connect", loopback_endpoint(port), "--processes", "1",
           "--factory", "demewalk.worker.service:noop_factory", "--prefetch", str(batch - 1)]
    with zenoh.open(loopback_master_config(port)) as s, \
            Dispatcher(s, run_id, cfg, lease_s=60.0, observer=observe, max_batch=batch) as d:
        procs = [subprocess.Popen(cmd, cwd=root) for _ in range(workers)]
        try:
            for _ in range(workers):
                joined.get(timeout=timeout_s)
            for _ in d.evaluate_batch(warmup):  # config fetch and first imports out of the timing
                pass
            t0 = time.perf_counter()
            n = 0
            for jobs in gens:
                for _ in d.evaluate_batch(jobs):
                    n += 1
            elapsed = time.perf_counter() - t0
        finally:
            for p in procs:
                p.terminate()
            for p in procs:
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
    return n / elapsed
