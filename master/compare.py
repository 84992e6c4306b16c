"""Several runs side by side: one HTML page, with each run's own report beside it.

`demewalk report A.db B.db ... --out DIR` writes DIR/index.html, which compares the runs, and
DIR/<run>/index.html, each run's full report (master/report.py). The page holds what a reader of
several seeds of one config asks first:

- one row per run: its file, root seed, config, generations, evaluations, highest deme invaded and
  the time elapsed from its first generation's start to its last one's end (a run stopped and
  resumed counts the time it was stopped: the store keeps when each generation began and ended,
  and a stop falls inside a generation);
- the config fields in which the runs differ;
- each deme's first invasion in every run: the generation, and the evaluations before it;
- one figure of the climb: the highest deme invaded against evaluations, a line per ladder run (a
  single-deme control lives in its one deme from the start, so it has no climb to draw).

A run that cannot have a report yet (no stored best) still gets its row, with the reason. The page
references only files it writes, and writes into <pre id="check"> how many of its images loaded.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Final

from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter, MaxNLocator

from demewalk.common.config import RunConfig
from demewalk.master.config_history import changed_fields
from demewalk.master.export import VizError
from demewalk.master.html_page import IMAGE_CHECK, STYLE, esc, table
from demewalk.master.store import InvasionRecord, RunRecord, Store

CLIMB_FILE: Final = "climb.png"
INDEX_FILE: Final = "index.html"
#: Called with (store, run, folder) to write one run's own report into folder; returns its page.
RunReport = Callable[[Store, RunRecord, Path], Path]

@dataclass(frozen=True, slots=True)
class RunSummary:
    """One run's figures for the side-by-side page, read from its store."""

    file: str
    run: RunRecord
    generations_done: int  # completed generations
    evaluations: int
    invasions: tuple[InvasionRecord, ...]
    wall_s: float | None  # first generation's start to the last completed one's end (s); None: none done

    @property
    def single_deme(self) -> bool:
        """A single-deme control: it lives in its one deme from the start."""
        return self.run.config().evolution.single_deme

    @property
    def highest_invaded(self) -> int:
        """The highest deme reproduced in; a single-deme run's one deme counts from the start."""
        home = self.run.config().evolution.n_demes - 1 if self.single_deme else 0
        return max((i.deme for i in self.invasions), default=home)


def summarize(store: Store, run: RunRecord) -> RunSummary:
    """The run's row: what its store says now."""
    gens = store.generations(run.id)
    done = [g for g in gens if g.completed_at is not None]
    wall = (max(g.completed_at for g in done if g.completed_at is not None) - gens[0].created_at) if done else None
    return RunSummary(store.path.name, run, len(done), store.count_evaluations(run.id),
                      tuple(store.invasions(run.id)), wall)


def folder_names(summaries: Sequence[RunSummary]) -> list[str]:
    """One folder per run for its own report: the run's name, or file and name where names repeat."""
    names = [s.run.name for s in summaries]
    out = [n if names.count(n) == 1 else f"{Path(s.file).stem}-{n}" for n, s in zip(names, summaries, strict=True)]
    if len(set(out)) != len(out):
        raise VizError("two of the runs have the same file name and run name; give each run once")
    return out


def climb_figure(summaries: Sequence[RunSummary]) -> Figure:
    """The highest deme invaded against the run's evaluations, a step line per run."""
    fig = Figure(figsize=(9.0, 4.5), dpi=100)
    ax = fig.add_subplot()
    for s in (s for s in summaries if not s.single_deme):
        top = 0
        xs, ys = [0], [top]
        for inv in sorted(s.invasions, key=lambda i: (i.evaluations_so_far, i.deme)):
            if inv.deme > top:
                top = inv.deme
                xs.append(inv.evaluations_so_far)
                ys.append(top)
        xs.append(s.evaluations)
        ys.append(ys[-1])
        ax.step(xs, ys, where="post", linewidth=1.8, label=f"{s.run.name} (seed {s.run.root_seed})")
    ax.set_xlabel("evaluations")
    ax.set_ylabel("highest deme invaded")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:,.0f}"))
    ax.set_xlim(left=0)
    ax.grid(alpha=0.3)
    if ax.get_lines():
        ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    return fig


