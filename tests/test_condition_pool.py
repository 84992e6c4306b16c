"""Trial seeds drawn per individual from the run's fixed pool of conditions, and the configs of runs
stored before the pool existed."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from demewalk.common.config import LEGACY_VALUES, ConfigError, RunConfig, apply_overrides, validate_config
from demewalk.common.messages import EvalJob
from demewalk.common.seeding import condition_pool, trial_seeds
from demewalk.master.archive import read_archive
from demewalk.worker.trial import TrialRunner

ROOT = 20070214
POOL = {"common_random_numbers": False, "condition_pool_size": 40}


def test_pool_draws_are_distinct_members_of_the_pool() -> None:
    members = condition_pool(ROOT, 40)
    assert len(set(members)) == 40 and all(0 <= s < 2**63 for s in members)
    for ind in range(200):
        seeds = trial_seeds(ROOT, 7, 3, ind, **POOL)
        assert len(seeds) == 5 and len(set(seeds)) == 5 and set(seeds) <= set(members)


def test_pool_draws_depend_on_generation_and_individual_not_on_the_deme() -> None:
    a = trial_seeds(ROOT, 4, 1, 10, **POOL)
    assert a == trial_seeds(ROOT, 4, 1, 10, **POOL)
    assert a == trial_seeds(ROOT, 4, 6, 10, **POOL)  # an individual's luck is its own, wherever it lives
    assert a != trial_seeds(ROOT, 4, 1, 11, **POOL)
    assert a != trial_seeds(ROOT, 5, 1, 10, **POOL)
    assert set(a).isdisjoint(condition_pool(ROOT + 1, 40))  # another run, another pool


def test_pool_draws_cover_the_pool_evenly() -> None:
    # Over many jobs every member is drawn, about equally often: no condition is a favourite.
    counts: dict[int, int] = {}
    for ind in range(2000):
        for s in trial_seeds(ROOT, 0, 0, ind, **POOL):
            counts[s] = counts.get(s, 0) + 1
    assert set(counts) == set(condition_pool(ROOT, 40))
    expected = 2000 * 5 / 40
    assert max(abs(c - expected) for c in counts.values()) < 0.25 * expected


def test_the_pool_is_pinned_and_grows_by_its_end() -> None:
    # Pinned: stored runs depend on this stream never changing.
    assert condition_pool(ROOT, 3) == (4027017316807376268, 2796212411632673336, 7704002312120411883)
    assert condition_pool(ROOT, 200)[:40] == condition_pool(ROOT, 40)


def test_impossible_pools_are_one_clear_error() -> None:
    with pytest.raises(ConfigError, match="condition_pool_size=0 for common random numbers"):
        validate_config({"evolution": {"common_random_numbers": True, "condition_pool_size": 200}})
    with pytest.raises(ConfigError, match=r"condition_pool_size=3 is smaller than trial\.n_trials=5"):
        validate_config({"evolution": {"common_random_numbers": False, "condition_pool_size": 3}})
    with pytest.raises(ValueError, match="cannot give 5 distinct"):
        trial_seeds(ROOT, 0, 0, 0, common_random_numbers=False, condition_pool_size=4)
    old = validate_config({"evolution": {"common_random_numbers": True, "condition_pool_size": 0}})
    assert old.evolution.common_random_numbers


def test_a_config_stored_before_the_pool_keeps_its_digest_and_meaning() -> None:
    # A stored (canonical) config of the common-random-numbers era has no pool field at all.
    old = apply_overrides(RunConfig(), ["evolution.condition_pool_size=0", "evolution.common_random_numbers=true"])
    stored = old.canonical_json()
    assert "condition_pool_size" not in stored
    assert ("evolution", "condition_pool_size") in LEGACY_VALUES
    back = RunConfig.from_stored(stored)
    assert back == old and back.digest() == old.digest()
    assert back.evolution.condition_pool_size == 0
    # A pool stores the field, so its digest differs from the legacy one.
    pool = apply_overrides(RunConfig(), ["evolution.common_random_numbers=false", "evolution.condition_pool_size=200"])
    assert '"condition_pool_size":200' in pool.canonical_json()
    assert pool.digest() != old.digest()
    assert RunConfig.from_stored(pool.canonical_json()) == pool
    # A stored config is complete: its pool field, when there, wins over the legacy value.
    data = json.loads(pool.canonical_json())
    assert RunConfig.from_stored(data).evolution.condition_pool_size == 200


def test_the_committed_run_of_the_common_random_numbers_era_keeps_its_digest_and_meaning() -> None:
    # Run ladder-r4 was stored before the pool: its archived config reads back under its own digest,
    # with common random numbers and no pool, so it continues as it ran.
    run = read_archive(Path(__file__).resolve().parents[1] / "runs" / "ladder-r4.dwa")["run"]
    cfg = RunConfig.from_stored(run["config_json"])
    assert cfg.digest() == run["config_digest"] and cfg.digest()[:12] == "000e65856995"
    assert cfg.evolution.common_random_numbers and cfg.evolution.condition_pool_size == 0
    assert cfg.canonical_json() == run["config_json"]
    # Its config is today's default but for the soles' torsional friction, the threshold fraction and
    # the pushes' cap, which came after it.
    old = apply_overrides(RunConfig(), ["world.foot_spinning_friction_m=0", "evolution.threshold_fraction=0.8",
                                        "trial.push_impulse_max_n_s=15.0"])
    assert old.digest() == run["config_digest"]
    assert cfg.world.foot_spinning_friction_m == 0.0 and RunConfig().digest() != run["config_digest"]


def test_a_worker_simulates_each_pool_condition_once() -> None:
    cfg = RunConfig.model_validate({"evolution": {"common_random_numbers": False, "condition_pool_size": 6}})
    with TrialRunner(cfg) as runner:
        genome = runner.layout.to_bytes(runner.layout.zeros())
        for seed in condition_pool(cfg.seed, 6):
            runner.prewalk(seed)
        warm = runner.prewalk_sims
        scores: dict[int, set[float]] = {}
        # 2 generations of 3 individuals draw 30 conditions: each of the 6 at least 4 times, by
        # several (generation, individual) pairs.
        for gen in range(2):
            for ind in range(3):
                seeds = trial_seeds(cfg.seed, gen, 0, ind, common_random_numbers=False, n=5,
                                    condition_pool_size=6)
                job = EvalJob(run_id="p", job_id=f"p:{gen}:{ind}", generation=gen, deme=0, genome=genome,
                              trial_seeds=seeds, config_digest=cfg.digest())
                res = runner.evaluate(job, worker="t")
                for t in res.trials:
                    scores.setdefault(t.seed, set()).add(t.total)
        assert set(scores) == set(condition_pool(cfg.seed, 6))
        assert runner.prewalk_sims == warm  # every job only restores
        assert len(runner._cache) == 6
        # The same genome under the same pool condition scores the same, whoever drew it.
        assert all(len(v) == 1 for v in scores.values())
        assert all(np.isfinite(t) for v in scores.values() for t in v)
