"""The best individual's time survived in the whole walking task, over a run's evaluations.

A deme's score only says how an individual did on that deme's test. To compare a ladder run with a
single-deme run, and one generation with another, the stored best of every deme in a generation is
tried again on the whole task (the last deme's test: the full walk and the balancing after it)
under one fixed set of held-out trial conditions, the same for every generation and every run. The
point of a generation is its best such individual, by mean time survived, then by mean score,
then by the higher deme.

This is a measurement after the fact: it reads the store and runs trials, and stores nothing. It
is deterministic: the same file and arguments give the same points.
"""

from __future__ import annotations

import csv
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from itertools import groupby
from pathlib import Path
from typing import TYPE_CHECKING, Final

import numpy as np

from demewalk.common.deme_tests import ladder
from demewalk.common.seeding import held_out_seeds
from demewalk.master.export import VizError, config_at
from demewalk.master.local import LocalEvaluator, TrialCase
from demewalk.master.store import RunRecord, Store

if TYPE_CHECKING:
    from matplotlib.figure import Figure

#: Trials per try on the whole task: the paper's five.
DEFAULT_TRIALS: Final = 5


@dataclass(frozen=True, slots=True)
class ProgressPoint:
    """The best on the whole task among the stored bests of one generation's demes."""

    generation: int
    evaluations: int  # evaluations done in the run up to and including this generation
    deme: int  # the deme it lived in
    individual_id: int
    time_survived_s: float  # mean over the held-out trials
    score: float  # mean total on the whole task's test
    task_length_s: float  # the whole task's length after the walk starts
    n_tried: int  # how many demes' bests were tried


def sample_generations(completed: Sequence[int], every: int) -> list[int]:
    """Every `every`-th of the completed generations, from the first, and always the last."""
    if every < 1:
        raise VizError(f"--every must be at least 1, got {every}")
    gens = sorted(completed)
    picked = gens[::every]
    if gens and picked[-1] != gens[-1]:
        picked.append(gens[-1])
    return picked


def run_progress(
    store: Store,
    run: RunRecord,
    *,
    every: int = 10,
    n_trials: int = DEFAULT_TRIALS,
    seed: int = 0,
    on_point: Callable[[ProgressPoint], None] | None = None,
) -> list[ProgressPoint]:
    """The run's best time survived in the whole task at every `every`-th completed generation."""
    if n_trials < 1:
        raise VizError(f"--trials must be at least 1, got {n_trials}")
    done = [g for g in store.generations(run.id) if g.completed_at is not None]
    if not done:
        raise VizError(f"run {run.name!r} has no completed generation yet; there is no best to try")
    so_far = dict(zip((g.generation for g in done), np.cumsum([g.n_individuals for g in done]).tolist(), strict=True))
    bests: dict[int, list[tuple[int, int]]] = {}
    for s in store.deme_stats(run.id):
        if s.best_individual is not None:
            bests.setdefault(s.generation, []).append((s.deme, s.best_individual))
    seeds = held_out_seeds(seed, n_trials)
    sampled = [(g, config_at(store, run, g)) for g in sample_generations([g.generation for g in done], every)]
    points: list[ProgressPoint] = []
    # One evaluator for each run of sampled generations under one config (a run's config may change).
    for _, same in groupby(sampled, key=lambda gc: gc[1].digest()):
        same_cfg = list(same)
        cfg = same_cfg[0][1]
        tests = ladder(cfg)
        task, whole = tests[-1], len(tests) - 1  # the last deme's test is the whole task
        with LocalEvaluator(cfg, in_process=True) as evaluate:
            for g, _ in same_cfg:
                tried: list[tuple[int, int]] = []  # (deme, individual id)
                cases: list[TrialCase] = []
                for deme, ind_id in sorted(bests.get(g, [])):
                    genome = store.individual(run.id, ind_id).genome
                    if genome is not None:
                        tried.append((deme, ind_id))
                        cases.append(TrialCase(g, whole, genome))
                best: tuple[float, float, int, int] | None = None
                for (deme, ind_id), trials in zip(tried, evaluate.trials(run.name, cases, seeds), strict=True):
                    t = float(np.mean([tr.time_survived_s for tr in trials]))
                    sc = float(np.mean([tr.total for tr in trials]))
                    if best is None or (t, sc, deme) > best[:3]:  # ties go to the higher deme
                        best = (t, sc, deme, ind_id)
                if best is None:
                    continue
                point = ProgressPoint(g, int(so_far[g]), best[2], best[3], round(best[0], 6), round(best[1], 6),
                                      float(task.end_s), len(tried))
                points.append(point)
                if on_point is not None:
                    on_point(point)
    if not points:
        raise VizError(f"run {run.name!r} has no stored best genome in any completed generation")
    return points


def write_csv(series: Sequence[tuple[str, Sequence[ProgressPoint]]], path: Path) -> Path:
    """One row per point, with the run's label first."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fields = ["run", *ProgressPoint.__dataclass_fields__]
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for label, points in series:
            for p in points:
                w.writerow({"run": label, **asdict(p)})
    return path


def progress_figure(series: Sequence[tuple[str, Sequence[ProgressPoint]]]) -> Figure:
    """Time survived in the whole task (s) against evaluations, one line per run."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8.0, 4.5), dpi=100, layout="constrained")
    ax = fig.subplots()
    length = 0.0
    for label, points in series:
        x = [p.evaluations for p in points]
        y = [p.time_survived_s for p in points]
        ax.plot(x, y, marker="." if len(points) < 40 else None, lw=1.4, label=label, gid=f"progress-{label}")
        length = max(length, *(p.task_length_s for p in points))
    ax.axhline(length, color="grey", ls=":", lw=1.0, label=f"whole task ({length:.1f} s)")
    ax.set_xlabel("evaluations")
    ax.set_ylabel("time survived in the whole task (s)")
    ax.set_ylim(0.0, length * 1.05)
    ax.set_title("Best individual on the whole walking task (held-out trials)")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize="small")
    return fig