def differing_fields(summaries: Sequence[RunSummary]) -> list[tuple[str, list[object]]]:
    """Config fields (dotted names) whose values are not the same in every run: name, value per run."""
    if len(summaries) < 2:
        return []
    first = summaries[0].run.config()
    names: set[str] = set()
    for s in summaries[1:]:
        names.update(f.name for f in changed_fields(first, s.run.config()))
    return [(name, [_value(s.run.config(), name) for s in summaries]) for name in sorted(names)]


def _value(cfg: RunConfig, dotted: str) -> object:
    node: object = cfg.model_dump(mode="json")
    for part in dotted.split("."):
        node = node.get(part) if isinstance(node, dict) else None
    return node


def _hours(s: float | None) -> str:
    return "-" if s is None else f"{s / 3600:.2f} h"


def build_comparison(stores: Sequence[Store], runs: Sequence[RunRecord], out_dir: Path,
                     run_report: RunReport | None) -> Path:
    """Write the side-by-side page into out_dir, and each run's own report (if run_report) beside it."""
    summaries = [summarize(st, r) for st, r in zip(stores, runs, strict=True)]
    folders = folder_names(summaries)
    out_dir.mkdir(parents=True, exist_ok=True)
    fig = climb_figure(summaries)
    fig.savefig(out_dir / CLIMB_FILE)
    links: list[str] = []
    for st, s, folder in zip(stores, summaries, folders, strict=True):
        if run_report is None:
            links.append('<span class="muted">not written</span>')
            continue
        try:
            run_report(st, s.run, out_dir / folder)
            links.append(f'<a href="{esc(folder)}/{INDEX_FILE}">{esc(folder)}/</a>')
        except VizError as err:
            links.append(f'<span class="muted">none: {esc(err)}</span>')
    page = _page(summaries, links)
    index = out_dir / INDEX_FILE
    index.write_text(page, encoding="utf-8")
    return index


def invasion_grid(summaries: Sequence[RunSummary]) -> list[list[object]]:
    """A row per deme invaded in any run: the deme, then per run 'generation (evaluations)' or '-'."""
    top = max((i.deme for s in summaries for i in s.invasions), default=-1)
    rows: list[list[object]] = []
    for deme in range(1, top + 1):
        row: list[object] = [deme]
        for s in summaries:
            inv = next((i for i in s.invasions if i.deme == deme), None)
            row.append("-" if inv is None else f"{inv.generation} ({inv.evaluations_so_far:,})")
        rows.append(row)
    return rows


def _page(summaries: Sequence[RunSummary], links: Sequence[str]) -> str:
    made = datetime.now(UTC).isoformat(timespec="seconds")
    names = ", ".join(s.run.name for s in summaries)
    run_rows = [[link, s.run.name, s.file, s.run.root_seed, s.run.config_digest[:12], s.generations_done,
                 f"{s.evaluations:,}", f"one deme ({s.highest_invaded})" if s.single_deme else s.highest_invaded,
                 _hours(s.wall_s)]
                for link, s in zip(links, summaries, strict=True)]
    differ = [[name, *values] for name, values in differing_fields(summaries)]
    parts = [
        "<!doctype html>", '<html lang="en"><head><meta charset="utf-8">',
        f"<title>demewalk runs side by side: {esc(names)}</title>", STYLE, "</head><body>",
        f"<h1>demewalk runs side by side: {esc(names)}</h1>",
        f"<p>{len(summaries)} runs. Page made {made}.</p>",
        "<h2>The runs</h2>",
        table(["report", "run", "file", "root seed", "config", "generations done", "evaluations",
                "highest deme invaded", "elapsed (stops included)"], run_rows, left=3, markup=1),
        "<h2>Where their configs differ</h2>",
        table(["field", *(s.run.name for s in summaries)], differ, left=1) if differ
        else "<p>Their configs are the same.</p>",
        "<h2>The climb: highest deme invaded against evaluations</h2>",
        f'<img src="{CLIMB_FILE}" alt="The highest deme invaded against evaluations, one line per run">',
        "<h2>First invasions: generation (evaluations before it)</h2>",
        table(["deme", *(s.run.name for s in summaries)], invasion_grid(summaries)),
        IMAGE_CHECK,
        "</body></html>",
    ]
    return "\n".join(parts) + "\n"
