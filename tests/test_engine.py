"""The run loop over a real SQLite file with a fake, deterministic evaluator.

The fake score rewards the genome's L1 norm (so the ladder advances) plus a small hash-derived
term of (genome, deme, trial seeds), so every input of an evaluation matters.
"""

from __future__ import annotations

import hashlib
import io
import os
import random
import signal
import sqlite3
import struct
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from demewalk.common.config import RunConfig
from demewalk.common.genome import GenomeLayout
from demewalk.common.messages import EvalJob, EvalResult, TrialResult
from demewalk.common.seeding import condition_pool
from demewalk.master.bench_master import measure_lifecycle_ms
from demewalk.master.engine import Engine, EngineError, start_run, stop_on_sigint
from demewalk.master.store import Store
from tests.helpers import small_ladder

ROOT = Path(__file__).resolve().parents[1]
LAYOUT = GenomeLayout({}, ("walk_right",) * 22, (6,) * 22, tuple(range(0, 132, 6)), 132)
# Everything kept, so that the comparisons below see every evaluation.
EVO = {"n_demes": 6, "deme_size": 8, "max_alive": 24, "thresholds": [None, 0.3, 0.6, 0.9, 1.2, 1.5],
       "genome_retention": "all"}
TRIAL = small_ladder(6)
CFG = RunConfig.model_validate({"evolution": EVO, "trial": TRIAL})
GENERATIONS = 6
_TIMING = {"created_at", "completed_at", "changed_at", "wall_time_s"}


def fake_result(job: EvalJob) -> EvalResult:
    """A deterministic stand-in for the physics: norm of the genome, minus a hashed jitter."""
    g = np.frombuffer(job.genome, dtype="<f4")
    key = job.genome + struct.pack("<q", job.deme) + b"".join(struct.pack("<Q", s) for s in job.trial_seeds)
    h = hashlib.sha256(key).digest()
    norm = float(np.abs(g).sum())
    trials = []
    for k, seed in enumerate(job.trial_seeds):
        jitter = h[k] / 2550.0
        trials.append(TrialResult(
            seed=seed, time_survived_s=min(norm, 1.0), test_length_s=1.0 + 0.2 * job.deme, fell=h[k] % 2 == 0,
            diverged=False, terms={"time": norm, "jitter": -jitter}, total=norm - jitter,
        ))
    score = float(np.mean([t.total for t in trials]))
    return EvalResult(run_id=job.run_id, job_id=job.job_id, score=score, trials=tuple(trials), worker="fake")


def in_order(jobs: list[EvalJob]) -> Iterator[EvalResult]:
    for job in jobs:
        yield fake_result(job)


def shuffled_with_junk(jobs: list[EvalJob]) -> Iterator[EvalResult]:
    """Results in a scrambled order, with duplicates and a stranger's result mixed in."""
    out = [fake_result(j) for j in jobs]
    random.Random(len(jobs) * 7919 + jobs[0].generation).shuffle(out)
    yield out[0].model_copy(update={"job_id": "someone-else:0:0"})
    for k, res in enumerate(out):
        yield res
        if k % 3 == 0:
            yield res  # a re-issued job answered twice


def dump(path: Path) -> dict[str, list[tuple[object, ...]]]:
    """Every table's rows, without the wall-clock columns, in a canonical order."""
    con = sqlite3.connect(path)
    try:
        q = "SELECT name FROM sqlite_master WHERE type='table' ORDER BY name"
        tables = [r[0] for r in con.execute(q)]
        out = {}
        for t in tables:
            cols = [r[1] for r in con.execute(f"PRAGMA table_info({t})") if r[1] not in _TIMING]
            rows = con.execute(f"SELECT {', '.join(cols)} FROM {t}").fetchall()
            out[t] = sorted(rows, key=repr)
        return out
    finally:
        con.close()


def fresh_run(path: Path, cfg: RunConfig = CFG, name: str = "r") -> int:
    with Store(path) as store:
        return start_run(store, cfg, LAYOUT, name)


