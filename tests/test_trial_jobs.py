"""Trial-size jobs: a trial run alone is the same trial inside a five-trial job, on every deme, and
the merger puts an individual back together whatever order its trials come in (a run split into
trial jobs is held to the single-process run in tests/test_run_local.py)."""

from __future__ import annotations

import numpy as np
import pytest

from demewalk.common.config import RunConfig
from demewalk.common.genome import GenomeLayout
from demewalk.common.messages import EvalJob, EvalResult, TrialResult, mean_score
from demewalk.common.seeding import trial_seeds
from demewalk.master.dispatch.split import Merger, should_split, split
from demewalk.master.export import controller_path, load_controller
from demewalk.worker.trial import TrialRunner


def _dump(results: list[EvalResult]) -> list[dict[str, object]]:
    return [r.model_dump(exclude={"worker", "wall_time_s"}) for r in results]


def test_a_trial_alone_is_the_same_trial_inside_a_five_trial_job_on_every_deme() -> None:
    """The shipped walker (it walks every test to its end, so the longest walks are compared) and a
    random genome (it falls), on each of the 19 demes: one five-trial job in one world, against
    one of its trials as a single job in another world (trial d mod 5 on deme d, so each place in
    the job is taken), in reverse order, after the other genome's. Merging whole split jobs: below,
    and the split run against the single-process run in test_run_local."""
    cfg = RunConfig()
    layout = GenomeLayout.from_config(cfg.trajectory, cfg.network)
    _, walker = load_controller(controller_path("walker"))
    rng = np.random.default_rng(5)
    genomes = [walker.astype(np.float32), rng.normal(0, 0.3, layout.n_weights).astype(np.float32)]
    # The pre-walk does not depend on the deme: one set of seeds for all of them keeps the test short.
    seeds = trial_seeds(cfg.seed, 3, 0, 0, common_random_numbers=True, n=5)
    jobs = [EvalJob(run_id="t", job_id=f"t:{d}:{i}", generation=3, deme=d, genome=layout.to_bytes(g),
                    trial_seeds=seeds, config_digest=cfg.digest())
            for d in range(cfg.evolution.n_demes) for i, g in enumerate(genomes)]
    alone = [p for p in split(jobs) if p.job_id.endswith(f"#{p.deme % len(seeds)}")]
    assert len(alone) == len(jobs) and {p.deme for p in alone} == set(range(cfg.evolution.n_demes))
    with TrialRunner(cfg) as whole_world, TrialRunner(cfg) as trial_world:
        whole = {j.job_id: whole_world.evaluate(j) for j in jobs}
        pieces = {p.job_id: trial_world.evaluate(p) for p in reversed(alone)}
        assert trial_world.native_walks > 0, "the compiled walk is what is compared"
    for p in alone:
        job_id, k = p.job_id.split("#")
        (trial,) = pieces[p.job_id].trials
        assert trial.model_dump() == whole[job_id].trials[int(k)].model_dump(), p.job_id
    assert {r.trials[0].time_survived_s for j, r in whole.items() if j.endswith(":0")} != {0.0}


def _result(job_id: str, seed: int, total: float, worker: str = "w") -> EvalResult:
    t = TrialResult(seed=seed, time_survived_s=1.0, test_length_s=2.0, fell=False, diverged=False,
                    terms={"time": total}, total=total)
    return EvalResult(run_id="r", job_id=job_id, score=total, trials=(t,), worker=worker, wall_time_s=0.5)


def test_the_merger_puts_an_individual_back_in_seed_order_whatever_order_its_trials_arrive() -> None:
    job = EvalJob(run_id="r", job_id="r:4:17", generation=4, deme=2, genome=b"\0" * 8, trial_seeds=(11, 12, 13),
                  config_digest="c" * 64, individual_id=17)
    parts = split([job])
    assert [p.job_id for p in parts] == ["r:4:17#0", "r:4:17#1", "r:4:17#2"]
    assert [p.individual_id for p in parts] == [17, 17, 17]  # what the engine stores its result under
    assert [p.trial_seeds for p in parts] == [(11,), (12,), (13,)]
    totals = [0.1, 0.7, 0.2]
    for order in ([2, 0, 1], [0, 1, 2], [1, 2, 0]):
        m = Merger.of([job])
        outs = [m.add(_result(f"r:4:17#{k}", 11 + k, totals[k], worker=f"w{k % 2}")) for k in order]
        assert outs[:2] == [None, None]
        whole = outs[2]
        assert whole is not None and whole.job_id == "r:4:17"
        assert [t.seed for t in whole.trials] == [11, 12, 13]
        assert whole.score == mean_score(whole.trials) == float(np.mean(totals))
        assert whole.worker == "w0+w1" and whole.wall_time_s == 1.5
    with pytest.raises(ValueError, match="not a trial"):
        Merger.of([job]).add(_result("r:4:17#3", 14, 0.0))
    with pytest.raises(ValueError, match="not a trial"):
        Merger.of([job]).add(_result("r:4:18#0", 11, 0.0))
    with pytest.raises(ValueError, match="not a trial"):
        Merger.of([job]).add(_result("r:4:17#²", 11, 0.0))


def test_auto_splits_only_when_the_workers_would_have_few_jobs_each() -> None:
    assert not should_split("auto", 120, 2) and not should_split("auto", 120, 30)
    assert should_split("auto", 120, 31) and should_split("auto", 120, 256)
    assert not should_split("auto", 3, 2) and not should_split("auto", 60, 15), "a few workers keep whole jobs"
    assert should_split("on", 120, 1) and not should_split("off", 120, 256)
