"""Figure 6: the curves are the stored deme means, invasions sit where they happened, files are real images."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from demewalk.master.export import VizError, pick_run
from demewalk.master.plots import (
    DPI,
    FIGSIZE_IN,
    deme_curves,
    figure6,
    highest_invaded,
    highest_occupied,
    plot_run,
    run_figure,
)
from demewalk.master.store import DemeStatRecord, InvasionRecord
from tests import viz_fixtures as vf
from tests.viz_fixtures import assert_clean_failure, pixel_std, run_cli

tiny_db, tiny_store, empty_db, foreign_db = vf.tiny_db, vf.tiny_store, vf.empty_db, vf.foreign_db


def _stat(g: int, d: int, mean: float | None, occ: int = 5) -> DemeStatRecord:
    return DemeStatRecord(1, g, d, occ, occ, occ, mean, mean, mean, None, None)


def _lines(fig, gid_prefix: str) -> dict[str, object]:
    return {ln.get_gid(): ln for ax in fig.axes for ln in ax.get_lines() if (ln.get_gid() or "").startswith(gid_prefix)}


def test_curves_break_where_a_deme_was_empty():
    stats = [_stat(0, 0, 1.0), _stat(1, 0, 2.0), _stat(1, 1, 5.0), _stat(2, 0, 3.0), _stat(3, 1, 6.0),
             _stat(3, 0, None)]
    curves = deme_curves(stats)
    assert list(curves) == [0, 1]
    assert list(curves[0].generations) == [0, 1, 2, 3]
    np.testing.assert_array_equal(curves[0].means, [1.0, 2.0, 3.0, np.nan])
    np.testing.assert_array_equal(curves[1].means, [np.nan, 5.0, np.nan, 6.0])
    gens, top = highest_occupied(stats)
    np.testing.assert_array_equal(top, [0, 1, 0, 1])
    invaded = highest_invaded([InvasionRecord(1, 1, 1, 40, 7, 5.0), InvasionRecord(1, 3, 3, 90, 9, 8.0)], gens)
    np.testing.assert_array_equal(invaded, [0, 1, 1, 3])


def test_figure_lines_are_the_stored_means(tiny_store):
    run = pick_run(tiny_store, None)
    stats = tiny_store.deme_stats(run.id)
    invasions = tiny_store.invasions(run.id)
    assert invasions, "the tiny run should invade at least one deme"
    fig = run_figure(tiny_store, run)
    lines = _lines(fig, "deme-")
    assert set(lines) == {f"deme-{s.deme}" for s in stats if s.mean is not None}
    for s in stats:
        x, y = lines[f"deme-{s.deme}"].get_data()
        assert y[list(x).index(s.generation)] == pytest.approx(s.mean)
    marks = _lines(fig, "invasion-")
    assert set(marks) == {f"invasion-{i.deme}" for i in invasions}
    for inv in invasions:
        x, y = marks[f"invasion-{inv.deme}"].get_data()
        mean = next(s.mean for s in stats if s.deme == inv.deme and s.generation == inv.generation)
        assert (x[0], y[0]) == (inv.generation, pytest.approx(mean))
    x, y = _lines(fig, "highest-occupied")["highest-occupied"].get_data()
    for g, top in zip(x, y, strict=True):
        assert top == max(s.deme for s in stats if s.generation == g and s.occupancy > 0)


def test_only_the_asked_demes_are_drawn(tiny_store):
    run = pick_run(tiny_store, None)
    fig = run_figure(tiny_store, run, demes=[0])
    assert set(_lines(fig, "deme-")) == {"deme-0"}
    with pytest.raises(VizError, match="demes with scores: 0"):
        run_figure(tiny_store, run, demes=[17])


@pytest.mark.parametrize("suffix, magic", [(".png", b"\x89PNG"), (".svg", b"<?xml"), (".pdf", b"%PDF")])
def test_plot_files_by_extension(tiny_store, tmp_path: Path, suffix: str, magic: bytes):
    out = plot_run(tiny_store, pick_run(tiny_store, None), tmp_path / f"fig{suffix}")
    assert out.read_bytes().startswith(magic)
    if suffix == ".png":
        img = Image.open(out)
        assert img.size == (round(FIGSIZE_IN[0] * DPI), round(FIGSIZE_IN[1] * DPI))
        assert pixel_std(np.asarray(img.convert("RGB"))) > 10.0


def test_figure_without_statistics_is_an_error():
    with pytest.raises(VizError):
        figure6([], [], n_demes=3)


def test_cli_plot_writes_the_figure(tiny_db, tmp_path: Path):
    out = tmp_path / "sub" / "deme-scores.png"
    res = run_cli("plot", tiny_db, "--out", out)
    assert res.code == 0, res.err
    assert Image.open(out).size == (900, 700)


def test_cli_plot_refuses_bad_input(tiny_db, empty_db, foreign_db, tmp_path: Path):
    assert_clean_failure(run_cli("plot", tiny_db, "--out", tmp_path / "fig.bmp"), ".png, .svg or .pdf")
    assert_clean_failure(run_cli("plot", empty_db, "--out", tmp_path / "f.png"),
                         "run 'fresh' has no completed generation yet")
    assert_clean_failure(run_cli("plot", tiny_db, "--run", "nope", "--out", tmp_path / "f.png"),
                         "no run named 'nope'", "runs: tiny")
    assert_clean_failure(run_cli("plot", foreign_db, "--out", tmp_path / "f.png"), "not a demewalk store")
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    assert_clean_failure(run_cli("plot", text, "--out", tmp_path / "f.png"), "is not a SQLite database")
    assert_clean_failure(run_cli("plot", tmp_path / "missing.db", "--out", tmp_path / "f.png"), "does not exist")
    assert not (tmp_path / "missing.db").exists(), "a missing database must not be created"
