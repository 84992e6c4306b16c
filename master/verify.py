"""Re-evaluate stored evaluations and compare them bit for bit: is this run reproducible here?

An evaluation is a pure function of (genome, deme, trial seeds, config), so evaluating a stored
individual again, on any machine and with any code that claims to be equivalent, must give exactly
the stored trials. This check does that for the evaluations whose genome the store still holds
(under the default retention: each generation's best per deme, and the current population).
The evaluations go through worker/simulate.py's JobPool: in this process, or in local worker
processes, one pool per config the sampled generations ran under.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from demewalk.common.messages import EvalJob, EvalResult
from demewalk.master.export import VizError, config_at
from demewalk.master.progress import sample_generations
from demewalk.master.store import EvaluationRecord, RunRecord, Store
from demewalk.worker import simulate


@dataclass(frozen=True, slots=True)
class Check:
    """One stored evaluation against its re-evaluation."""

    generation: int
    deme: int
    individual_id: int
    stored_score: float | None
    new_score: float
    same: bool  # every trial's seed, condition, time, fall, terms and total equal, and the score


def _same(stored: EvaluationRecord, new: EvalResult) -> bool:
    if len(stored.trials) != len(new.trials) or stored.score != new.score:
        return False
    for a, b in zip(stored.trials, new.trials, strict=True):
        if (a.seed, a.condition, a.time_survived_s, a.test_length_s, a.fell, a.diverged, a.total) != (
                b.seed, b.condition, b.time_survived_s, b.test_length_s, b.fell, b.diverged, b.total):
            return False
        if dict(a.terms) != dict(b.terms):
            return False
    return True


def verify_run(
    store: Store,
    run: RunRecord,
    *,
    every: int = 10,
    limit: int | None = None,
    on_check: Callable[[Check], None] | None = None,
    processes: int = 1,
) -> list[Check]:
    """Re-evaluate the stored evaluations (with a stored genome) of every `every`-th completed
    generation, in generation and individual order; in this process, or with processes > 1 in that
    many local worker processes (0: one per core). Each evaluation is the same wherever it runs."""
    done = [g.generation for g in store.generations(run.id) if g.completed_at is not None]
    if not done:
        raise VizError(f"run {run.name!r} has no completed generation yet; there is nothing to verify")
    if limit is not None and limit < 1:
        raise VizError(f"--limit must be at least 1, got {limit}")
    checks: list[Check] = []
    pools: dict[str, simulate.JobPool] = {}
    try:
        for g in sample_generations(done, every):
            cfg = config_at(store, run, g)
            pool = pools.get(cfg.digest())
            if pool is None:
                pool = pools[cfg.digest()] = simulate.JobPool(cfg, processes, in_process=processes == 1)
            stored: list[EvaluationRecord] = []
            jobs: list[EvalJob] = []
            for ev in sorted(store.evaluations(run.id, g), key=lambda e: e.individual_id):
                ind = store.individual(run.id, ev.individual_id)
                if ind.genome is None or not ev.trials:
                    continue
                stored.append(ev)
                jobs.append(EvalJob(run_id=run.name, job_id=ev.job_id, generation=g, deme=ev.deme,
                                    genome=ind.genome, trial_seeds=tuple(t.seed for t in ev.trials),
                                    config_digest=cfg.digest()))
            if limit is not None:
                stored, jobs = stored[:limit - len(checks)], jobs[:limit - len(checks)]
            for ev, new in zip(stored, pool.evaluate(jobs, worker="verify", ordered=True), strict=True):
                check = Check(g, ev.deme, ev.individual_id, ev.score, new.score, _same(ev, new))
                checks.append(check)
                if on_check is not None:
                    on_check(check)
            if limit is not None and len(checks) >= limit:
                return checks
    finally:
        for p in pools.values():
            p.close()
    if not checks:
        raise VizError(f"run {run.name!r} has no stored evaluation with its genome in the sampled generations")
    return checks
