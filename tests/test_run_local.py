"""`demewalk run` end to end with real physics: same config and seed, same run, however evaluated."""

import io
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from demewalk.master.run_cmd import run_local
from demewalk.master.store import Store
from tests.cluster_helpers import cheap_config, default_stop_signals, descendants, history, kill_left, wait_gone

GENERATIONS = 3
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def reference(cheap_run):
    return history(cheap_run("all", GENERATIONS))


@pytest.fixture(scope="module")
def reference_2(cheap_run):
    """The cheap run to generation 2 (the one test_cluster, test_prefetch and test_seed_from share)."""
    return history(cheap_run("all", 2))


def test_two_worker_processes_sharing_pre_walks_give_the_single_process_run(tmp_path, reference_2):
    """Two processes sharing pre-walks (each condition simulated once, by one of them, and served to
    the other) give the single-process run; two simulating their own: the 100 % check below."""
    db = tmp_path / "run.db"
    log = io.StringIO()
    run_local(db, cheap_config(), name="main", generations=2, processes=2, single_process=False,
              share_prewalks=True, out=log)
    got = history(db)
    assert got["evaluations"] == reference_2["evaluations"]
    assert got == reference_2
    assert len(got["evaluations"]) == 30 * 2
    assert "gen     1" in log.getvalue(), "progress is printed per generation"
    shared = [ln for ln in log.getvalue().splitlines() if ln.startswith("pre-walks:")]
    stored, served = int(shared[0].split()[1]), int(shared[0].split(", ")[1].split()[0])
    # Two generations of demes 0-2 under common random numbers: at most 2 x 3 x 2 conditions,
    # each simulated once; the other process was served the bytes.
    assert 0 < stored <= 12 and served > 0, shared


def test_trial_jobs_with_spot_checks_over_two_processes_give_the_single_process_run(tmp_path, reference_2):
    """Every individual's job split into one job per trial, a quarter of them checked by the other
    process: the merged results are the five-trial jobs' (master/dispatch/split.py)."""
    db = tmp_path / "split.db"
    log = io.StringIO()
    run_local(db, cheap_config(), name="main", generations=2, processes=2, single_process=False,
              trial_jobs="on", spot_check=0.25, on_mismatch="stop", out=log)
    assert history(db) == reference_2
    summary = next(ln for ln in log.getvalue().splitlines() if ln.startswith("spot checks:"))
    assert " 0 mismatched" in summary and int(summary.split()[2]) > 0, summary


def test_two_worker_processes_checking_every_job_agree_bit_for_bit(tmp_path, reference_2):
    """Every result of real physics computed by both local processes, each simulating its own
    pre-walks, and compared: none differs (policy stop would end the run), and the run is the
    single-process one."""
    db = tmp_path / "spot.db"
    log = io.StringIO()
    out = run_local(db, cheap_config(), name="main", generations=2, processes=2, single_process=False,
                    spot_check=1.0, on_mismatch="stop", share_prewalks=False, out=log)
    assert out.generation == 2 and not out.stopped
    assert history(db) == reference_2
    text = log.getvalue()
    assert "spot checks: 100 % of the jobs" in text
    summary = next(ln for ln in text.splitlines() if ln.startswith("spot checks:"))
    compared, unchecked = int(summary.split()[2]), int(summary.split(", ")[-1].split()[0])
    assert " 0 mismatched" in summary and compared + unchecked == 30 * 2 and compared > 0, summary
    assert not any(ln.startswith("pre-walks:") for ln in text.splitlines()), "each simulated its own"


def test_one_process_cannot_check_itself_and_resuming_continues_the_same_run(tmp_path, reference_2):
    """Spot checks asked of one process: every chosen job goes unchecked at once, nothing waits.
    Then resuming without a config (the stored one) finishes the run as if never stopped."""
    db = tmp_path / "alone.db"
    log = io.StringIO()
    run_local(db, cheap_config(), name="main", generations=1, processes=1, single_process=True,
              spot_check=1.0, on_mismatch="stop", out=log)
    assert "one worker only, so every chosen job goes unchecked" in log.getvalue()
    assert "spot checks: 0 compared, 0 mismatched, 30 unchecked" in log.getvalue()
    run_local(db, None, name="main", generations=2, processes=1, single_process=True, out=io.StringIO())
    assert history(db) == reference_2


def test_a_changed_config_is_refused_unless_asked_for(tmp_path):
    from demewalk.common.config import ConfigError, apply_overrides

    db = tmp_path / "c.db"
    cfg = cheap_config()
    run_local(db, cfg, name="main", generations=0, processes=1, single_process=True, out=io.StringIO())
    other = apply_overrides(cfg, ["score.yaw_weight=0.5"])
    with pytest.raises(ConfigError, match="allow-config-change"):
        run_local(db, other, name="main", generations=1, processes=1, single_process=True, out=io.StringIO())
    run_local(db, other, name="main", generations=1, processes=1, single_process=True, allow_change=True,
              out=io.StringIO())
    with Store(db, create=False) as s:
        run = s.run_by_name("main")
        assert run.generation == 1
        assert len(s.config_changes(run.id)) == 1


