"""The paper's Figure 6 from a run's deme statistics, and the highest deme reached over generations.

Top panel: the mean score of each occupied deme by generation, one line per deme (broken where the
deme was empty), each deme's first invasion (the first generation it reproduced) marked with a dot.
Bottom panel: the highest occupied deme and the highest invaded deme in each generation. Figures
are built on matplotlib's object API (no pyplot state) and saved as PNG, SVG or PDF by extension.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import MaxNLocator

from demewalk.master.export import VizError
from demewalk.master.store import DemeStatRecord, InvasionRecord, RunRecord, Store

FIGURE_SUFFIXES: Final = (".png", ".svg", ".pdf")
#: Default figure size (inches) and resolution (dots per inch): 900 x 700 px as PNG.
FIGSIZE_IN: Final = (9.0, 7.0)
DPI: Final = 100

Floats = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class DemeCurve:
    """A deme's mean score at every generation of the run (NaN where it had no score)."""

    deme: int
    generations: npt.NDArray[np.int64]
    means: Floats


def _generations(stats: Sequence[DemeStatRecord]) -> npt.NDArray[np.int64]:
    return np.arange(min(s.generation for s in stats), max(s.generation for s in stats) + 1)


def deme_curves(stats: Sequence[DemeStatRecord]) -> dict[int, DemeCurve]:
    """One curve per deme that ever had a mean score, by deme."""
    gens = _generations(stats)
    curves: dict[int, Floats] = {}
    for s in stats:
        if s.mean is not None and s.occupancy > 0:
            curves.setdefault(s.deme, np.full(gens.size, np.nan))[s.generation - gens[0]] = s.mean
    return {d: DemeCurve(d, gens, curves[d]) for d in sorted(curves)}


def highest_occupied(stats: Sequence[DemeStatRecord]) -> tuple[npt.NDArray[np.int64], Floats]:
    """Generations and the highest deme with residents in each (NaN if none)."""
    gens = _generations(stats)
    top = np.full(gens.size, np.nan)
    for s in stats:
        if s.occupancy > 0:
            i = s.generation - gens[0]
            top[i] = s.deme if np.isnan(top[i]) else max(top[i], s.deme)
    return gens, top


def highest_invaded(invasions: Iterable[InvasionRecord], generations: npt.NDArray[np.int64]) -> Floats:
    """The highest deme invaded by each generation; deme 0, the founders' deme, counts from the start."""
    top = np.zeros(generations.size)
    for inv in invasions:
        top[generations >= inv.generation] = np.maximum(top[generations >= inv.generation], inv.deme)
    return top


def _colour(deme: int, n_demes: int) -> tuple[float, float, float, float]:
    from matplotlib import colormaps

    if n_demes > 20:
        return tuple(colormaps["viridis"](deme / (n_demes - 1)))  # type: ignore[return-value]
    # tab20 pairs a dark and a light shade; the ten dark ones first keeps neighbouring demes apart.
    return tuple(colormaps["tab20"](2 * deme if deme < 10 else 2 * (deme - 10) + 1))  # type: ignore[return-value]


def figure6(
    stats: Sequence[DemeStatRecord],
    invasions: Sequence[InvasionRecord],
    *,
    n_demes: int,
    title: str = "",
    demes: Sequence[int] | None = None,
    figsize_in: tuple[float, float] = FIGSIZE_IN,
    dpi: int = DPI,
) -> Figure:
    """Figure 6 (mean score per deme by generation, first invasions marked) over the highest deme."""
    if not stats:
        raise VizError("no deme statistics to plot")
    curves = deme_curves(stats)
    if demes is not None:
        missing = sorted(set(demes) - set(curves))
        if missing:
            raise VizError(f"no scores for deme(s) {', '.join(map(str, missing))}; demes with scores: "
                           f"{', '.join(map(str, curves))}")
        curves = {d: c for d, c in curves.items() if d in set(demes)}
    fig = Figure(figsize=figsize_in, dpi=dpi, layout="constrained")
    ax, ax2 = fig.subplots(2, 1, sharex=True, height_ratios=(3, 1.4))
    first = {inv.deme: inv for inv in invasions}
    for d, c in curves.items():
        colour = _colour(d, n_demes)
        sparse = int(np.isfinite(c.means).sum()) < 40  # dots, so that a lone generation shows
        ax.plot(c.generations, c.means, color=colour, lw=1.4, marker="." if sparse else None,
                label=f"deme {d}", gid=f"deme-{d}")
        inv = first.get(d)
        if inv is not None and c.generations[0] <= inv.generation <= c.generations[-1]:
            y = c.means[inv.generation - c.generations[0]]
            ax.plot([inv.generation], [inv.score if np.isnan(y) else y], "o", ms=7, mfc=colour, mec="black",
                    zorder=3, gid=f"invasion-{d}")
    handles, _ = ax.get_legend_handles_labels()
    handles.append(Line2D([], [], ls="", marker="o", ms=7, mfc="white", mec="black", label="first invasion"))
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small", frameon=False)
    ax.set_ylabel("mean score in deme")
    ax.set_title(title or "Progress through the demes")
    ax.grid(alpha=0.3)
    gens, top = highest_occupied(stats)
    ax2.step(gens, top, where="mid", color="black", lw=1.5, label="highest occupied", gid="highest-occupied")
    ax2.step(gens, highest_invaded(invasions, gens), where="mid", color="tab:red", ls="--", lw=1.2,
             label="highest invaded", gid="highest-invaded")
    ax2.set_ylabel("deme")
    ax2.set_xlabel("generation")
    ax2.set_ylim(-0.5, max(n_demes - 0.5, float(np.nanmax(top)) + 0.5))
    ax2.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax2.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax2.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small", frameon=False)
    ax2.grid(alpha=0.3)
    return fig


def check_figure_path(path: Path) -> None:
    """Refuse an output name whose format is not PNG, SVG or PDF."""
    if path.suffix.lower() not in FIGURE_SUFFIXES:
        raise VizError(f"cannot write a figure as {path.name!r}: use a .png, .svg or .pdf file name")


def run_figure(store: Store, run: RunRecord, demes: Sequence[int] | None = None) -> Figure:
    """Figure 6 of a stored run; a run without a completed generation is a VizError."""
    stats = store.deme_stats(run.id)
    if not stats:
        raise VizError(f"run {run.name!r} has no completed generation yet (generation {run.generation} is "
                       "being evaluated); there is nothing to plot")
    cfg = run.config()
    title = f"Progress through the demes: run {run.name!r}, {stats[-1].generation + 1} generations"
    return figure6(stats, store.invasions(run.id), n_demes=cfg.evolution.n_demes, title=title, demes=demes)


def plot_run(store: Store, run: RunRecord, out: Path, demes: Sequence[int] | None = None) -> Path:
    """Write Figure 6 of a stored run to out (PNG, SVG or PDF by its extension)."""
    check_figure_path(out)
    fig = run_figure(store, run, demes)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    return out