def run_to(path: Path, generations: int, evaluate: Callable[[list[EvalJob]], Iterator[EvalResult]] = in_order,
           cfg: RunConfig = CFG) -> None:
    with Store(path) as store:
        rid = store.run_by_name("r").id
        Engine(store, rid, cfg, LAYOUT, evaluate).run(generations)


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[tuple[object, ...]]]:
    """The uninterrupted run everything else is compared with."""
    path = tmp_path_factory.mktemp("ref") / "ref.sqlite"
    fresh_run(path)
    run_to(path, GENERATIONS)
    return dump(path)


def test_same_seed_gives_identical_databases(tmp_path: Path, reference: dict) -> None:
    fresh_run(tmp_path / "b.sqlite")
    run_to(tmp_path / "b.sqlite", GENERATIONS)
    assert dump(tmp_path / "b.sqlite") == reference
    assert len(reference["evaluations"]) > 60 and reference["migrations"]  # a run that did something


def test_another_seed_gives_another_history(tmp_path: Path, reference: dict) -> None:
    cfg = CFG.model_copy(update={"seed": 1})
    fresh_run(tmp_path / "c.sqlite", cfg)
    run_to(tmp_path / "c.sqlite", GENERATIONS, cfg=cfg)
    assert dump(tmp_path / "c.sqlite")["individuals"] != reference["individuals"]


def test_arrival_order_duplicates_and_strangers_do_not_matter(tmp_path: Path, reference: dict) -> None:
    fresh_run(tmp_path / "s.sqlite")
    run_to(tmp_path / "s.sqlite", GENERATIONS, shuffled_with_junk)
    assert dump(tmp_path / "s.sqlite") == reference


@pytest.mark.parametrize("stop_after", [3, 8, 21, 50])
def test_resume_after_a_stop_is_identical(tmp_path: Path, reference: dict, stop_after: int) -> None:
    path = tmp_path / "r.sqlite"
    fresh_run(path)
    with Store(path) as store:
        rid = store.run_by_name("r").id
        seen = 0

        def stopping(jobs: list[EvalJob]) -> Iterator[EvalResult]:
            nonlocal seen
            for job in jobs:
                seen += 1
                if seen == stop_after:
                    engine.request_stop()  # as a Ctrl-C handler would
                yield fake_result(job)

        engine = Engine(store, rid, CFG, LAYOUT, stopping)
        progress = engine.run(GENERATIONS)
        assert progress.stopped and progress.generation < GENERATIONS
        assert store.count_evaluations(rid) == stop_after  # stopped right after that result
    with Store(path) as store:  # a new engine, as after a restart
        engine = Engine(store, rid, CFG, LAYOUT, in_order)
        resumed = engine.pending_jobs()
        assert resumed and all(j.generation == progress.generation for j in resumed)
        done = engine.run(GENERATIONS)
        assert (done.generation, done.steps, done.stopped) == (
            GENERATIONS, GENERATIONS - progress.generation, False
        )
    assert dump(path) == reference


def test_ctrl_c_stops_between_results(tmp_path: Path) -> None:
    path = tmp_path / "int.sqlite"
    rid = fresh_run(path)

    def interrupted(jobs: list[EvalJob]) -> Iterator[EvalResult]:
        for k, job in enumerate(jobs):
            if k == 4:
                os.kill(os.getpid(), signal.SIGINT)
            yield fake_result(job)

    before = signal.getsignal(signal.SIGINT)
    with Store(path) as store:
        engine = Engine(store, rid, CFG, LAYOUT, interrupted)
        with stop_on_sigint(engine):
            progress = engine.run(GENERATIONS)
        assert progress.stopped and store.count_evaluations(rid) == 5
    assert signal.getsignal(signal.SIGINT) is before


