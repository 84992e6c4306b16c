"""The HTML report: self-contained, every image real and loaded in a headless browser, tables from the store."""

from __future__ import annotations

import re
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from demewalk.master.export import demes_with_best, pick_best, pick_run
from demewalk.master.report import ANIMATION_FILE, FIGURE_FILE, FILMSTRIP_FILE, build_report
from demewalk.master.store import Store
from demewalk.worker.render import Camera, filmstrip_size
from tests import viz_fixtures as vf
from tests.viz_fixtures import CHROMIUM, assert_clean_failure, need_chromium, pixel_std, run_cli

tiny_db, tiny_store, empty_db = vf.tiny_db, vf.tiny_store, vf.empty_db
STRIP, ANIM = Camera(160, 120), Camera(160, 120)


class _Refs(HTMLParser):
    """Every src and href in a page, and the text of its table cells."""

    def __init__(self) -> None:
        super().__init__()
        self.refs: list[str] = []
        self.imgs: list[dict[str, str | None]] = []
        self.cells: list[str] = []
        self._in_cell = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        d = dict(attrs)
        self.refs += [v for k, v in attrs if k in ("src", "href") and v]
        if tag == "img":
            self.imgs.append(d)
        self._in_cell = tag in ("td", "th")

    def handle_endtag(self, tag: str) -> None:
        self._in_cell = False

    def handle_data(self, data: str) -> None:
        if self._in_cell:
            self.cells.append(data)


@pytest.fixture(scope="module")
def report(tiny_store, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    calls: list[tuple[str, int, int]] = []
    index, times = build_report(tiny_store, pick_run(tiny_store, None), out, n_rows=2, n_frames=3,
                                strip_camera=STRIP, anim_camera=ANIM, progress=lambda *a: calls.append(a))
    return index, times, calls


def test_the_page_references_only_its_own_files(report):
    index, _, _ = report
    page = _Refs()
    page.feed(index.read_text())
    assert sorted(i["src"] for i in page.imgs) == sorted([FIGURE_FILE, FILMSTRIP_FILE, ANIMATION_FILE])
    for ref in page.refs:
        assert not re.match(r"^([a-z]+:|/)", ref), f"{ref} is not a relative reference"
        assert (index.parent / ref).is_file(), f"{ref} is missing"


def test_the_images_are_real(report, tiny_store):
    index, _, calls = report
    d = index.parent
    fig = Image.open(d / FIGURE_FILE)
    assert fig.size == (900, 700) and pixel_std(np.asarray(fig.convert("RGB"))) > 10
    strip = Image.open(d / FILMSTRIP_FILE)
    assert strip.size == filmstrip_size(STRIP, 2, 3)
    assert pixel_std(np.asarray(strip)) > 10
    gif = Image.open(d / ANIMATION_FILE)
    assert gif.size == (160, 120) and gif.n_frames > 5
    stages = {c[0] for c in calls}
    assert stages == {"filmstrip", "animation"}
    assert ("filmstrip", 6, 6) in calls


def test_the_tables_come_from_the_store(report, tiny_store):
    index, _, _ = report
    run = pick_run(tiny_store, None)
    html = index.read_text()
    page = _Refs()
    page.feed(html)
    assert run.config_digest in page.cells
    for inv in tiny_store.invasions(run.id):
        row = [str(inv.deme), str(inv.generation), str(inv.evaluations_so_far), str(inv.individual_id)]
        assert any(page.cells[i: i + 4] == row for i in range(len(page.cells))), row
    # The header's highest invaded deme is the last row of the first-invasions table, not an occupied one.
    top = max((inv.deme for inv in tiny_store.invasions(run.id)), default=0)
    occupied = max(s.deme for s in tiny_store.deme_stats(run.id) if s.occupancy > 0)
    assert f"highest deme invaded (reproduced in) {top}, highest ever occupied {occupied}." in html
    demes = demes_with_best(tiny_store, run)
    for d in demes:
        best = tiny_store.best(run.id, d)
        assert best is not None
        assert f"{best[1].score:.2f}" in page.cells
    assert f"support (weight -{vf.tiny_config().score.support_weight:g})" in page.cells
    assert 'class="warn"' not in html, "the walks shown reproduce their stored trials"


def test_a_browser_loads_every_image(report, tmp_path: Path):
    need_chromium()
    index, _, _ = report
    cmd = [str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={tmp_path}",
           "--virtual-time-budget=5000", "--dump-dom", index.resolve().as_uri()]
    dom = subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=True).stdout
    m = re.search(r'<pre id="check">([^<]*)</pre>', dom)
    assert m is not None, dom[-500:]
    assert m.group(1) == "images: 3 loaded, 0 broken, 3 in all"


