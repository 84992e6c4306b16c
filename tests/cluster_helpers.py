"""Helpers for tests that run real demewalk processes: a cheap config, store comparisons, and the
processes a command started (read from /proc)."""

from __future__ import annotations

import contextlib
import os
import signal
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

from demewalk.common.config import RunConfig, apply_overrides
from demewalk.master.store import Store

#: One deme of 30, two trials each: a real but short evolution; everything kept for comparisons.
CHEAP = ["evolution.max_alive=30", "trial.n_trials=2", "seed=4242", "evolution.genome_retention=all"]


def cheap_config(retention: str = "all") -> RunConfig:
    """The cheap config; retention "population_and_best" is the default of a real run."""
    return apply_overrides(RunConfig(), [*CHEAP, f"evolution.genome_retention={retention}"])


def history(db: Path, name: str = "main") -> dict[str, object]:
    """Everything of a run that must not depend on how it was evaluated: every table of the file as
    tables() reads it (individuals of all generations with parents and positions, genomes, evaluations
    with their trials, deme statistics, migrations, invasions, counters), and, for readable failures
    and counts, the run's generation and its evaluations by job id (score and trials)."""
    with Store(db, create=False) as s:
        run = s.run_by_name(name)
        evals = {
            e.job_id: (e.score, [(t.seed, t.time_survived_s, t.total, dict(t.terms)) for t in e.trials])
            for e in s.evaluations(run.id)
        }
    return {"generation": run.generation, "evaluations": evals,
            **{f"table {t}": rows for t, rows in tables(db).items()}}


#: Columns that say when or where, not what: wall-clock times and the evaluating worker's name.
_CIRCUMSTANCE = {"created_at", "completed_at", "changed_at", "wall_time_s", "worker"}


def tables(db: Path) -> dict[str, list[tuple[object, ...]]]:
    """Every table of the file, every row, in a canonical order, without the columns of _CIRCUMSTANCE:
    runs and counters, individuals of all generations with parents and positions, genomes,
    evaluations with their trials, deme statistics, migrations, invasions, config changes."""
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        names = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table' ORDER BY name")]
        out: dict[str, list[tuple[object, ...]]] = {}
        for t in names:
            cols = [r[1] for r in con.execute(f"PRAGMA table_info({t})") if r[1] not in _CIRCUMSTANCE]
            out[t] = sorted(con.execute(f"SELECT {', '.join(cols)} FROM {t}").fetchall(), key=repr)
        return out
    finally:
        con.close()


def fake_reference(db: Path, cfg: RunConfig, generations: int, name: str = "main") -> None:
    """The undisturbed single-process run of cfg with tests/fake_eval.py's evaluator, to `generations`."""
    from demewalk.common.genome import GenomeLayout
    from demewalk.master.engine import Engine, start_run
    from tests.fake_eval import FakeEvaluator

    fake = FakeEvaluator(cfg, 0.0)
    layout = GenomeLayout.from_config(cfg.trajectory, cfg.network)
    with Store(db) as s:
        run_id = start_run(s, cfg, layout, name)
        Engine(s, run_id, cfg, layout, lambda jobs: (fake.evaluate(j, "reference") for j in jobs)).run(generations)


# -- processes -------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Proc:
    """A process as /proc shows it; (pid, start) names it even after its pid is reused."""

    pid: int
    ppid: int
    start: int  # start time after boot, in clock ticks
    state: str  # "Z": a zombie, dead but not yet reaped
    cmdline: str


def _proc(pid: int) -> Proc | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    except (FileNotFoundError, ProcessLookupError):
        return None
    # The command name, in parentheses, may hold spaces and parentheses: the fields follow its last ")".
    fields = stat[stat.rindex(")") + 2:].split()
    return Proc(pid=pid, ppid=int(fields[1]), start=int(fields[19]), state=fields[0], cmdline=cmdline)


def descendants(root: int) -> list[Proc]:
    """The processes below process `root` now (its children, theirs, ...), from a scan of /proc."""
    procs = [p for p in (_proc(int(d.name)) for d in Path("/proc").iterdir() if d.name.isdigit()) if p is not None]
    out: list[Proc] = []
    parents = {root}
    while True:
        found = [p for p in procs if p.ppid in parents and p not in out]
        if not found:
            return out
        out += found
        parents = {p.pid for p in found}


def running(procs: list[Proc]) -> list[Proc]:
    """Those of procs that still run: the same pid and start time, and not a zombie."""
    now = [(p, _proc(p.pid)) for p in procs]
    return [p for p, q in now if q is not None and q.start == p.start and q.state != "Z"]


def wait_gone(procs: list[Proc], timeout_s: float) -> list[Proc]:
    """Poll until none of procs runs or timeout_s has passed; those still running (none: all gone)."""
    deadline = time.monotonic() + timeout_s
    while (left := running(procs)) and time.monotonic() < deadline:
        time.sleep(0.2)  # polling /proc, not synchronising on elapsed time
    return left


def kill_left(procs: list[Proc]) -> None:
    """SIGKILL those of procs that still run (a failed test's leftovers; only processes it started)."""
    for p in running(procs):
        with contextlib.suppress(ProcessLookupError):
            os.kill(p.pid, signal.SIGKILL)


def default_stop_signals() -> None:
    """A child's preexec_fn: SIGHUP and SIGTERM do what they do by default on it, even when the tests
    were started with them ignored (`nohup make test`), which a child inherits and demewalk keeps."""
    for sig in (signal.SIGHUP, signal.SIGTERM):
        signal.signal(sig, signal.SIG_DFL)