def test_sigterm_does_what_ctrl_c_does(tmp_path: Path) -> None:
    """In `demewalk run` and `master` (master/cli.py): inside the engine's block SIGTERM stops it
    between results; outside it, it raises KeyboardInterrupt; an ignored SIGHUP (nohup) stays ignored."""
    from demewalk.master.cli import signals_as_ctrl_c

    path = tmp_path / "term.sqlite"
    rid = fresh_run(path)

    def terminated(jobs: list[EvalJob]) -> Iterator[EvalResult]:
        for k, job in enumerate(jobs):
            if k == 4:
                os.kill(os.getpid(), signal.SIGTERM)
            yield fake_result(job)

    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGHUP)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    try:
        with signals_as_ctrl_c([signal.SIGTERM, signal.SIGHUP]) as received:
            with Store(path) as store:
                engine = Engine(store, rid, CFG, LAYOUT, terminated)
                with stop_on_sigint(engine):
                    progress = engine.run(GENERATIONS)
                assert progress.stopped and store.count_evaluations(rid) == 5
            assert received == [signal.SIGTERM]
            os.kill(os.getpid(), signal.SIGHUP)  # ignored, as before
            with pytest.raises(KeyboardInterrupt):
                os.kill(os.getpid(), signal.SIGTERM)  # outside the engine: the hard stop
            assert received == [signal.SIGTERM, signal.SIGTERM]
        assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGHUP, before[1])
    assert signal.getsignal(signal.SIGTERM) is before[0]


def test_a_restart_dispatches_only_the_missing_jobs(tmp_path: Path) -> None:
    path = tmp_path / "m.sqlite"
    rid = fresh_run(path)
    sent: list[list[str]] = []

    # Commit 5 of generation 0's 8 results, then end early, as a transport that gave up would.
    def partial(jobs: list[EvalJob]) -> Iterator[EvalResult]:
        sent.append([j.job_id for j in jobs])
        for job in jobs[:5]:
            yield fake_result(job)

    with Store(path) as store, pytest.raises(EngineError, match="3 of 8 results"):
        Engine(store, rid, CFG, LAYOUT, partial).step()

    def recording(jobs: list[EvalJob]) -> Iterator[EvalResult]:
        sent.append([j.job_id for j in jobs])
        yield from in_order(jobs)

    with Store(path) as store:
        assert store.count_evaluations(rid) == 5  # the committed ones were kept
        Engine(store, rid, CFG, LAYOUT, recording).step()
    assert sent[0] == [f"r:0:{i}" for i in range(8)]
    assert sent[1] == sent[0][5:]


def test_jobs_carry_deterministic_ids_seeds_and_the_digest(tmp_path: Path) -> None:
    for crn, pool in ((True, 0), (False, 0), (False, 12)):
        evo = {**EVO, "common_random_numbers": crn, "condition_pool_size": pool}
        cfg = RunConfig.model_validate({"evolution": evo, "trial": TRIAL})
        path = tmp_path / f"j{crn}{pool}.sqlite"
        rid = fresh_run(path, cfg)
        with Store(path) as store:
            jobs = Engine(store, rid, cfg, LAYOUT, in_order).pending_jobs()
        assert [j.job_id for j in jobs] == [f"r:0:{i}" for i in range(8)]
        assert all(j.config_digest == cfg.digest() and j.run_id == "r" and j.deme == 0 for j in jobs)
        assert all(len(j.trial_seeds) == cfg.trial.n_trials for j in jobs)
        assert all(LAYOUT.from_bytes(j.genome).shape == (LAYOUT.n_weights,) for j in jobs)
        distinct = {j.trial_seeds for j in jobs}
        assert len(distinct) == (1 if crn else 8)
        if pool:
            members = set(condition_pool(cfg.seed, pool))
            assert all(set(j.trial_seeds) <= members for j in jobs)


def test_the_ladder_advances_under_a_score_that_rewards_the_norm(tmp_path: Path, reference: dict) -> None:
    invaded = {row[1]: row for row in reference["invasions"]}  # (run_id, deme, generation, ...)
    assert {1, 2} <= set(invaded)
    assert invaded[1][2] < invaded[2][2]  # one deme after another
    evals = reference["evaluations"]
    assert max(r[2] for r in evals) >= 2  # (run_id, individual_id, deme, ...): migrants scored there


