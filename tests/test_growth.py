"""A ladder that grows with the walk (master/growth.py): when, what, recorded, and the same on a resume."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from demewalk.common.config import ConfigError, RunConfig, apply_overrides
from demewalk.common.deme_tests import ladder
from demewalk.common.genome import GenomeLayout
from demewalk.common.messages import EvalJob, EvalResult, TrialResult
from demewalk.common.trajectories import SuggestedWalk
from demewalk.master.engine import Engine, start_run
from demewalk.master.growth import grown, top_settled
from demewalk.master.store import Store
from tests.cluster_helpers import CHEAP, tables

# A real run's retention, which keeps only each generation's best evaluation per deme.
GROWING = [*CHEAP, "evolution.grow_to_middle_steps=7", "evolution.grow_eligible_share=0.2",
           "evolution.genome_retention=population_and_best"]


def _score(job: EvalJob) -> EvalResult:
    """Every job far above any threshold, its score a function of the job alone (deme and genome)."""
    g = np.frombuffer(job.genome, dtype="<f4")
    total = 1000.0 + float(np.abs(g).sum()) + job.deme
    trials = tuple(TrialResult(seed=s, time_survived_s=1.0, test_length_s=1.0, fell=False, diverged=False,
                               terms={"time": total}, total=total) for s in job.trial_seeds)
    return EvalResult(run_id=job.run_id, job_id=job.job_id, score=total, trials=trials, worker="fake")


def _grow_run(db: Path, generations: int, stop_after: Callable[[int], bool] = lambda n: False) -> int:
    """A run seeded into its top deme, driven to `generations` as `demewalk run` is: each engine under the
    config the store holds, a new one after every stop. stop_after(n): stop once n results arrived."""
    cfg = apply_overrides(RunConfig(), GROWING)
    layout = GenomeLayout.from_config(cfg.trajectory, cfg.network)
    masters = 0
    with Store(db) as store:
        run_id = start_run(store, cfg, layout, "main", seeds=[(np.full(layout.n_weights, 0.01, np.float32), 18)])
        while store.run(run_id).generation < generations:
            masters += 1
            assert masters < 100, "the run makes no progress"
            engine = Engine(store, run_id, store.run(run_id).config(), layout, lambda jobs: iter(()))
            arrived = 0

            def batch(jobs: list[EvalJob], engine: Engine = engine) -> Iterator[EvalResult]:
                nonlocal arrived
                for job in jobs:
                    arrived += 1
                    if stop_after(arrived):
                        engine.request_stop()
                    yield _score(job)

            engine.evaluate_batch = batch
            engine.run(generations)
    return masters


@pytest.fixture(scope="module")
def grown_once(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    """A growing run driven to generation 12 without a stop, and how many engines it took."""
    db = tmp_path_factory.mktemp("growth") / "once.db"
    return db, _grow_run(db, 12)


def test_a_growth_is_recorded_with_why_and_the_ladder_follows_the_walk(grown_once):
    with Store(grown_once[0], create=False) as store:
        run = store.run_by_name("main")
        changes = store.config_changes(run.id)
        assert [(c.config().trajectory.n_middle_steps, c.config().evolution.n_demes) for c in changes] == [
            (5, 25), (7, 31)]
        # The first growth: the seeds settled deme 18 in generation 0, so generation 1 runs the longer walk.
        assert changes[0].generation == 1 and changes[0].note.startswith("growth: ")
        assert "generation 0" in changes[0].note and "from 3 to 5 middle steps (19 -> 25 demes)" in changes[0].note
        assert changes[1].generation > changes[0].generation and "deme 24" in changes[1].note
        assert run.config().trajectory.n_middle_steps == 7  # grown to its end, and no further
        # Everyone kept their place: the first generation after the growth is the one its life cycle made.
        after = store.population(run.id, changes[0].generation)
        assert max(r.deme for r in after) <= 18 + 1  # one step of migration from the old top at most
        # Jobs of a grown generation are tested on the grown ladder's demes, up to the new top.
        assert max(e.deme for e in store.evaluations(run.id)) > 24


def test_a_resumed_run_grows_the_same(tmp_path, grown_once):
    db, once = grown_once
    # Stopped every 23 results, mid-generation, and resumed each time by a new engine.
    many = _grow_run(tmp_path / "resumed.db", 12, stop_after=lambda n: n % 23 == 0)
    assert many > once
    assert tables(tmp_path / "resumed.db") == tables(db)


def test_growth_rule_counts_residents_at_the_threshold_not_a_waived_deme():
    cfg = apply_overrides(RunConfig(), ["evolution.grow_to_middle_steps=5"])  # deme_size 30, share 0.5: 15
    assert top_settled(cfg, 15, 40.0, 40.0)
    assert not top_settled(cfg, 14, 45.0, 40.0)
    # All 30 "eligible" with the best below the threshold: the life cycle waived it (nobody reproduced).
    assert not top_settled(cfg, 30, 39.99, 40.0) and not top_settled(cfg, 30, None, 40.0)


def test_grown_walks_keep_the_first_ten_tests_and_stop_at_the_end():
    cfg = apply_overrides(RunConfig(), ["evolution.grow_to_middle_steps=9", "evolution.grow_by_middle_steps=4"])
    longer = grown(cfg)
    assert longer is not None and longer.trajectory.n_middle_steps == 7 and longer.evolution.n_demes == 31
    # The first ten demes keep their tests: the same times on the same motion, which the longer walk
    # leaves only within deme 10's test, as the shorter one's closing half step begins.
    assert ladder(longer)[:11] == ladder(cfg)[:11]
    short, long_ = SuggestedWalk(cfg.trajectory), SuggestedWalk(longer.trajectory)
    t_s = np.arange(0.0, ladder(cfg)[10].end_s, 0.01)
    apart = np.abs(short.joints_at(t_s) - long_.joints_at(t_s)).max(axis=1) > 0.0
    assert not apart[t_s <= ladder(cfg)[9].end_s + 1e-9].any() and apart.any()
    last = grown(longer)
    assert last is not None and last.trajectory.n_middle_steps == 9  # at most grow_to
    assert grown(last) is None and grown(RunConfig()) is None


def test_a_stored_config_without_the_growth_fields_reads_as_before():
    from demewalk.common.resources import WALKER_FILE

    doc = json.loads(WALKER_FILE.read_text())
    stored = RunConfig.from_stored(doc["config"])
    assert not any(k.startswith("grow_") for k in doc["config"]["evolution"])
    assert stored.evolution.grow_to_middle_steps == 0 and grown(stored) is None
    assert stored.digest() == doc["config_digest"] == RunConfig().digest()
    growing = apply_overrides(stored, ["evolution.grow_to_middle_steps=31"])
    assert "grow_to_middle_steps" in growing.canonical_json() and growing.digest() != stored.digest()


@pytest.mark.parametrize("bad", [["evolution.grow_to_middle_steps=4"], ["evolution.grow_to_middle_steps=1"],
                                 ["evolution.grow_to_middle_steps=9", "evolution.grow_by_middle_steps=3"],
                                 ["evolution.grow_to_middle_steps=9", "evolution.single_deme=true"]])
def test_a_growth_that_cannot_be_is_refused_at_validation(bad):
    with pytest.raises(ConfigError):
        apply_overrides(RunConfig(), bad)
