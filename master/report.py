"""`demewalk report`: one self-contained HTML page of a run, index.html and its images in one folder.

The page shows the config (key fields, digest, the full JSON, its changes), Figure 6, the first invasions, a
filmstrip of the best of the highest demes, an animation of the highest one's best, and the score
terms of every deme's best from the stored trials. It references only files it writes beside
itself, and a small inline script writes how many of its images loaded into <pre id="check">, so
a headless browser can tell that nothing is broken.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Final

import numpy as np

from demewalk.master.config_history import changes
from demewalk.master.export import Best, VizError, demes_with_best, pick_best
from demewalk.master.html_page import IMAGE_CHECK, STYLE, esc, table
from demewalk.master.plots import run_figure
from demewalk.master.store import RunRecord, Store
from demewalk.worker import simulate

#: Called as progress(what, done, total) while frames are drawn.
StageProgress = Callable[[str, int, int], None]

FIGURE_FILE: Final = "fig6.png"
FILMSTRIP_FILE: Final = "filmstrip.png"
ANIMATION_FILE: Final = "walk.gif"
INDEX_FILE: Final = "index.html"

@dataclass(frozen=True, slots=True)
class ReportTimes:
    """Wall time (s) spent on each part of a report."""

    figure_s: float
    record_s: float
    filmstrip_s: float
    animation_s: float
    total_s: float


def _num(x: float | None, digits: int = 2) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def config_rows(run: RunRecord) -> list[tuple[str, object]]:
    """The config fields a reader of the report wants first."""
    c = run.config()
    return [
        ("digest", run.config_digest), ("seed", c.seed), ("demes", c.evolution.n_demes),
        ("deme size N", c.evolution.deme_size), ("max alive", c.evolution.max_alive),
        ("migration step sd (demes)", c.evolution.migration_step_sd),
        ("threshold fraction", c.evolution.threshold_fraction), ("single deme", c.evolution.single_deme),
        ("trials per individual", c.trial.n_trials),
        ("push impulse (N s)", f"{c.trial.push_impulse_min_n_s}-{c.trial.push_impulse_max_n_s}"),
        ("walk (s)", c.trajectory.duration_s), ("physics (Hz)", c.world.physics_hz),
        ("control step (s)", c.world.control_dt_s), ("solver iterations", c.world.solver_iterations),
    ]


def config_change_rows(store: Store, run: RunRecord) -> list[tuple[object, ...]]:
    """Each config change of the run: from which generation, old and new digest, the fields it changed."""
    return [(c.record.generation, c.record.old_digest[:12], c.record.new_digest[:12],
             "unknown (the old config is not in the store)" if c.fields is None
             else "; ".join(f"{f.name}: {json.dumps(f.old)} -> {json.dumps(f.new)}" for f in c.fields))
            for c in changes(store, run)]


def invasion_rows(store: Store, run: RunRecord) -> list[tuple[object, ...]]:
    """First invasion of each deme: deme, generation, evaluations so far, founder, score."""
    return [(i.deme, i.generation, i.evaluations_so_far, i.individual_id, _num(i.score))
            for i in store.invasions(run.id)]


def term_rows(bests: Sequence[Best]) -> tuple[list[str], list[list[object]]]:
    """Header and rows: each deme's best, its score and the mean of every stored score term."""
    if not bests:
        return [], []
    weights = [simulate.score_weights(b.config) for b in bests]
    # A config change may have changed the weights between the bests' generations: the header can
    # name one weight per term only when they all share it; otherwise each row names its config.
    uniform = all(w == weights[0] for w in weights)
    header = ["deme", "generation", "individual", "score", "trials", "falls", "survived (s)"]
    header += [f"{t} (weight {weights[0][t]:+g})" if uniform else t for t in simulate.score_terms()]
    if not uniform:
        header.append("score weights of config")
    rows: list[list[object]] = []
    for b in bests:
        e = b.evaluation
        means = [float(np.mean([tr.terms.get(t, np.nan) for tr in e.trials])) for t in simulate.score_terms()]
        rows.append([e.deme, e.generation, b.individual.id, _num(e.score), len(e.trials),
                     sum(tr.fell for tr in e.trials),
                     _num(float(np.mean([tr.time_survived_s for tr in e.trials]))),
                     *(_num(m, 3) for m in means)])
        if not uniform:
            rows[-1].append(b.config.digest()[:12])
    return header, rows


def record_bests(bests: Sequence[Best]) -> list[simulate.WalkRecord]:
    """Each best's walk from its first trial seed; one TrialRunner per config among them."""
    records: dict[int, simulate.WalkRecord] = {}
    for digest in dict.fromkeys(b.config.digest() for b in bests):
        mine = [i for i, b in enumerate(bests) if b.config.digest() == digest]
        with simulate.trial_runner(bests[mine[0]].config) as runner:
            for i in mine:
                b = bests[i]
                records[i] = simulate.record_walk(runner, b.genome, b.evaluation.deme, b.first_seed)
    return [records[i] for i in range(len(bests))]


def differences(bests: Sequence[Best], records: Sequence[simulate.WalkRecord]) -> list[str]:
    """A line for every walk that did not score what its stored first trial did.

    The store does not keep the balance network or the code version; a different one changes
    the walk, and this is how it shows.
    """
    return [f"deme {b.evaluation.deme}: this walk scored {r.result.total:.4f}, the stored trial "
            f"{b.evaluation.trials[0].total:.4f} (another balance network or demewalk version?)"
            for b, r in zip(bests, records, strict=True) if r.result.total != b.evaluation.trials[0].total]