def test_thresholds_prevent_invasion_when_scores_are_below_them(tmp_path: Path) -> None:
    cfg = RunConfig.model_validate({"evolution": {**EVO, "thresholds": [None] + [1e6] * 5}, "trial": TRIAL})
    path = tmp_path / "t.sqlite"
    rid = fresh_run(path, cfg)
    run_to(path, GENERATIONS, cfg=cfg)
    with Store(path) as store:
        assert store.invasions(rid) == ()
        stats = store.deme_stats(rid)
        migrants = [s for s in stats if s.deme >= 1]
        assert migrants and all(s.n_offspring == 0 and s.threshold == 1e6 for s in migrants)
        assert {s.deme for s in stats} <= {0, 1, 2}
        assert all(len(store.population(rid, g)) == 8 for g in range(GENERATIONS + 1))
        # A migrant was scored on its new deme's test, never with the score it had before moving.
        assert any(e.deme == 1 for e in store.evaluations(rid))


def test_single_deme_mode_runs_the_last_test_with_everyone(tmp_path: Path) -> None:
    cfg = RunConfig.model_validate({"evolution": {**EVO, "single_deme": True}, "trial": TRIAL})
    path = tmp_path / "one.sqlite"
    rid = fresh_run(path, cfg)
    seen_demes: set[int] = set()

    def recording(jobs: list[EvalJob]) -> Iterator[EvalResult]:
        seen_demes.update(j.deme for j in jobs)
        yield from in_order(jobs)

    with Store(path) as store:
        Engine(store, rid, cfg, LAYOUT, recording).run(3)
        assert seen_demes == {5}
        assert [len(store.population(rid, g)) for g in range(4)] == [24] * 4
        assert store.migrations(rid) == () and store.invasions(rid) == ()
        assert {(s.deme, s.n_offspring, s.threshold) for s in store.deme_stats(rid)} == {(5, 24, None)}


def test_a_single_deme_history_does_not_depend_on_the_threshold_fraction(tmp_path: Path) -> None:
    # control-r6 changed evolution.threshold_fraction mid-run with its ladder (docs/results.md): the
    # claim that its history is the one it would have had rests on this.
    def cfg(fraction: float) -> RunConfig:
        evo = {**EVO, "thresholds": None, "threshold_fraction": fraction, "single_deme": True}
        return RunConfig.model_validate({"evolution": evo, "trial": TRIAL})

    straight, changed = tmp_path / "straight.sqlite", tmp_path / "changed.sqlite"
    fresh_run(straight, cfg(0.8))
    run_to(straight, 5, cfg=cfg(0.8))
    fresh_run(changed, cfg(0.8))
    run_to(changed, 2, cfg=cfg(0.8))
    lower = cfg(0.1)
    with Store(changed) as store:
        rid = store.run_by_name("r").id
        Engine(store, rid, lower, LAYOUT, in_order, allow_config_change=True).run(5)
        assert [c.generation for c in store.config_changes(rid)] == [2]
    a, b = dump(straight), dump(changed)
    for table in ("individuals", "evaluations", "genomes", "deme_stats", "generations"):
        assert a[table] == b[table], table
    assert a["evaluations"]


def test_a_changed_config_is_refused_unless_allowed_and_then_recorded(tmp_path: Path) -> None:
    path = tmp_path / "cc.sqlite"
    rid = fresh_run(path)
    other = RunConfig.model_validate({"evolution": {**EVO, "max_alive": 32}, "trial": TRIAL})
    with Store(path) as store:
        with pytest.raises(EngineError, match="allow_config_change"):
            Engine(store, rid, other, LAYOUT, in_order)
        Engine(store, rid, other, LAYOUT, in_order, allow_config_change=True)
        (change,) = store.config_changes(rid)
        assert change.new_digest == other.digest() and store.run(rid).config_digest == other.digest()


