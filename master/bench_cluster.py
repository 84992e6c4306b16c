"""`demewalk bench cluster`: the full Zenoh protocol against plain processes, and dispatch capacity.

Both sides evaluate the same jobs (random genomes on one deme, common trial seeds) with the same
number of worker processes; each is timed from the first job handed out to the last result, after a
warm-up batch that starts the workers and fills their pre-walk caches.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import zenoh

from common.config import RunConfig
from common.genome import GenomeLayout
from common.messages import EvalJob
from common.seeding import trial_seeds
from common.zconf import free_port, loopback_endpoint, loopback_master_config
from master.dispatch import Dispatcher, measure_dispatch_jobs_per_s
from master.local import LocalEvaluator
from worker.service import local_workers


def _jobs(cfg: RunConfig, n: int, deme: int, tag: str) -> list[EvalJob]:
    layout = GenomeLayout.from_config(cfg.trajectory, cfg.network)
    rng = np.random.default_rng(7)
    seeds = trial_seeds(cfg.seed, 0, deme, 0, common_random_numbers=True, n=cfg.trial.n_trials)
    return [
        EvalJob(run_id="bench", job_id=f"bench:{tag}:{i}", generation=0, deme=deme,
                genome=layout.to_bytes(rng.normal(0, 0.2, layout.n_weights).astype(np.float32)),
                trial_seeds=seeds, config_digest=cfg.digest())
        for i in range(n)
    ]


def _time_batch(evaluate: Any, jobs: list[EvalJob]) -> tuple[float, dict[str, float]]:
    t0 = time.perf_counter()
    scores = {r.job_id: r.score for r in evaluate(jobs)}
    return time.perf_counter() - t0, scores


def bench_cluster(cfg: RunConfig, workers: int, n_jobs: int = 60, deme: int = 0) -> dict[str, Any]:
    """Evaluations per second through the protocol and through plain processes, and their ratio."""
    warm = _jobs(cfg, 6 * workers, deme, "warm")  # enough that every worker has built its runner and cache
    jobs = _jobs(cfg, n_jobs, deme, "main")
    with LocalEvaluator(cfg, workers) as plain:
        _time_batch(plain, warm)
        plain_s, plain_scores = _time_batch(plain, jobs)
    port = free_port()
    with zenoh.open(loopback_master_config(port)) as session, Dispatcher(session, "bench", cfg, 120.0) as disp, \
            local_workers([loopback_endpoint(port)], workers):
        _time_batch(disp.evaluate_batch, warm)
        proto_s, proto_scores = _time_batch(disp.evaluate_batch, jobs)
    if proto_scores != plain_scores:
        raise RuntimeError("the protocol and plain processes gave different scores for the same jobs")
    plain_rate, proto_rate = n_jobs / plain_s, n_jobs / proto_s
    return {
        "workers": workers,
        "jobs": n_jobs,
        "deme": deme,
        "plain_evals_per_s": round(plain_rate, 3),
        "protocol_evals_per_s": round(proto_rate, 3),
        "protocol_over_plain": round(proto_rate / plain_rate, 3),
        "dispatch_jobs_per_s": round(measure_dispatch_jobs_per_s(workers=max(2, workers)), 1),
    }
