"""`demewalk bench cluster`: the full Zenoh protocol against plain processes, and dispatch capacity.

Both sides evaluate the same jobs (random genomes on one deme, common trial seeds) with the same
number of worker processes, and must give the same scores. Both are up for the whole measurement,
and their timed batches alternate, plain, protocol, protocol, plain, ...: the machine's other load
(this machine is shared) then falls on both alike, where timing one side after the other let a
change of load between the two show as a change of the ratio. Each batch is timed from its submit
to its last result, so it carries one generation's end (the last job's stragglers) as a run does;
batches of 100 keep that share small, as a full ladder's generations of 120 individuals do.
Before timing, each side is warmed until every one of its processes has returned a result: each
has then built its evaluator and its pre-walk cache, which a run pays once per process, not per
generation.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np
import zenoh

from demewalk.common.config import ConfigError, RunConfig
from demewalk.common.genome import GenomeLayout
from demewalk.common.messages import EvalJob, EvalResult
from demewalk.common.seeding import trial_seeds
from demewalk.common.zconf import free_port, loopback_endpoint, loopback_master_config
from demewalk.master.dispatch import Dispatcher, measure_dispatch_jobs_per_s
from demewalk.master.local import LocalEvaluator
from demewalk.worker.service import local_workers

Evaluate = Callable[[Sequence[EvalJob]], Iterable[EvalResult]]

#: Warm-up batches tried before giving up on a process that never answers.
WARM_ROUNDS = 10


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


def _time_batch(evaluate: Evaluate, jobs: list[EvalJob]) -> tuple[float, dict[str, float], float]:
    """Wall time (s) from submitting the jobs to their last result, each job's score, and the sum of
    the evaluations' own wall times (s, as the workers timed them)."""
    t0 = time.perf_counter()
    results = list(evaluate(jobs))
    elapsed = time.perf_counter() - t0
    return elapsed, {r.job_id: r.score for r in results}, sum(r.wall_time_s for r in results)


def _warm(evaluate: Evaluate, cfg: RunConfig, workers: int, deme: int, side: str) -> None:
    """Evaluate small batches until each of the side's `workers` processes has returned a result."""
    seen: set[str] = set()
    for k in range(WARM_ROUNDS):
        seen |= {r.worker for r in evaluate(_jobs(cfg, 2 * workers, deme, f"warm{k}"))}
        if len(seen) >= workers:
            return
    raise RuntimeError(f"{side}: only {len(seen)} of {workers} worker processes answered while warming up")


def bench_cluster(
    cfg: RunConfig, workers: int, n_jobs: int = 200, deme: int = 8, batch: int = 100,
    prefetch: int | None = None,
) -> dict[str, Any]:
    """Evaluations per second through the protocol and through plain processes, and their ratio.

    n_jobs per side in batches of `batch` jobs (the last may be smaller), alternating sides;
    prefetch fixes the workers' prefetch (None: their default, sized to their speed).
    """
    if workers < 1:
        raise ConfigError(f"--workers {workers}: give at least 1")
    if n_jobs < workers:
        raise ConfigError(f"--jobs {n_jobs}: give at least one per worker ({workers})")
    if batch < 1:
        raise ConfigError(f"batch {batch}: give at least 1")
    if not 0 <= deme < cfg.evolution.n_demes:
        raise ConfigError(f"--deme {deme}: this config has demes 0 to {cfg.evolution.n_demes - 1}")
    jobs = _jobs(cfg, n_jobs, deme, "main")
    batches = [jobs[i:i + batch] for i in range(0, n_jobs, batch)]
    extra = () if prefetch is None else ("--prefetch", str(prefetch))
    port = free_port()
    times = {"plain": 0.0, "protocol": 0.0}
    busy = {"plain": 0.0, "protocol": 0.0}
    scores: dict[str, dict[str, float]] = {"plain": {}, "protocol": {}}
    rounds: list[float] = []
    with LocalEvaluator(cfg, workers) as plain, zenoh.open(loopback_master_config(port)) as session, \
            Dispatcher(session, "bench", cfg, 120.0) as disp, \
            local_workers([loopback_endpoint(port)], workers, "demewalk.worker.service:trial_runner_factory", *extra):
        sides: dict[str, Evaluate] = {"plain": plain, "protocol": disp.evaluate_batch}
        for name, evaluate in sides.items():
            _warm(evaluate, cfg, workers, deme, name)
        for i, chunk in enumerate(batches):
            order = ["plain", "protocol"] if i % 2 == 0 else ["protocol", "plain"]
            took: dict[str, float] = {}
            for name in order:
                took[name], got, busy_s = _time_batch(sides[name], chunk)
                times[name] += took[name]
                busy[name] += busy_s
                scores[name].update(got)
            rounds.append(took["plain"] / took["protocol"])
    if scores["protocol"] != scores["plain"]:
        raise RuntimeError("the protocol and plain processes gave different scores for the same jobs")
    plain_rate, proto_rate = n_jobs / times["plain"], n_jobs / times["protocol"]
    return {
        "workers": workers,
        "jobs": n_jobs,
        "deme": deme,
        "batch": batch,
        "plain_evals_per_s": round(plain_rate, 3),
        "protocol_evals_per_s": round(proto_rate, 3),
        "protocol_over_plain": round(proto_rate / plain_rate, 3),
        "protocol_over_plain_by_batch": [round(r, 3) for r in rounds],
        # The share of the workers' time spent in evaluations (the rest: waiting for a job or for
        # the batch's last results). Both of its terms stretch alike when other work takes the CPU.
        "plain_busy_share": round(busy["plain"] / (workers * times["plain"]), 3),
        "protocol_busy_share": round(busy["protocol"] / (workers * times["protocol"]), 3),
        "dispatch_jobs_per_s": round(measure_dispatch_jobs_per_s(workers=max(2, workers)), 1),
    }
