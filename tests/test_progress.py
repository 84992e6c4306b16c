"""`demewalk progress`: stored bests tried again on the whole task, over a real tiny run."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from demewalk.common.seeding import held_out_seeds, trial_seeds
from demewalk.master.export import VizError, pick_run
from demewalk.master.progress import run_progress, sample_generations
from demewalk.worker.trial import TrialRunner
from tests import viz_fixtures as vf
from tests.viz_fixtures import assert_clean_failure, run_cli

tiny_db, tiny_store, empty_db = vf.tiny_db, vf.tiny_store, vf.empty_db


def test_sampling_keeps_every_nth_and_the_last() -> None:
    assert sample_generations([0, 1, 2, 3, 4], 2) == [0, 2, 4]
    assert sample_generations([0, 1, 2, 3], 2) == [0, 2, 3]
    assert sample_generations([3, 0, 2, 1], 10) == [0, 3]
    with pytest.raises(VizError, match="--every"):
        sample_generations([0, 1], 0)


def test_held_out_seeds_are_fixed_and_none_of_a_runs() -> None:
    assert held_out_seeds(0, 5) == held_out_seeds(0, 5)
    assert held_out_seeds(0, 5) != held_out_seeds(1, 5)
    run_seeds = {s for g in range(5) for d in range(19)
                 for s in trial_seeds(0, g, d, 0, common_random_numbers=True)}
    assert not run_seeds & set(held_out_seeds(0, 5))


def test_each_point_is_the_best_of_its_generations_demes_on_the_whole_task(tiny_store) -> None:
    run = pick_run(tiny_store, None)
    points = run_progress(tiny_store, run, every=1, n_trials=2, seed=3)
    done = [g for g in tiny_store.generations(run.id) if g.completed_at is not None]
    assert [p.generation for p in points] == [g.generation for g in done]
    assert [p.evaluations for p in points] == np.cumsum([g.n_individuals for g in done]).tolist()
    cfg = run.config()
    seeds = held_out_seeds(3, 2)
    with TrialRunner(cfg) as runner:
        task = runner.tests[-1]
        for p in points:
            assert p.task_length_s == task.end_s
            assert 0.0 <= p.time_survived_s <= task.end_s
            stats = [s for s in tiny_store.deme_stats(run.id, p.generation) if s.best_individual is not None]
            assert p.n_tried == len(stats) and p.deme in {s.deme for s in stats}
            # Recompute every deme's best by hand: the point must be the top one, with its figures.
            tried = []
            for s in stats:
                ind = tiny_store.individual(run.id, s.best_individual)
                genome = runner.layout.from_bytes(ind.genome)
                trials = [runner.run_trial(genome, task, seed) for seed in seeds]
                tried.append((float(np.mean([t.time_survived_s for t in trials])),
                              float(np.mean([t.total for t in trials])), s.deme, s.best_individual))
            top = max(tried)
            assert (p.deme, p.individual_id) == (top[2], top[3])
            assert p.time_survived_s == pytest.approx(top[0], abs=1e-6)
            assert p.score == pytest.approx(top[1], abs=1e-6)


def test_the_command_prints_writes_csv_and_a_figure_and_repeats_itself(tiny_db: Path, tmp_path: Path) -> None:
    png, table = tmp_path / "progress.png", tmp_path / "progress.csv"
    res = run_cli("progress", tiny_db, tiny_db, "--every", "2", "--trials", "1", "--out", png, "--csv", table)
    assert res.code == 0, res.err
    assert png.stat().st_size > 5000
    rows = list(csv.DictReader(table.open()))
    labels = {r["run"] for r in rows}
    assert labels == {f"{tiny_db.stem}:{vf.TINY_RUN}"}  # both files are the same run: one label
    assert len(rows) == 2 * len(sample_generations(list(range(vf.TINY_GENERATIONS)), 2))
    again = tmp_path / "again.csv"
    assert run_cli("progress", tiny_db, "--every", "2", "--trials", "1", "--csv", again).code == 0
    first = rows[: len(rows) // 2]
    assert [{k: v for k, v in r.items() if k != "run"} for r in csv.DictReader(again.open())] == [
        {k: v for k, v in r.items() if k != "run"} for r in first]


def test_bad_input_gets_one_clear_line(tiny_db: Path, empty_db: Path, tmp_path: Path) -> None:
    assert_clean_failure(run_cli("progress", empty_db), "no completed generation")
    assert_clean_failure(run_cli("progress", tiny_db, "--every", "0"), "--every")
    assert_clean_failure(run_cli("progress", tiny_db, "--trials", "0"), "--trials")
    assert_clean_failure(run_cli("progress", tiny_db, "--out", tmp_path / "x.gif"), "x.gif")
    assert_clean_failure(run_cli("progress", tmp_path / "missing.db"), "missing.db")


def test_the_results_script_tables_a_real_run(tiny_db: Path, tmp_path: Path) -> None:
    import subprocess
    import sys

    table = tmp_path / "p.csv"
    assert run_cli("progress", tiny_db, "--every", "2", "--trials", "1", "--csv", table).code == 0
    script = Path(__file__).resolve().parents[1] / "docs" / "make_results.py"
    res = subprocess.run([sys.executable, str(script), str(tiny_db), "--progress", str(table)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert f"| {vf.TINY_GENERATIONS} |" in res.stdout  # completed generations
    assert "| sum over 10 ms steps |" in res.stdout and f"{vf.TINY_RUN}: best" in res.stdout
