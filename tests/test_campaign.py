"""`demewalk campaign`: several runs served by one master to one pool of workers.

The campaign file's errors are one line and exit code 2. A real campaign (one master process,
real Zenoh on loopback with multicast off, one SQLite file per run) serves two cheap runs of
different seeds and budgets to two fake-evaluating worker processes; `demewalk status` shows both
side by side; one worker is SIGKILLed mid-campaign, the master is stopped by SIGTERM and the same
command resumes it; every table of each run's file equals that run done alone in one process.
"""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from contextlib import redirect_stdout
from pathlib import Path

import pytest

from demewalk.common.config import RunConfig, apply_overrides
from demewalk.common.genome import GenomeLayout
from demewalk.common.zconf import free_port
from demewalk.master.cli import main
from demewalk.master.engine import Engine, start_run
from demewalk.master.status_client import status_main
from demewalk.master.store import Store, StoreError
from tests.cluster_helpers import CHEAP, default_stop_signals, history
from tests.fake_eval import FakeEvaluator, WorkerProcs

ROOT = Path(__file__).resolve().parents[1]
#: The cheap config of tests/cluster_helpers.py without its seed: each run gives its own.
SHARED = [s for s in CHEAP if not s.startswith("seed=")]
#: (name, seed, budget line of the file, generations, evaluations) of the two runs.
RUNS = [("ra", 11, "generations = 3", 3, None), ("rb", 12, "evaluations = 120", 10**9, 120)]


def _campaign_file(path: Path, store: Path) -> Path:
    sets = ", ".join(f'"{s}"' for s in SHARED)
    runs = "".join(f'\n[[run]]\nname = "{n}"\nseed = {seed}\n{budget}\n' for n, seed, budget, _, _ in RUNS)
    path.write_text(f'store = "{store}"\nset = [{sets}]\n{runs}')
    return path


def _reference(db: Path, name: str, seed: int, generations: int, evaluations: int | None) -> None:
    """The run alone, in one process, with the fake evaluator, to the same budget."""
    cfg = apply_overrides(RunConfig(), [*SHARED, f"seed={seed}"])
    fake = FakeEvaluator(cfg, 0.0)
    layout = GenomeLayout.from_config(cfg.trajectory, cfg.network)
    with Store(db) as s:
        run_id = start_run(s, cfg, layout, name)
        Engine(s, run_id, cfg, layout, lambda jobs: (fake.evaluate(j, "alone") for j in jobs)).run(
            generations, evaluations)


def _count(db: Path, name: str) -> int:
    try:
        with Store(db, create=False) as s:
            return s.count_evaluations(s.run_by_name(name).id)
    except StoreError:
        return 0


def _workers_of(db: Path, name: str) -> set[str]:
    with Store(db, create=False) as s:
        return {e.worker for e in s.evaluations(s.run_by_name(name).id)}


def _wait_for(pred: Callable[[], bool], timeout_s: float, what: str, log: Path) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}\n{log.read_text()[-3000:]}")
        time.sleep(0.05)  # polling the files, not synchronising on elapsed time


