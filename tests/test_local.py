"""master/local.py and worker/simulate.py's JobPool: jobs of trials on given seeds, evaluated here or in real
spawned worker processes."""

from __future__ import annotations

import multiprocessing as mp
import signal
from pathlib import Path

import numpy as np
import pytest

from demewalk.common.genome import GenomeLayout
from demewalk.common.messages import MAX_TRIAL_SEEDS
from demewalk.common.seeding import held_out_seeds
from demewalk.master.local import LocalEvaluator, TrialCase, seed_jobs
from tests.viz_fixtures import tiny_config

CFG = tiny_config()
LAYOUT = GenomeLayout.from_config(CFG.trajectory, CFG.network)


def _cases(n: int) -> list[TrialCase]:
    """n genomes (the zero one, then small random ones) on demes 0, 1, 0, 1, ..."""
    rng = np.random.default_rng(4)
    genomes = [LAYOUT.zeros(), *(rng.normal(0.0, 0.3, LAYOUT.zeros().shape).astype(np.float32) for _ in range(n - 1))]
    return [TrialCase(generation=i, deme=i % 2, genome=LAYOUT.to_bytes(g)) for i, g in enumerate(genomes)]


def test_seed_jobs_split_the_seeds_in_order_and_keep_each_case() -> None:
    cases = _cases(2)
    seeds = tuple(range(100, 100 + 2 * MAX_TRIAL_SEEDS + 3))
    jobs = seed_jobs("r", CFG, cases, seeds)
    assert [j.job_id for j in jobs] == ["0.0", "0.1", "0.2", "1.0", "1.1", "1.2"]
    assert [len(j.trial_seeds) for j in jobs] == [MAX_TRIAL_SEEDS, MAX_TRIAL_SEEDS, 3] * 2
    for i, c in enumerate(cases):
        mine = jobs[3 * i: 3 * i + 3]
        assert tuple(s for j in mine for s in j.trial_seeds) == seeds
        assert {(j.generation, j.deme, j.genome, j.config_digest, j.run_id) for j in mine} == {
            (c.generation, c.deme, c.genome, CFG.digest(), "r")}
    assert [len(j.trial_seeds) for j in seed_jobs("r", CFG, cases[:1], seeds[:5], per_job=2)] == [2, 2, 1]
    with pytest.raises(ValueError, match="no trial seeds"):
        seed_jobs("r", CFG, cases, ())
    with pytest.raises(ValueError, match="1 to 64"):
        seed_jobs("r", CFG, cases, seeds, per_job=MAX_TRIAL_SEEDS + 1)


def _snapshot_folders(where: Path) -> list[Path]:
    return sorted(where.glob("demewalk-prewalk-*"))


def _new_children(before: set[mp.process.BaseProcess]) -> list[mp.process.BaseProcess]:
    return [p for p in mp.active_children() if p not in before]


def test_split_jobs_in_workers_give_the_trials_of_one_job_here(tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    # The workers (fresh interpreters) take their temporary directory, and so their TrialRunner's
    # snapshot folder, from TMPDIR.
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    cases, seeds = _cases(3), held_out_seeds(6, 3)
    with LocalEvaluator(CFG, in_process=True) as here:
        want = list(here.trials("r", cases, seeds))
    assert [[t.seed for t in trials] for trials in want] == [list(seeds)] * 3
    before = set(mp.active_children())
    with LocalEvaluator(CFG, 2) as there:
        got = list(there.trials("r", cases, seeds, per_job=2))  # 6 jobs of 2 and 1 seeds, finishing in any order
        jobs = seed_jobs("r", CFG, cases, seeds, per_job=2)
        in_order = list(there.evaluate(jobs, worker="verify", ordered=True))  # as `verify` asks for them
        workers = _new_children(before)
        assert _snapshot_folders(tmp_path), "the workers should keep their snapshots under TMPDIR"
    assert got == want
    assert [r.job_id for r in in_order] == [j.job_id for j in jobs] and {r.worker for r in in_order} == {"verify"}
    assert [t for r in in_order for t in r.trials] == [t for trials in want for t in trials]
    # Closed normally, every worker ended by itself and deleted its snapshot folder.
    assert len(workers) == 2 and [p.exitcode for p in workers] == [0, 0]
    assert _snapshot_folders(tmp_path) == []


def test_an_interrupt_terminates_the_workers_mid_job() -> None:
    cases, seeds = _cases(6), held_out_seeds(6, 2)
    before = set(mp.active_children())
    with pytest.raises(KeyboardInterrupt), LocalEvaluator(CFG, 2) as ev:
        next(ev.trials("r", cases, seeds))
        workers = _new_children(before)
        raise KeyboardInterrupt
    assert len(workers) == 2 and [p.exitcode for p in workers] == [-signal.SIGTERM] * 2
