"""The dashboard and the history queryable, against a live master on loopback.

The master here is the real one: a SQLite store, the engine, the dispatcher and its queryables on a
Zenoh peer listening on 127.0.0.1; only the physics of its evaluations is a hash (the test steps
the engine one generation at a time). The dashboard follows it over its own Zenoh session, its
animation is simulated and drawn for real, and the page is opened in headless Chromium.
"""

from __future__ import annotations

import hashlib
import io
import shutil
import socket
import struct
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import msgpack
import pytest
import zenoh
from PIL import Image

from demewalk.common import keys
from demewalk.common.config import RunConfig, apply_overrides
from demewalk.common.genome import GenomeLayout
from demewalk.common.messages import PROTOCOL_VERSION, EvalJob, EvalResult, TrialResult
from demewalk.common.protocol import HistoryReport
from demewalk.common.zconf import free_port, loopback_endpoint, loopback_master_config, make_config
from demewalk.master import history as history_mod
from demewalk.master.cli import main
from demewalk.master.dashboard.server import Dashboard, bind, default_renderer
from demewalk.master.dispatch import Dispatcher, StatusBoard
from demewalk.master.engine import Engine, start_run
from demewalk.master.history import HistorySource
from demewalk.master.run_cli import write_demo_pictures
from demewalk.master.run_cmd import RunOutcome, _best_fn, _with_ticker
from demewalk.master.status_client import fetch_history
from demewalk.master.store import Store
from tests import viz_fixtures as vf
from tests.cdp import Browser

tiny_db = vf.tiny_db
ROOT = Path(__file__).resolve().parents[1]

OVERRIDES = ["evolution.deme_size=6", "evolution.max_alive=12", "trial.n_trials=1",
             "evolution.migration_step_sd=1.0", "evolution.threshold_fraction=0.0"]
RUN = "live"


def fake_result(job: EvalJob) -> EvalResult:
    """A deterministic stand-in for the physics: a hash of the job, higher in higher demes."""
    h = hashlib.sha256(job.genome + struct.pack("<q", job.deme)).digest()
    trials = tuple(TrialResult(seed=s, time_survived_s=1.0, test_length_s=1.0, fell=False, diverged=False,
                               terms={"time": 1.0}, total=1.0 + job.deme + h[k] / 255.0)
                   for k, s in enumerate(job.trial_seeds))
    return EvalResult(run_id=job.run_id, job_id=job.job_id, score=sum(t.total for t in trials) / len(trials),
                      trials=trials, worker="fake")


def fake_evaluate(jobs: list[EvalJob]) -> Iterator[EvalResult]:
    for job in jobs:
        yield fake_result(job)


class LiveMaster:
    """A run's master on 127.0.0.1:port that the test advances a generation at a time, stops and restarts."""

    def __init__(self, db: Path, port: int, name: str = RUN) -> None:
        self.db, self.port, self.name = db, port, name
        self.cfg = apply_overrides(RunConfig(), OVERRIDES)
        self.layout = GenomeLayout.from_config(self.cfg.trajectory, self.cfg.network)
        with Store(db) as store:
            self.run_id = start_run(store, self.cfg, self.layout, name)
        self.board = StatusBoard(0, 0)
        self.session: zenoh.Session | None = None
        self.dispatcher: Dispatcher | None = None
        self.reader: Store | None = None

    def up(self) -> None:
        self.session = zenoh.open(loopback_master_config(self.port))
        self.reader = Store(self.db, create=False)  # the best queryable's own Store, as the master's is
        self.dispatcher = Dispatcher(self.session, self.name, self.cfg, 60.0, status_fn=self.board.status,
                                     best_fn=_best_fn(self.reader, self.run_id, self.name),
                                     history_fn=HistorySource(self.db, self.run_id, self.name))

    def down(self) -> None:
        assert self.dispatcher is not None and self.session is not None
        self.dispatcher.close()
        self.session.close()
        self.reader.close()
        self.dispatcher = self.session = None

    def step(self, generations: int = 1) -> int:
        """Run the engine on to `generations` more life cycles; the generation now being evaluated."""
        with Store(self.db) as store:
            g = store.run(self.run_id).generation
            Engine(store, self.run_id, self.cfg, self.layout, fake_evaluate,
                   on_generation=self.board.update).run(g + generations)
            return store.run(self.run_id).generation