def build_report(
    store: Store,
    run: RunRecord,
    out_dir: Path,
    *,
    n_rows: int = 3,
    n_frames: int = 8,
    strip_camera: simulate.Camera | None = None,
    anim_camera: simulate.Camera | None = None,
    progress: StageProgress | None = None,
) -> tuple[Path, ReportTimes]:
    """Write index.html and its images into out_dir; returns the page and the time each part took."""
    t0 = time.perf_counter()
    fig = run_figure(store, run)  # first: a run with nothing to show fails before any work
    have = demes_with_best(store, run)
    if not have:
        raise VizError(f"run {run.name!r} has no stored best in any deme yet")
    out_dir.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_dir / FIGURE_FILE)
    t1 = time.perf_counter()
    bests = [pick_best(store, run, d) for d in have]
    shown = bests[-n_rows:][::-1]  # the highest demes first, as the paper's rows go from the top
    records = record_bests(shown)
    rows = [simulate.FilmRow(rec, b.label) for rec, b in zip(records, shown, strict=True)]
    t2 = time.perf_counter()

    def stage(what: str) -> Callable[[int, int], None] | None:
        return None if progress is None else (lambda done, total: progress(what, done, total))

    strip = simulate.filmstrip(rows, strip_camera or simulate.Camera(240, 180), n_frames, stage("filmstrip"))
    strip.save(out_dir / FILMSTRIP_FILE)
    t3 = time.perf_counter()
    top = shown[0]
    frames, frame_ms = simulate.animation_frames(rows[0].record, anim_camera or simulate.Camera(), title=top.label,
                                        progress=stage("animation"))
    simulate.write_animation(frames, out_dir / ANIMATION_FILE, frame_ms)
    t4 = time.perf_counter()
    page = _page(store, run, bests, shown, strip.size, frames[0].size, differences(shown, records))
    index = out_dir / INDEX_FILE
    index.write_text(page, encoding="utf-8")
    return index, ReportTimes(t1 - t0, t2 - t1, t3 - t2, t4 - t3, time.perf_counter() - t0)


def _page(
    store: Store,
    run: RunRecord,
    bests: Sequence[Best],
    shown: Sequence[Best],
    strip_size: tuple[int, int],
    anim_size: tuple[int, int],
    differ: Sequence[str],
) -> str:
    stats = store.deme_stats(run.id)
    n_gen = stats[-1].generation + 1
    # Occupied and invaded differ: a migrant occupies a deme before (or without) reproducing in it.
    occupied = max(s.deme for s in stats if s.occupancy > 0)
    evo = run.config().evolution
    home = evo.n_demes - 1 if evo.single_deme else 0  # founded, so invaded from the start
    invaded = max((i.deme for i in store.invasions(run.id)), default=home)
    inv = invasion_rows(store, run)
    th, tr = term_rows(bests)
    cfg_json = json.dumps(run.config().model_dump(mode="json"), indent=1, sort_keys=True)
    changed = config_change_rows(store, run)
    made = datetime.now(UTC).isoformat(timespec="seconds")
    shown_txt = ", ".join(str(b.evaluation.deme) for b in shown)
    parts = [
        "<!doctype html>", '<html lang="en"><head><meta charset="utf-8">',
        f"<title>demewalk run {esc(run.name)}</title>", STYLE, "</head><body>",
        f"<h1>demewalk run {esc(run.name)}</h1>",
        f"<p>Database {esc(store.path.name)}, run id {run.id}: {n_gen} generations completed "
        f"(generation {run.generation} current), {store.count_evaluations(run.id)} evaluations, "
        f"highest deme invaded (reproduced in) {invaded}, highest ever occupied {occupied}. "
        f"Report made {made}.</p>",
        "<h2>Config</h2>", table(["field", "value"], config_rows(run), left=2),
        f"<details><summary>Full config (JSON)</summary><pre>{esc(cfg_json)}</pre></details>",
        *(["<p>The run's config changed: the config above is the one since its last change; each best "
           "below walks under the config of its own generation.</p>",
           table(["from generation", "old config", "new config", "fields changed"], changed, left=4)]
          if changed else []),
        "<h2>Progress through the demes (paper Figure 6)</h2>",
        f'<img src="{FIGURE_FILE}" alt="Mean score in each deme by generation, first invasions marked; '
        'highest deme reached">',
        "<h2>First invasions</h2>",
        table(["deme", "generation", "evaluations so far", "founder", "score"], inv) if inv
        else "<p>No deme has been invaded yet.</p>",
        f"<h2>Best walkers of the highest demes (paper Figure 7): demes {esc(shown_txt)}</h2>",
        "<p>Each row: the best individual of a deme, at the latest generation whose best is stored, "
        "walking its deme's test from the first trial seed of its evaluation.</p>",
        *(f'<p class="warn">Warning: {esc(d)}</p>' for d in differ),
        f'<img src="{FILMSTRIP_FILE}" width="{strip_size[0]}" alt="Filmstrip of the best walkers">',
        f"<h2>Animation: {esc(shown[0].label)}</h2>",
        f'<img src="{ANIMATION_FILE}" width="{anim_size[0]}" alt="Animation of the best walker">',
        "<h2>Score terms of each deme's best</h2>",
        "<p>Means over the stored trials of the raw terms (sums over 10 ms steps; time in s) with "
        "their weights; the score is the weighted sum.</p>",
        table(th, tr),
        IMAGE_CHECK,
        "</body></html>",
    ]
    return "\n".join(parts) + "\n"