def _spawn(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with open(log, "wb") as fh:
        return subprocess.Popen([sys.executable, "-m", "demewalk.master.cli", *args], cwd=ROOT, env=env,
                                stdout=fh, stderr=subprocess.STDOUT, preexec_fn=default_stop_signals)


def test_a_campaign_serves_its_runs_as_each_alone_through_a_killed_worker_and_a_stop(tmp_path):
    for name, seed, _, gens, evals in RUNS:
        _reference(tmp_path / f"ref-{name}.db", name, seed, gens, evals)
    store = tmp_path / "campaign"
    ep = f"tcp/127.0.0.1:{free_port()}"
    cmd = ["campaign", str(_campaign_file(tmp_path / "c.toml", store)), "--listen", ep, "--lease", "5"]
    dbs = {name: store / f"{name}.db" for name, *_ in RUNS}
    log1 = tmp_path / "master1.log"
    master = _spawn(cmd, log1)
    try:
        with WorkerProcs() as procs:
            _wait_for(lambda: "master for 2 runs" in log1.read_text(), 60, "the master to serve", log1)
            w1, w2 = procs.start(ep, 0.02), procs.start(ep, 0.02)
            _wait_for(lambda: all(_count(db, n) >= 15 for n, db in dbs.items()), 60, "results of both runs", log1)

            # `demewalk status` with no --run: both runs side by side
            shown = io.StringIO()
            with redirect_stdout(shown):
                assert status_main([ep]) == 0
            table = shown.getvalue().splitlines()
            assert table[0].split()[:3] == ["run", "generation", "highest"], table
            assert [ln.split()[0] for ln in table[1:]] == ["ra", "rb"], table

            w1.send_signal(signal.SIGKILL)  # its leased jobs come back when its liveliness token goes
            assert w1.wait(timeout=10) == -signal.SIGKILL
            _wait_for(lambda: _count(dbs["rb"], "rb") >= 60, 60, "run rb well on", log1)
            master.send_signal(signal.SIGTERM)
            assert master.wait(timeout=60) == 128 + signal.SIGTERM, log1.read_text()[-3000:]
            assert "campaign stopped; run the same command again to resume" in log1.read_text()
            assert _count(dbs["rb"], "rb") < 120, "it was stopped before the end"

            log2 = tmp_path / "master2.log"
            master = _spawn(cmd, log2)  # the same command resumes both; w2 finds them again
            assert master.wait(timeout=60) == 0, log2.read_text()[-3000:]
            assert w2.poll() is None
    finally:
        if master.poll() is None:
            master.kill()
            master.wait(timeout=30)
    for name, *_ in RUNS:
        got, want = history(dbs[name], name), history(tmp_path / f"ref-{name}.db", name)
        assert got["evaluations"] == want["evaluations"], name
        assert got == want, name
        # the survivor served both runs; the killed worker had served at least one before it died
        assert any(f"-{w2.pid}-" in w for w in _workers_of(dbs[name], name)), name
    assert any(f"-{w1.pid}-" in w for name in dbs for w in _workers_of(dbs[name], name))
    assert history(dbs["ra"], "ra")["generation"] == 3
    assert history(dbs["rb"], "rb")["generation"] == 4  # the first generation boundary at 120 evaluations


_RUN = '[[run]]\nname = "a"\nseed = 1\ngenerations = 2\n'


@pytest.mark.parametrize("text, says", [
    ('store = "s"\nsed = 3\n' + _RUN, "sed: unknown key"),
    ('store = "s"\n' + _RUN + _RUN, "run name 'a' is given twice"),
    ('store = "s"\n' + _RUN + 'set = ["trial.nonsense=1"]\n', "run 'a': unknown config key 'trial.nonsense'"),
    ('store = "s"\n' + _RUN + 'set = ["seed=3"]\n', "run[0].set: give the root seed as the run's `seed`"),
    ('store = "s"\n[[run]]\nname = "a"\nseed = 1\n', "run 'a' has no budget"),
    ('store = "s"\n[[run]]\nname = "a/b"\nseed = 1\ngenerations = 2\n', "run[0].name: run id 'a/b'"),
    ('store = "s"\n[[run]]\nname = "a"\nseed = "1"\ngenerations = 2\n', "run[0].seed: Input should be"),
    (_RUN, "names no `store` directory"),
    ('store = "s"\n[[run]\n', "is not valid TOML"),
])
def test_a_bad_campaign_file_is_one_line_and_exit_code_2(tmp_path, capsys, monkeypatch, text, says):
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "c.toml"
    path.write_text(text)
    assert main(["campaign", str(path), "--listen", f"tcp/127.0.0.1:{free_port()}"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and says in err, err
    assert not (tmp_path / "s").exists(), "nothing is made from a bad file"


def test_workers_share_themselves_between_a_run_with_many_jobs_and_one_with_few(monkeypatch):
    """Two runs on one session, 200 jobs and 20: the two (in-process, fake) workers take their pulls
    in turn, so the small run's jobs are all done while the large run has done about as many, not
    after it; and both batches come back whole and right."""
    import zenoh

    from demewalk.common.zconf import embedded_config
    from demewalk.master.dispatch import Dispatcher
    from demewalk.worker.service import InProcessWorker
    from tests.fake_eval import CFG, Collector, check_results, make_jobs

    monkeypatch.setenv("DEMEWALK_FAKE_DELAY_S", "0.01")
    many, few = make_jobs("big", 200), make_jobs("small", 20)
    with zenoh.open(embedded_config()) as s, Dispatcher(s, "big", CFG, 60) as big, \
            Dispatcher(s, "small", CFG, 60) as small:
        big_c, small_c = Collector(big, many), Collector(small, few)
        workers = [InProcessWorker(s, "fake_eval:make") for _ in range(2)]
        try:
            small_results = small_c.join(60)
            big_done_then = len(big_c.results)
            big_results = big_c.join(60)
        finally:
            for w in workers:
                w.stop()
    check_results(few, small_results)
    check_results(many, big_results)
    assert big_done_then <= 3 * len(few), f"the small run waited for the big one: {big_done_then} of its jobs first"


def test_the_example_campaign_is_issue_27s_runs_at_the_default_config():
    from demewalk.master.campaign import load_campaign

    spec = load_campaign(ROOT / "docs" / "campaign-example.toml")
    got = {r.name: apply_overrides(RunConfig(), list(spec.overrides(r))) for r in spec.runs}
    seeds = {"ladder-d1": 20261218, "ladder-d2": 20261219, "ladder-d3": 20261220}
    for name, seed in seeds.items():
        assert got[name] == RunConfig(seed=seed), name  # the default config, nothing but the seed
    assert got["control-d1"] == apply_overrides(RunConfig(seed=20261218), ["evolution.single_deme=true"])
    assert set(got) == {*seeds, "control-d1"}
    assert spec.store is not None and Path(spec.store).resolve() != (ROOT / "runs").resolve()


def _done_campaign(tmp_path: Path) -> tuple[Path, Path]:
    """A campaign file of the two runs and their files, each already at its budget (done alone)."""
    store = tmp_path / "campaign"
    store.mkdir()
    for name, seed, _, gens, evals in RUNS:
        _reference(store / f"{name}.db", name, seed, gens, evals)
    return _campaign_file(tmp_path / "c.toml", store), store


def test_a_finished_campaign_run_again_is_done_at_once(tmp_path, capsys):
    path, store = _done_campaign(tmp_path)
    before = {name: history(store / f"{name}.db", name) for name, *_ in RUNS}
    assert main(["campaign", str(path), "--listen", f"tcp/127.0.0.1:{free_port()}"]) == 0
    out = capsys.readouterr().out
    assert "[ra] done at generation 3" in out and "[rb] done at generation 4" in out, out
    assert {name: history(store / f"{name}.db", name) for name, *_ in RUNS} == before


def test_a_changed_set_is_refused_on_resume_naming_the_field(tmp_path, capsys):
    path, _ = _done_campaign(tmp_path)
    path.write_text(path.read_text().replace('seed = 12', 'seed = 12\nset = ["trial.n_trials=3"]'))
    assert main(["campaign", str(path), "--listen", f"tcp/127.0.0.1:{free_port()}"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "trial.n_trials: 2 -> 3" in err, err