@pytest.fixture
def master(tmp_path: Path) -> Iterator[LiveMaster]:
    m = LiveMaster(tmp_path / "live.db", free_port())
    m.step(3)
    m.up()
    yield m
    if m.dispatcher is not None:
        m.down()


def client(port: int) -> zenoh.Session:
    return zenoh.open(make_config("client", connect=[loopback_endpoint(port)]))


# -- the history queryable ----------------------------------------------------------------------
def test_history_is_the_stores_statistics(master: LiveMaster, monkeypatch: pytest.MonkeyPatch) -> None:
    with client(master.port) as s:
        rep = fetch_history(s, RUN, 0)
        with Store(master.db, create=False) as store:
            stats = store.deme_stats(master.run_id)
            gens = store.generations(master.run_id)
            invasions = store.invasions(master.run_id)
        assert [g.generation for g in rep.generations] == [0, 1, 2] and rep.next_since is None
        for g in rep.generations:
            want = [(x.deme, x.occupancy, x.mean, x.max) for x in stats if x.generation == g.generation and x.occupancy]
            assert [(d.deme, d.occupancy, d.mean, d.best) for d in g.demes] == want
            assert g.evaluations == sum(r.n_individuals for r in gens[: g.generation + 1])
        assert [(i.deme, i.generation) for i in rep.invasions] == [(i.deme, i.generation) for i in invasions]
        assert len(rep.invasions) >= 2, "the fake's ladder climbs"
        later = fetch_history(s, RUN, 2)
        assert [g.generation for g in later.generations] == [2]
        assert all(i.generation == 2 for i in later.invasions)
        assert fetch_history(s, RUN, 3).generations == ()  # generation 3 is being evaluated
        monkeypatch.setattr(history_mod, "HISTORY_PAGE", 2)
        page = fetch_history(s, RUN, 0)
        assert [g.generation for g in page.generations] == [0, 1] and page.next_since == 2
        # The plain Zenoh get the README documents, and its bad input.
        replies = list(s.get(f"{keys.history(RUN)}?since=zero", timeout=5))
        assert replies[0].err is not None and b"not a generation number" in replies[0].err.payload.to_bytes()
        (ok,) = list(s.get(keys.history(RUN), timeout=5))
        assert HistoryReport.model_validate_json(ok.ok.payload.to_bytes()).since == 0


# -- the page in a browser ----------------------------------------------------------------------
def _occupancy(b: Browser) -> dict[int, int]:
    rows = b.evaluate("[...document.querySelectorAll('#ladder .rung')]"
                      ".map(g => [+g.dataset.deme, +g.dataset.occupancy])")
    return {d: n for d, n in rows if n > 0}


def test_the_page_follows_a_live_master(master: LiveMaster, tmp_path: Path) -> None:
    vf.need_chromium()
    sock = bind(free_port())
    with zenoh.open(make_config("peer", connect=[loopback_endpoint(master.port)])) as s, \
            Dashboard(s, sock, default_run=RUN, poll_s=0.3, animate_every=1, renderer=default_renderer()) as dash, \
            Browser(tmp_path / "profile") as b:
        b.goto(dash.url)
        b.wait_for("document.getElementById('conn').textContent === 'live'", what="the live state")
        # The run's occupancy, as the master reports it, drawn on the ladder.
        want = {d.deme: d.occupancy for d in master.board.status().demes if d.occupancy}
        assert b.wait_for(f"document.getElementById('generation').textContent === '{master.board.status().generation}'")
        assert _occupancy(b) == want
        assert b.evaluate("window.dashboard.history.length") == 3
        assert b.evaluate("document.querySelectorAll('#fig6 path.curve').length") >= 2
        assert b.evaluate("document.querySelectorAll('#fig6 circle.invasion').length") >= 2
        # The next generation changes the page by itself.
        gen = master.step()
        b.wait_for(f"document.getElementById('generation').textContent === '{gen}'", what="the next generation")
        b.wait_for("window.dashboard.history.length === 4", what="the fourth generation's curve point")
        assert _occupancy(b) == {d.deme: d.occupancy for d in master.board.status().demes if d.occupancy}
        # The walk of the highest deme's best, simulated and drawn by the dashboard's renderer.
        b.wait_for("document.getElementById('walk').complete && document.getElementById('walk').naturalWidth > 0",
                   timeout_s=90, what="the animation")
        assert b.evaluate("document.getElementById('walk-label').textContent").startswith(f"run {RUN}: deme ")
        # The master goes away: the page says so, and keeps what it drew.
        master.down()
        b.wait_for("document.getElementById('conn').textContent === 'disconnected'", what="the disconnected state")
        assert "does not answer" in b.evaluate("document.getElementById('note').textContent")
        assert b.evaluate("window.dashboard.history.length") == 4
        # It comes back (on the same endpoint) and goes on: the page recovers by itself.
        master.up()
        gen = master.step()
        b.wait_for("document.getElementById('conn').textContent === 'live'", timeout_s=60, what="recovery")
        b.wait_for(f"document.getElementById('generation').textContent === '{gen}'", what="the generation after")
        b.wait_for("window.dashboard.history.length === 5", what="the fifth generation")
        b.screenshot(tmp_path / "dashboard.png")
        assert b.errors == [], b.errors