def _committed(db) -> int:
    from demewalk.master.store import StoreError

    try:
        with Store(db, create=False) as s:
            return s.count_evaluations(s.run_by_name("main").id)
    except StoreError:
        return 0


@pytest.fixture(scope="module")
def reference_pruned(cheap_run):
    return history(cheap_run("population_and_best", GENERATIONS))


@pytest.mark.parametrize(
    ("sig", "mode", "retention"),
    # SIGINT to the run alone is the SIGTERM test's path below; SIGKILL with everything kept is the
    # pruned case's with more kept.
    [(signal.SIGINT, "terminal", "all"), (signal.SIGKILL, "--single-process", "population_and_best")],
)
def test_a_real_run_process_stopped_mid_generation_resumes_identically(
    tmp_path, request, sig, mode, retention
):
    """SIGKILL, or Ctrl-C; "terminal" sends it to the whole process group, local workers included.

    The last case keeps only what a real run keeps by default, which the life cycle must not need.
    """
    reference = request.getfixturevalue("reference" if retention == "all" else "reference_pruned")
    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(cheap_config(retention).canonical_json())
    db = tmp_path / "run.db"
    cmd = [sys.executable, "-m", "demewalk.master.cli", "run", "--db", str(db), "--config", str(cfg_file),
           "--generations", str(GENERATIONS), *(["--single-process"] if mode == "--single-process" else [])]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while _committed(db) < 40:  # well into generation 1
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:] if proc.stderr else ""
            assert time.monotonic() < deadline, "the run made no progress"
            time.sleep(0.2)  # polling the database file, not synchronising on elapsed time
        if mode == "terminal":
            os.killpg(proc.pid, sig)
        else:
            proc.send_signal(sig)
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc == (-signal.SIGKILL if sig == signal.SIGKILL else 130)
    with Store(db, create=False) as s:
        assert s.run_by_name("main").generation < GENERATIONS, "it was stopped before the end"
    run_local(db, None, name="main", generations=GENERATIONS, processes=1, single_process=True, out=io.StringIO())
    assert history(db) == reference


def test_a_config_change_that_breaks_the_stored_genomes_is_refused(tmp_path):
    from demewalk.common.config import ConfigError, apply_overrides

    db = tmp_path / "layout.db"
    cfg = cheap_config()
    run_local(db, cfg, name="main", generations=0, processes=1, single_process=True, out=io.StringIO())
    bigger = apply_overrides(cfg, ["network.hidden_walk=7"])
    with pytest.raises(ConfigError, match="genome layout"):
        run_local(db, bigger, name="main", generations=1, processes=1, single_process=True, allow_change=True,
                  out=io.StringIO())


def _generation(db) -> int:
    """The run's current generation in db (0 until the file and its run exist)."""
    from demewalk.master.store import StoreError

    try:
        with Store(db, create=False) as s:
            return s.run_by_name("main").generation
    except StoreError:
        return 0


def _start_run(tmp_path, name: str, *args: str) -> tuple[list[str], subprocess.Popen[bytes]]:
    """`demewalk run` of the cheap config to GENERATIONS with args, in a session of its own (a signal
    sent to it reaches it alone, as `kill PID` does); its output in tmp_path/name.out and .err."""
    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(cheap_config().canonical_json())
    cmd = [sys.executable, "-m", "demewalk.master.cli", "run", "--db", str(tmp_path / "run.db"), "--config",
           str(cfg_file), "--generations", str(GENERATIONS), *args]
    with open(tmp_path / f"{name}.out", "wb") as out, open(tmp_path / f"{name}.err", "wb") as err:
        return cmd, subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=err, start_new_session=True)


def _wait_until(proc: subprocess.Popen[bytes], err, pred, what: str) -> None:
    deadline = time.monotonic() + 300
    while not pred():
        assert proc.poll() is None, err.read_text()[-3000:]
        assert time.monotonic() < deadline, f"the run made no progress: {what}"
        time.sleep(0.2)  # polling the database file, not synchronising on elapsed time


def _worker_tree(proc: subprocess.Popen[bytes], evaluators: int):
    """The processes under a `demewalk run`: its workers' service and, under it, its evaluating processes."""
    tree = descendants(proc.pid)
    (service,) = [p for p in tree if p.ppid == proc.pid]
    assert "demewalk.worker.service" in service.cmdline, tree
    assert len([p for p in tree if "spawn_main" in p.cmdline and p.ppid == service.pid]) == evaluators, tree
    return tree


@contextmanager
def _reaping(proc: subprocess.Popen[bytes]) -> Iterator[list[Any]]:
    """A list to put the run's worker processes in; whatever happens, none of them nor the run outlives the block."""
    tree: list[Any] = []
    try:
        yield tree
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
        kill_left(tree)