def test_a_config_change_waits_for_the_generation_boundary(tmp_path: Path) -> None:
    # ladder-r6 took its second change after a stop within generation 665, whose first results had
    # been made under the old config (docs/results.md): a generation must be evaluated under one config.
    from demewalk.common.config import ConfigError
    from demewalk.master.run_cmd import open_or_start

    path = tmp_path / "cb.sqlite"
    rid = fresh_run(path)
    other = RunConfig.model_validate({"evolution": {**EVO, "max_alive": 32}, "trial": TRIAL})

    def partial(jobs: list[EvalJob]) -> Iterator[EvalResult]:
        for job in jobs[:5]:
            yield fake_result(job)

    with Store(path) as store:
        with pytest.raises(EngineError, match="3 of 8 results"):
            Engine(store, rid, CFG, LAYOUT, partial).step()
        for refused in (
            lambda: Engine(store, rid, other, LAYOUT, in_order, allow_config_change=True),
            lambda: open_or_start(store, other, "r", allow_change=True, out=io.StringIO()),
        ):
            with pytest.raises((EngineError, ConfigError), match=r"within generation 0: 5 of its evaluations.*"
                                                                 r"--generations 1"):
                refused()
        assert store.config_changes(rid) == () and store.run(rid).config_digest == CFG.digest()
        Engine(store, rid, CFG, LAYOUT, in_order).step()  # the generation finished under its config
        assert open_or_start(store, other, "r", allow_change=True, out=io.StringIO()) == (rid, other)
        Engine(store, rid, other, LAYOUT, in_order, allow_config_change=True)
        (change,) = store.config_changes(rid)
        assert change.generation == 1 and change.new_digest == other.digest()


def test_measure_lifecycle_ms_reports_a_figure() -> None:
    out = measure_lifecycle_ms(LAYOUT, n_individuals=20, deme_size=10, generations=2)
    assert out["lifecycle_ms"] > 0 and out["n_individuals"] == 20 and out["generations"] == 2


# --- a real master process killed mid-generation ---------------------------------------------------

MASTER_SCRIPT = """
import sys, time
sys.path[:0] = [{root!r}, {tests!r}]
from demewalk.master.engine import Engine, start_run
from demewalk.master.store import Store, StoreError
from test_engine import CFG, LAYOUT, fake_result

def evaluate(jobs):
    for job in jobs:
        time.sleep(0.002)  # a slow worker, so that the kill lands mid-generation
        yield fake_result(job)
        print("committed", flush=True)  # the engine has committed the result just yielded

db, generations = sys.argv[1], int(sys.argv[2])
with Store(db) as store:
    try:
        rid = store.run_by_name("r").id
    except StoreError:
        rid = start_run(store, CFG, LAYOUT, "r")
    Engine(store, rid, CFG, LAYOUT, evaluate).run(generations)
print("done", flush=True)
"""


def test_a_killed_master_resumes_identically(tmp_path: Path, reference: dict) -> None:
    script = tmp_path / "master.py"
    script.write_text(MASTER_SCRIPT.format(root=str(ROOT), tests=str(ROOT / "tests")))
    db = tmp_path / "killed.sqlite"
    cmd = [sys.executable, str(script), str(db), str(GENERATIONS)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    # Killed in generation 1, restarted, killed again further on, restarted to the end.
    for n_results in (13, 27):
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, cwd=ROOT, env=env)
        try:
            assert proc.stdout is not None
            for _ in range(n_results):
                assert proc.stdout.readline().strip() == "committed"
            proc.send_signal(signal.SIGKILL)
        finally:
            proc.kill()
            proc.wait(timeout=30)
        assert proc.returncode == -signal.SIGKILL
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=120, check=True)
    assert done.stdout.strip().endswith("done")
    assert dump(db) == reference


def test_evaluation_budget_ends_the_run_at_the_first_generation_boundary_past_it(tmp_path: Path) -> None:
    path = tmp_path / "budget.db"
    rid = fresh_run(path)
    with Store(path) as store:
        engine = Engine(store, rid, CFG, LAYOUT, in_order)
        one = engine.run(1)
        per_generation = store.count_evaluations(rid)
        budget = per_generation + 1  # reached only after the second generation
        progress = engine.run(GENERATIONS, evaluations=budget)
        assert (progress.generation, progress.stopped) == (2, False)
        assert store.count_evaluations(rid) >= budget
        again = engine.run(GENERATIONS, evaluations=budget)  # absolute: a spent budget does nothing more
        assert (again.generation, again.steps) == (2, 0)
    assert one.generation == 1
    # The budget is a stopping point, not a change of history: the same generations as without it.
    ref = tmp_path / "ref.db"
    fresh_run(ref)
    run_to(ref, 2)
    assert dump(path) == dump(ref)