def test_the_page_shows_every_run_side_by_side(tmp_path: Path) -> None:
    """Two masters, each with its run: one row and one climb per run, and a row opens its run."""
    vf.need_chromium()
    alpha = LiveMaster(tmp_path / "a.db", free_port(), "alpha")
    beta = LiveMaster(tmp_path / "b.db", free_port(), "beta")
    alpha.step(2)
    beta.step(5)
    want: dict[str, tuple[int, int, int]] = {}  # run: generation, evaluations, highest invaded deme
    for m in (alpha, beta):
        m.up()
        with Store(m.db, create=False) as store:
            done = [g.n_individuals for g in store.generations(m.run_id)][:-1]
            want[m.name] = (store.run(m.run_id).generation, sum(done),
                            max(i.deme for i in store.invasions(m.run_id)))
    assert want["alpha"][2] != want["beta"][2], "the two climbs differ, so each line is its own run's"
    sock = bind(free_port())
    rows = "[...document.querySelectorAll('#runs-table tbody tr')]"
    try:
        with zenoh.open(make_config("peer", connect=[loopback_endpoint(m.port) for m in (alpha, beta)])) as s, \
                Dashboard(s, sock, default_run="alpha", poll_s=0.3, animate_every=0, renderer=None) as dash, \
                Browser(tmp_path / "profile") as b:
            b.goto(dash.url)
            b.wait_for(f"{rows}.length === 2 && !document.getElementById('runs-panel').hidden", what="two rows")
            cells = f"{rows}.map(tr => [tr.dataset.run, ...[...tr.cells].map(td => td.textContent)])"
            for run, (gen, _, _) in want.items():
                b.wait_for(f"{cells}.some(c => c[0] === '{run}' && c[2] === 'live' && c[3] === '{gen}')",
                           what=f"{run}'s live row")
            got = {c[0]: c[1:] for c in b.evaluate(cells)}
            for run, (gen, evals, top) in want.items():
                assert got[run][0] == run and got[run][2:4] == [str(gen), f"{evals:,}"], got[run]
                assert got[run][6] == str(top), got[run]
            climbs = b.evaluate("[...document.querySelectorAll('#climb path.climb')]"
                                ".map(p => [p.dataset.run, +p.dataset.top])")
            assert sorted(map(tuple, climbs)) == [(run, w[2]) for run, w in sorted(want.items())]
            assert b.evaluate(f"{rows}.find(tr => tr.dataset.run === 'alpha').className") == "chosen"
            # A row opens its run below: beta's ladder and figures.
            b.evaluate(f"{rows}.find(tr => tr.dataset.run === 'beta').click()")
            b.wait_for(f"window.dashboard.run === 'beta' && document.getElementById('generation').textContent === "
                       f"'{want['beta'][0]}'", what="beta's figures")
            assert "run=beta" in b.evaluate("location.search")
            # One master goes away: its row says so, the other stays live.
            alpha.down()
            b.wait_for(f"{cells}.some(c => c[0] === 'alpha' && c[2] === 'disconnected')", timeout_s=30,
                       what="alpha's disconnected row")
            assert [c[2] for c in b.evaluate(cells) if c[0] == "beta"] == ["live"]
            assert b.errors == [], b.errors
    finally:
        for m in (alpha, beta):
            if m.dispatcher is not None:
                m.down()


# -- bad input ----------------------------------------------------------------------------------
def _one_line(capsys: pytest.CaptureFixture[str], *fragments: str) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    for f in fragments:
        assert f in lines[0], (f, lines[0])
    return lines[0]