def test_a_broken_page_would_be_seen(report, tmp_path: Path):
    """The browser check can fail: a copy of the page without its GIF reports it broken."""
    need_chromium()
    index, _, _ = report
    copy = tmp_path / "page"
    copy.mkdir()
    (copy / "index.html").write_text(index.read_text())
    for name in (FIGURE_FILE, FILMSTRIP_FILE):
        (copy / name).write_bytes((index.parent / name).read_bytes())
    cmd = [str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
           f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=5000", "--dump-dom",
           (copy / "index.html").as_uri()]
    dom = subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=True).stdout
    assert "images: 2 loaded, 1 broken, 3 in all" in dom


def test_cli_report_of_a_run_without_results(empty_db: Path, tmp_path: Path):
    assert_clean_failure(run_cli("report", empty_db, "--out", tmp_path / "r"), "no completed generation yet")
    assert not (tmp_path / "r").exists()


def test_cli_report(tiny_db, tmp_path: Path):
    res = run_cli("report", tiny_db, "--out", tmp_path / "r", "--rows", 1, "--frames", 2)
    assert res.code == 0, res.err
    assert (tmp_path / "r" / "index.html").is_file() and "wrote" in res.out
    assert "animation: frames" in res.err


def test_the_score_terms_header_names_weights_only_when_every_best_shares_them(tiny_store) -> None:
    from dataclasses import replace

    from demewalk.common.config import apply_overrides
    from demewalk.master.report import term_rows

    run = pick_run(tiny_store, None)
    bests = [pick_best(tiny_store, run, d) for d in demes_with_best(tiny_store, run)]
    header, rows = term_rows(bests)
    w = bests[0].config.score.support_weight
    assert f"support (weight -{w:g})" in header and len(rows[0]) == len(header)
    # As if a config change had doubled the support weight before the last best's generation.
    heavier = apply_overrides(bests[-1].config, [f"score.support_weight={2 * w}"])
    mixed = [*bests[:-1], replace(bests[-1], config=heavier)]
    header, rows = term_rows(mixed)
    assert "support" in header and not any("(weight" in h for h in header)
    assert header[-1] == "score weights of config"
    assert [r[-1] for r in rows] == [b.config.digest()[:12] for b in mixed]
    assert all(len(r) == len(header) for r in rows)


# -- several runs side by side ------------------------------------------------------------------
def test_runs_side_by_side(tiny_db: Path, empty_db: Path, tmp_path: Path) -> None:
    """report A.db B.db: one page comparing the runs from their stores, each run's own report beside it;
    a run with nothing to report yet keeps its row and says why."""
    out = tmp_path / "both"
    res = run_cli("report", tiny_db, empty_db, "--out", out, "--rows", 1, "--frames", 2)
    assert res.code == 0, res.err
    index = out / "index.html"
    assert "2 runs side by side" in res.out and index.is_file()
    assert (out / vf.TINY_RUN / "index.html").is_file() and not (out / "fresh").exists()
    page = _Refs()
    html = index.read_text()
    page.feed(html)
    assert sorted(page.refs) == sorted([f"{vf.TINY_RUN}/index.html", "climb.png"])
    with Store(tiny_db, create=False) as st:
        run = pick_run(st, None)
        evals, invasions = st.count_evaluations(run.id), st.invasions(run.id)
    assert invasions, "the tiny run climbs"
    for cell in (vf.TINY_RUN, "fresh", f"{evals:,}", str(max(i.deme for i in invasions)), "0"):
        assert cell in page.cells, cell
    for inv in invasions:
        assert f"{inv.generation} ({inv.evaluations_so_far:,})" in page.cells
    assert "none: " in html and "no completed generation yet" in html, "the empty run's row says why"
    assert "Their configs are the same." in html
    assert Image.open(out / "climb.png").size == (900, 450)
    need_chromium()
    cmd = [str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
           f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=5000", "--dump-dom", index.as_uri()]
    dom = subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=True).stdout
    assert "images: 1 loaded, 0 broken, 1 in all" in dom


def test_side_by_side_names_the_config_fields_that_differ(tiny_db: Path, cheap_run, tmp_path: Path) -> None:
    from demewalk.master.compare import differing_fields, summarize

    with Store(tiny_db, create=False) as a, Store(cheap_run(), create=False) as b:
        runs = [pick_run(a, None), pick_run(b, None)]
        rows = dict(differing_fields([summarize(a, runs[0]), summarize(b, runs[1])]))
        for name, (va, vb) in rows.items():
            assert va != vb, name
        # tests/viz_fixtures.TINY_OVERRIDES against tests/cluster_helpers.CHEAP
        assert rows["trial.n_trials"] == [1, 2] and rows["evolution.max_alive"] == [20, 30]
        assert rows["seed"] == [runs[0].config().seed, 4242]
        assert "evolution.n_demes" not in rows
    res = run_cli("report", tiny_db, cheap_run(), "--out", tmp_path / "cmp", "--comparison-only")
    assert res.code == 0 and "2 runs side by side" in res.out and "own report" not in res.out, res
    html = (tmp_path / "cmp" / "index.html").read_text()
    assert "Where their configs differ" in html and all(name in html for name in rows)
    assert not (tmp_path / "cmp" / "main").exists(), "no run report was asked for"
