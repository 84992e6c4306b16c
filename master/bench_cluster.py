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
import numpy.typing as npt
import zenoh

from demewalk.common.config import ConfigError, RunConfig
from demewalk.common.genome import GenomeLayout
from demewalk.common.messages import EvalJob, EvalResult
from demewalk.common.seeding import trial_seeds
from demewalk.common.zconf import free_port, loopback_endpoint, loopback_master_config
from demewalk.master.dispatch import Dispatcher, measure_dispatch_jobs_per_s
from demewalk.worker import simulate

Evaluate = Callable[[Sequence[EvalJob]], Iterable[EvalResult]]

#: Warm-up batches tried before giving up on a process that never answers.
WARM_ROUNDS = 10


def _jobs(cfg: RunConfig, n: int, demes: Sequence[int], tag: str, generation: int,
          base: npt.NDArray[np.float32] | None = None) -> list[EvalJob]:
    """n jobs spread evenly over `demes`, longest test first, on the common trial seeds of this
    generation (a new generation meets new conditions, as in a run); genomes are `base` plus a
    little noise (the shipped walker's: residents of a late ladder that walk), or random ones."""
    layout = GenomeLayout.from_config(cfg.trajectory, cfg.network)
    rng = np.random.default_rng(7 + generation)
    out = []
    for i in range(n):
        deme = sorted(demes, reverse=True)[i * len(demes) // n]
        seeds = trial_seeds(cfg.seed, generation, deme, 0, common_random_numbers=True, n=cfg.trial.n_trials)
        g = (rng.normal(0, 0.2, layout.n_weights) if base is None
             else base + rng.normal(0, 0.01, layout.n_weights)).astype(np.float32)
        out.append(EvalJob(run_id="bench", job_id=f"bench:{tag}:{i}", generation=generation, deme=deme,
                           genome=layout.to_bytes(g), trial_seeds=seeds, config_digest=cfg.digest()))
    return out


def _time_batch(evaluate: Evaluate, jobs: list[EvalJob]) -> tuple[float, dict[str, float], float]:
    """Wall time (s) from submitting the jobs to their last result, each job's score, and the sum of
    the evaluations' own wall times (s, as the workers timed them)."""
    t0 = time.perf_counter()
    results = list(evaluate(jobs))
    elapsed = time.perf_counter() - t0
    return elapsed, {r.job_id: r.score for r in results}, sum(r.wall_time_s for r in results)


def _warm(evaluate: Evaluate, cfg: RunConfig, workers: int, demes: Sequence[int], side: str) -> None:
    """Evaluate small batches until each of the side's `workers` processes has returned a result."""
    seen: set[str] = set()
    for k in range(WARM_ROUNDS):
        seen |= {r.worker for r in evaluate(_jobs(cfg, 2 * workers, demes, f"warm{k}", 100_000 + k))}
        if len(seen) >= workers:
            return
    raise RuntimeError(f"{side}: only {len(seen)} of {workers} worker processes answered while warming up")


def bench_cluster(
    cfg: RunConfig, workers: int, n_jobs: int = 360, demes: Sequence[int] = (15, 16, 17, 18), batch: int = 120,
    prefetch: int | None = None, walker: bool = True,
) -> dict[str, Any]:
    """Evaluations per second through plain processes, through the protocol with shared pre-walks,
    and through the protocol with every process simulating its own, and their ratios.

    n_jobs per side in batches of `batch` jobs (the last may be smaller): each batch is a new
    generation, its jobs spread over `demes` on that generation's conditions, as a late ladder's are;
    the sides take turns batch by batch, in a rotating order. walker: genomes near the shipped
    walker's (they walk their tests, as late residents do), else random ones (they fall early).
    prefetch fixes the workers' prefetch (None: their default, sized to their speed).
    """
    if workers < 1:
        raise ConfigError(f"--workers {workers}: give at least 1")
    if n_jobs < workers:
        raise ConfigError(f"--jobs {n_jobs}: give at least one per worker ({workers})")
    if batch < 1:
        raise ConfigError(f"batch {batch}: give at least 1")
    for deme in demes:
        if not 0 <= deme < cfg.evolution.n_demes:
            raise ConfigError(f"--deme {deme}: this config has demes 0 to {cfg.evolution.n_demes - 1}")
    base = _walker_genome(cfg) if walker else None
    rounds_jobs = [_jobs(cfg, min(batch, n_jobs - i), demes, f"g{i // batch}", 1 + i // batch, base)
                   for i in range(0, n_jobs, batch)]
    extra = () if prefetch is None else ("--prefetch", str(prefetch))
    factory = "demewalk.worker.service:trial_runner_factory"
    names = ("plain", "shared", "local")
    times = dict.fromkeys(names, 0.0)
    busy = dict.fromkeys(names, 0.0)
    scores: dict[str, dict[str, float]] = {n: {} for n in names}
    by_round: list[dict[str, float]] = []
    port_a, port_b = free_port(), free_port()
    with simulate.JobPool(cfg, workers) as plain, zenoh.open(loopback_master_config(port_a)) as sa, \
            zenoh.open(loopback_master_config(port_b)) as sb, \
            Dispatcher(sa, "bench", cfg, 120.0) as shared, \
            Dispatcher(sb, "bench", cfg, 120.0, share_prewalks=False) as local, \
            simulate.local_workers([loopback_endpoint(port_a)], workers, factory, *extra), \
            simulate.local_workers([loopback_endpoint(port_b)], workers, factory, *extra):
        sides: dict[str, Evaluate] = {"plain": plain, "shared": shared.evaluate_batch,
                                      "local": local.evaluate_batch}
        for name, evaluate in sides.items():
            _warm(evaluate, cfg, workers, demes, name)
        for i, chunk in enumerate(rounds_jobs):
            took: dict[str, float] = {}
            for name in names[i % 3:] + names[:i % 3]:
                took[name], got, busy_s = _time_batch(sides[name], chunk)
                times[name] += took[name]
                busy[name] += busy_s
                scores[name].update(got)
            by_round.append(took)
        pw = shared.prewalk_stats()
    if not scores["shared"] == scores["local"] == scores["plain"]:
        raise RuntimeError("the sides gave different scores for the same jobs")
    rate = {n: n_jobs / times[n] for n in names}
    return {
        "workers": workers,
        "jobs": n_jobs,
        "demes": list(demes),
        "batch": batch,
        "genomes": "walker+noise" if walker else "random",
        "plain_evals_per_s": round(rate["plain"], 3),
        "shared_evals_per_s": round(rate["shared"], 3),
        "local_evals_per_s": round(rate["local"], 3),
        "protocol_evals_per_s": round(rate["shared"], 3),
        "protocol_over_plain": round(rate["shared"] / rate["plain"], 3),
        "shared_over_local": round(rate["shared"] / rate["local"], 3),
        "shared_over_local_by_batch": [round(t["local"] / t["shared"], 3) for t in by_round],
        "local_over_plain": round(rate["local"] / rate["plain"], 3),
        # The share of the workers' time spent in evaluations (the rest: waiting for a job or for
        # the batch's last results). Both of its terms stretch alike when other work takes the CPU.
        **{f"{n}_busy_share": round(busy[n] / (workers * times[n]), 3) for n in names},
        "prewalks_shared": pw.stored if pw else 0,
        "prewalks_served": pw.served if pw else 0,
        "prewalk_bytes_per_generation": round(pw.bytes_out / len(rounds_jobs)) if pw else 0,
        "dispatch_jobs_per_s": round(measure_dispatch_jobs_per_s(workers=max(2, workers)), 1),
    }


def _walker_genome(cfg: RunConfig) -> npt.NDArray[np.float32]:
    """The shipped walker's genome, which this config's layout must hold."""
    from demewalk.master.export import controller_path, load_controller

    _, genome = load_controller(controller_path("walker"))
    layout = GenomeLayout.from_config(cfg.trajectory, cfg.network)
    if genome.size != layout.n_weights:
        raise ConfigError(f"this config's genome has {layout.n_weights} weights, the walker's {genome.size}")
    return genome.astype(np.float32)