def test_sigterm_stops_a_run_and_its_local_workers_and_the_same_command_resumes_it(tmp_path, reference):
    """`kill PID` (systemd, docker stop, a batch scheduler) on `demewalk run --processes 2` after a
    generation: the Ctrl-C stop. Exit code 143, one line saying how to resume, none of its worker
    processes left, every committed result kept; the same command then finishes the uninterrupted run."""
    db = tmp_path / "run.db"
    cmd, first = _start_run(tmp_path, "first", "--processes", "2")
    with _reaping(first) as tree:
        _wait_until(first, tmp_path / "first.err", lambda: _generation(db) >= 1, "no generation committed")
        tree += _worker_tree(first, 2)
        first.send_signal(signal.SIGTERM)
        rc = first.wait(timeout=120)
        left = wait_gone(tree, 60)
    out, err = (tmp_path / "first.out").read_text(), (tmp_path / "first.err").read_text()
    assert rc == 128 + signal.SIGTERM, err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    assert left == [], "processes of the run's workers outlived it"
    with Store(db, create=False) as s:
        s.check_integrity()
        g = s.run_by_name("main").generation
    assert 1 <= g < GENERATIONS, "it was stopped after a generation and before the end"
    assert [ln for ln in out.splitlines() if ln.startswith("stopped")] == [
        f"stopped at generation {g}; run the same command again to resume"]
    kept = history(db)["evaluations"]
    done = sum(1 for job in kept if job.startswith(f"main:{g}:"))  # results of generation g committed at the stop

    with open(tmp_path / "second.out", "wb") as fh:
        second = subprocess.run(cmd, cwd=ROOT, stdout=fh, stderr=subprocess.PIPE, timeout=600)
    assert second.returncode == 0, second.stderr.decode()[-3000:]
    out = (tmp_path / "second.out").read_text()
    assert f"generation {g}, target {GENERATIONS}" in out.splitlines()[0]
    # it dispatched only the jobs of generation g whose results were not committed before the stop
    assert re.search(rf"^gen {g:5d} \| {30 - done:4d} evals", out, re.M), out
    got = history(db)
    assert {job: got["evaluations"][job] for job in kept} == kept
    assert got == reference


def test_a_killed_run_takes_its_local_workers_with_it(tmp_path):
    """kill -9 of `demewalk run --processes 2`: no `finally` runs, yet its workers' service and the
    evaluating processes under it stop (the kernel signals the service when its parent dies)."""
    _, proc = _start_run(tmp_path, "run", "--processes", "2")
    with _reaping(proc) as tree:
        _wait_until(proc, tmp_path / "run.err", lambda: _committed(tmp_path / "run.db") >= 1, "no result")
        tree += _worker_tree(proc, 2)
        proc.kill()
        assert proc.wait(timeout=30) == -signal.SIGKILL
        left = wait_gone(tree, 60)
        assert left == [], ("processes of the run's workers outlived it", (tmp_path / "run.err").read_text()[-3000:])


def test_a_run_whose_terminal_goes_away_stops_cleanly_and_resumes(tmp_path, reference):
    """The terminal of `demewalk run` closes: its output is gone (here a pipe whose reader left) and it
    gets SIGHUP. Whichever comes first, the run stops as after Ctrl-C, with no traceback, 128 + SIGHUP
    or 128 + SIGPIPE, no worker left and every committed result kept; the same command finishes it."""
    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(cheap_config().canonical_json())
    db = tmp_path / "run.db"
    cmd = [sys.executable, "-m", "demewalk.master.cli", "run", "--db", str(db), "--config", str(cfg_file),
           "--generations", str(GENERATIONS), "--processes", "2"]
    with open(tmp_path / "first.err", "wb") as err:
        first = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=err, start_new_session=True,
                                 preexec_fn=default_stop_signals)
    with _reaping(first) as tree:
        _wait_until(first, tmp_path / "first.err", lambda: _generation(db) >= 1, "no generation committed")
        tree += _worker_tree(first, 2)
        assert first.stdout is not None
        first.stdout.close()  # the reader leaves: the run's next write fails
        first.send_signal(signal.SIGHUP)
        rc = first.wait(timeout=120)
        left = wait_gone(tree, 60)
    err_text = (tmp_path / "first.err").read_text()
    assert rc in (128 + signal.SIGHUP, 128 + signal.SIGPIPE), err_text[-3000:]
    assert "Traceback" not in err_text and "Exception ignored" not in err_text, err_text[-3000:]
    assert left == [], "processes of the run's workers outlived it"
    with Store(db, create=False) as s:
        s.check_integrity()
        assert s.run_by_name("main").generation < GENERATIONS
    kept = history(db)["evaluations"]
    second = subprocess.run(cmd, cwd=ROOT, capture_output=True, timeout=600)
    assert second.returncode == 0, second.stderr.decode()[-3000:]
    got = history(db)
    assert {job: got["evaluations"][job] for job in kept} == kept
    assert got == reference