def test_a_port_in_use_is_refused_before_anything_starts(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        assert main(["dashboard", "--port", str(port), "--connect", loopback_endpoint(free_port())]) == 2
        _one_line(capsys, f"port {port}", "already in use", "--port")
        db = tmp_path / "never.db"
        assert main(["run", "--db", str(db), "--dashboard", str(port), "--generations", "1"]) == 2
        _one_line(capsys, "demewalk run:", "already in use")
        assert not db.exists(), "the run did not start"


def test_an_unknown_run_is_named(master: LiveMaster, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["dashboard", "--port", str(free_port()), "--connect", loopback_endpoint(master.port),
                 "--run", "nosuch"])
    assert code == 2
    _one_line(capsys, "no master", "'nosuch'", f"runs found: '{RUN}'")


def test_a_master_of_another_protocol_version_is_named(capsys: pytest.CaptureFixture[str]) -> None:
    port = free_port()
    future = msgpack.packb({"protocol": 99, "run_id": "future", "config_digest": "0" * 64, "started_at": 0.0})
    with zenoh.open(loopback_master_config(port)) as s:
        def announce(q: zenoh.Query) -> None:
            with q:
                q.reply(keys.run_info("future"), future)
        qa = s.declare_queryable(keys.run_info("future"), announce)
        try:
            assert main(["dashboard", "--port", str(free_port()), "--connect", loopback_endpoint(port),
                         "--run", "future"]) == 2
            _one_line(capsys, "'future'", "protocol version 99", f"speaks version {PROTOCOL_VERSION}")
            assert main(["dashboard", "--port", str(free_port()), "--connect", loopback_endpoint(port)]) == 2
            _one_line(capsys, "another protocol version", "'future' (protocol 99)")
        finally:
            qa.undeclare()


# -- the first run ------------------------------------------------------------------------------
class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_the_progress_bar_passes_every_result_through() -> None:
    jobs = [EvalJob(run_id=RUN, job_id=f"7:{i}", generation=7, deme=0, genome=bytes(8), trial_seeds=(i + 1,),
                    config_digest="0" * 64) for i in range(5)]
    out = _Terminal()
    got = list(_with_ticker(fake_evaluate, out)(jobs))
    assert got == [fake_result(j) for j in jobs]
    assert "generation 7" in out.getvalue() and "5/5" in out.getvalue()
    plain = io.StringIO()
    assert _with_ticker(fake_evaluate, plain) is fake_evaluate  # no bar into a file or a pipe


def test_no_pybullet_banner_on_the_screen(tmp_path: Path) -> None:
    """Both streams of a command that imports PyBullet and connects clients (a world and a render scene)."""
    res = subprocess.run([sys.executable, "-m", "demewalk.master.cli", "evaluate", "--genome", "zero", "--deme", "0",
                          "--set", "trial.n_trials=1"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "score (mean of 1 totals)" in res.stdout
    for banner in ("pybullet build time", "argv[0]="):
        assert banner not in res.stdout + res.stderr


def test_the_demo_ends_with_figure6_and_the_report(tiny_db: Path, tmp_path: Path) -> None:
    db = tmp_path / "demo.db"
    shutil.copy(tiny_db, db)
    out = io.StringIO()
    fig, index = write_demo_pictures(RunOutcome(db, vf.TINY_RUN, 1, vf.TINY_GENERATIONS, False), out)
    assert fig == tmp_path / "demo-fig6.png" and Image.open(fig).size == (900, 700)
    assert index == tmp_path / "demo-report" / "index.html" and "<img" in index.read_text()
    assert "writing Figure 6 and the HTML report" in out.getvalue()


def test_a_bad_since_gets_400_naming_it_and_unicode_digits_are_not_numbers(master: LiveMaster) -> None:
    import json
    import urllib.error
    import urllib.parse
    import urllib.request

    sock = bind(free_port())
    with zenoh.open(make_config("peer", connect=[loopback_endpoint(master.port)])) as s, \
            Dashboard(s, sock, default_run=RUN, poll_s=0.3, animate_every=0, renderer=None) as dash:
        for bad in ("²", "-1", "x", "1" * 40):
            url = f"{dash.url.rstrip('/')}/api/run/{RUN}?since={urllib.parse.quote(bad)}"
            try:
                urllib.request.urlopen(url, timeout=10)
                raise AssertionError(f"since={bad!r} was accepted")
            except urllib.error.HTTPError as err:
                assert err.code == 400, bad
                assert "since=" in json.loads(err.read())["error"], bad
