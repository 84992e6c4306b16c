"""`demewalk run` and `demewalk master`: drive a run of a SQLite file, its jobs evaluated on this machine or over Zenoh.

Which run and which config a command works on (the file's only run, a new "main", the stored
config or a changed one) is master/run_open.py's. This module drives the run it opened: the
engine, the dispatcher its jobs go through, the local workers (worker/simulate.py) that serve
them in `run`, the dashboard, and what is printed.

Progress is printed as the run goes: a line per generation with the evaluation rate and, per
occupied deme, its occupancy, mean and best score and threshold, and the highest deme reached so far.
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import zenoh

from demewalk.common.config import RunConfig
from demewalk.common.genome import GenomeLayout
from demewalk.common.messages import EvalJob, EvalResult
from demewalk.common.protocol import BestGenome
from demewalk.common.zconf import (
    embedded_config,
    free_port,
    loopback_endpoint,
    loopback_master_config,
    open_session,
)
from demewalk.master.dispatch import (
    Dispatcher,
    DispatchOptions,
    MismatchPolicy,
    StatusBoard,
    TrialJobs,
)
from demewalk.master.engine import Engine, EvaluateBatch, GenerationReport, stop_on_sigint
from demewalk.master.history import HistorySource
from demewalk.master.run_open import (
    _check_name,
    _dispatch_options,
    _new_file_config,
    _session_config,
    open_or_start,
    resolve_run_name,
)
from demewalk.master.store import Store
from demewalk.worker import simulate

#: The demonstration `make run` performs (README "The first run" has its measured length).
DEMO_GENERATIONS = 6
#: A job not answered within this time (s) goes to another worker: a hung worker's lease. It is a
#: process option, not part of the run's config, because it cannot change any result.
DEFAULT_LEASE_S = 120.0


@dataclass(frozen=True, slots=True)
class RunOutcome:
    """Where a `demewalk run` left its run."""

    db: Path
    run_name: str
    run_id: int
    generation: int
    stopped: bool
    grown: bool = False  # stopped because the walk grew (master/growth.py), not by a signal or a target


def _fmt(x: float | None) -> str:
    if x is None or not math.isfinite(x):
        return "-"
    return f"{x:.2f}"


class ProgressPrinter:
    """Prints a line per generation: evaluation rate, highest deme ever invaded, occupied demes."""

    def __init__(self, out: TextIO = sys.stdout, highest_invaded: int = 0) -> None:
        self.out = out
        self.highest = highest_invaded

    def __call__(self, rep: GenerationReport) -> None:
        rate = rep.n_dispatched / rep.evaluate_s if rep.evaluate_s > 0 else 0.0
        occupied = [s for s in rep.stats if s.occupancy > 0]
        self.highest = max([self.highest, *(inv.deme for inv in rep.invasions)])
        for inv in rep.invasions:
            print(f"  ** deme {inv.deme} invaded in generation {rep.generation} "
                  f"(founder {inv.individual_id}, score {inv.score:.2f})", file=self.out)
        demes = "  ".join(
            f"d{s.deme}:{s.occupancy} mean {_fmt(s.mean)} best {_fmt(s.max)} thr {_fmt(s.threshold)}"
            for s in occupied
        )
        print(f"gen {rep.generation:5d} | {rep.n_dispatched:4d} evals {rate:6.1f}/s | highest invaded "
              f"{self.highest:2d} | {demes}", file=self.out, flush=True)


def _best_fn(reader: Store, run_id: int, name: str) -> Callable[[int], BestGenome | None]:
    """The best-genome queryable's source: reads `reader` (a Store of its own) in the calling thread."""

    def best(deme: int) -> BestGenome | None:
        found = reader.best(run_id, deme)
        if found is None:
            return None
        ind, ev = found
        assert ind.genome is not None and ev.score is not None
        return BestGenome(run_id=name, deme=deme, generation=ev.generation, score=ev.score, genome=ind.genome,
                          individual=str(ind.id), trial_seeds=tuple(t.seed for t in ev.trials))

    return best


_NO_OPTIONS = DispatchOptions()


def _print_spot(opts: DispatchOptions, out: TextIO, alone: bool = False) -> None:
    """The line that says spot checks are on (nothing when they are off)."""
    if opts.spot_fraction <= 0:
        return
    note = "; one worker only, so every chosen job goes unchecked" if alone else ""
    print(f"  spot checks: {100 * opts.spot_fraction:g} % of the jobs evaluated again by another worker and compared, "
          f"on a mismatch {opts.on_mismatch}{note}", file=out, flush=True)


def _with_ticker(evaluate_batch: EvaluateBatch, out: TextIO) -> EvaluateBatch:
    """evaluate_batch that, on a terminal, shows a progress bar of the generation's evaluations
    (gone when the generation's line is printed); elsewhere evaluate_batch itself."""
    if not out.isatty():
        return evaluate_batch
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(file=out)

    def ticking(jobs: list[EvalJob]) -> Iterator[EvalResult]:
        t0, n = time.perf_counter(), 0
        results = evaluate_batch(jobs)
        bar = Progress(TextColumn(f"  generation {jobs[0].generation if jobs else '-'}"), BarColumn(),
                       MofNCompleteColumn(), TextColumn("evaluations {task.fields[rate]}"), TimeElapsedColumn(),
                       console=console, transient=True)
        task = bar.add_task("evaluations", total=len(jobs), rate="")
        try:
            with bar:
                for res in results:
                    n += 1
                    bar.update(task, completed=n, rate=f"{n / max(1e-9, time.perf_counter() - t0):.1f}/s")
                    yield res
        finally:
            close = getattr(results, "close", None)
            if callable(close):
                close()

    return ticking


@dataclass(frozen=True, slots=True)
class OpenRun:
    """A run open in its store, ready to be driven: its id, name and config (the stored one, or the
    change open_or_start allowed)."""

    store: Store
    run_id: int
    name: str
    cfg: RunConfig


@dataclass(frozen=True, slots=True, kw_only=True)
class LoopOptions:
    """How far a run's loop goes, and how its jobs are handed out: until `generations` life cycles
    are done in total (or `evaluations` evaluations, when given); a silent worker's job re-issued
    after lease_s (s); allow_change lets the engine record a config change; dispatch: spot checks,
    shared pre-walks, trial jobs. None of these changes any result."""

    generations: int
    lease_s: float = DEFAULT_LEASE_S
    allow_change: bool = False
    evaluations: int | None = None
    dispatch: DispatchOptions = _NO_OPTIONS


def _drive(
    run: OpenRun,
    loop: LoopOptions,
    session: zenoh.Session,
    workers: contextlib.AbstractContextManager[object],
    out: TextIO,
    dashboard: socket.socket | None = None,
) -> RunOutcome:
    """Run the engine on `run` as `loop` says, its jobs dispatched over `session` while `workers` serve
    them; with a dashboard socket, serve the dashboard meanwhile."""
    store, run_id, name, cfg = run.store, run.run_id, run.name, run.cfg
    generations, lease_s, allow_change = loop.generations, loop.lease_s, loop.allow_change
    evaluations, dispatch = loop.evaluations, loop.dispatch
    layout = GenomeLayout.from_config(cfg.trajectory, cfg.network)
    record = store.run(run_id)
    home = record.config().evolution.n_demes - 1 if record.config().evolution.single_deme else 0
    highest = max([home, *(i.deme for i in store.invasions(run_id))])
    board = StatusBoard(record.generation, highest)
    printer = ProgressPrinter(out, highest)

    def on_generation(rep: GenerationReport) -> None:
        board.update(rep)
        printer(rep)

    # The queryable reads through a Store of its own, opened once rather than once per query.
    with Store(store.path, create=False) as reader, Dispatcher(
            session, name, cfg, lease_s, status_fn=board.status, best_fn=_best_fn(reader, run_id, name),
            history_fn=HistorySource(Path(store.path), run_id, name), **dispatch.dispatcher_kwargs(),  # type: ignore[arg-type]
    ) as dispatcher, workers, _dashboard(session, dashboard, name, out):
        engine = Engine(store, run_id, cfg, layout, _with_ticker(dispatcher.evaluate_batch, out),
                        allow_config_change=allow_change, on_generation=on_generation,
                        foresee=dispatcher.foresee)
        # A Ctrl-C in a terminal reaches the local workers too; the engine must not wait for them.
        dispatcher.stop = engine.stop
        with stop_on_sigint(engine):
            progress = engine.run(generations, evaluations)
    st = dispatcher.stats()
    if st.spot_fraction > 0:
        odd = f" (workers {', '.join(st.spot_mismatch_workers)})" if st.spot_mismatch_workers else ""
        print(f"spot checks: {st.spot_checked} compared, {st.spot_mismatches} mismatched{odd}, "
              f"{st.spot_unchecked} unchecked", file=out)
    pw = dispatcher.prewalk_stats()
    if pw is not None and pw.claimed:
        print(f"pre-walks: {pw.stored} simulated once and shared ({pw.hinted} ahead of their generation), "
              f"{pw.served} served, {pw.claimed - pw.stored} claimed but not delivered, {pw.rejected} refused",
              file=out)
    grown = progress.grown and not engine.stop.is_set()  # a Ctrl-C at the same time wins: it stops
    if grown:
        note = store.config_changes(run_id)[-1].note
        print(f"the walk grew at generation {progress.generation}: {note.removeprefix('growth: ')}",
              file=out, flush=True)
    elif progress.stopped:
        print(f"stopped at generation {progress.generation}; run the same command again to resume", file=out)
    return RunOutcome(Path(store.path), name, run_id, progress.generation, progress.stopped, grown)


@contextlib.contextmanager
def _dashboard(session: zenoh.Session, sock: socket.socket | None, name: str, out: TextIO) -> Iterator[None]:
    """Serve the dashboard of this run on sock while the block runs (nothing without a socket)."""
    if sock is None:
        yield
        return
    from demewalk.master.dashboard.server import Dashboard, default_renderer

    with Dashboard(session, sock, default_run=name, renderer=default_renderer()) as dash:
        print(f"  dashboard: {dash.url}?run={name}", file=out, flush=True)
        yield


def run_local(
    db: Path,
    cfg: RunConfig | None,
    *,
    name: str | None = None,
    generations: int,
    processes: int,
    single_process: bool,
    overrides: Sequence[str] = (),
    lease_s: float = DEFAULT_LEASE_S,
    allow_change: bool = False,
    seed_from: Sequence[Path] = (),
    evaluations: int | None = None,
    dashboard_port: int | None = None,
    spot_check: float = 0.0,
    on_mismatch: MismatchPolicy = "warn",
    share_prewalks: bool = True,
    trial_jobs: TrialJobs = "auto",
    out: TextIO = sys.stdout,
) -> RunOutcome:
    """Start or resume run `name` in db and advance it until `generations` life cycles are done
    (or, with `evaluations`, that many evaluations in total). name None: the file's only run, or
    DEFAULT_RUN in a file without runs (resolve_run_name); cfg and overrides: --config and --set,
    as open_or_start takes them. With dashboard_port, serve the dashboard on
    127.0.0.1:dashboard_port meanwhile (a port in use is a DashboardError, at once).
    spot_check: the fraction of jobs evaluated by a second worker process and compared (0: none),
    on_mismatch what a difference does (master/dispatch/book.py); share_prewalks: each condition's
    pre-walk simulated once and served to every process (master/dispatch/prewalks.py); trial_jobs:
    one job per trial (master/dispatch/split.py); none of these changes any result.

    Jobs go through the Zenoh protocol either way: to local worker processes over loopback (no port
    beyond 127.0.0.1), or, with single_process, to a worker thread over an in-process session.
    """
    if name is not None:
        _check_name(name)
    dispatch = _dispatch_options(spot_check, on_mismatch, share_prewalks, trial_jobs)
    given = tuple(overrides)
    cfg, overrides = _new_file_config(db, cfg, overrides)
    with contextlib.ExitStack() as stack:
        sock = None
        if dashboard_port is not None:
            from demewalk.master.dashboard.server import bind

            sock = stack.enter_context(bind(dashboard_port))  # before anything starts: a taken port stops here
        while True:
            outcome = _run_local(db, cfg, name=name, generations=generations, processes=processes,
                                 single_process=single_process, overrides=overrides, lease_s=lease_s,
                                 allow_change=allow_change, seed_from=seed_from, evaluations=evaluations,
                                 dashboard=sock, dispatch=dispatch, out=out)
            if not outcome.grown:
                return outcome
            # The workers and the dispatcher hold the old config's digest: the same run is opened again
            # on the config the growth stored, with the --set values laid on it, as the same command
            # given again would open it (a --config file is the walk before the growth: not again).
            name, cfg, overrides = outcome.run_name, None, given
            print("  going on under the grown config", file=out, flush=True)


def _run_local(
    db: Path,
    cfg: RunConfig | None,
    *,
    name: str | None,
    generations: int,
    processes: int,
    single_process: bool,
    overrides: Sequence[str],
    lease_s: float,
    allow_change: bool,
    seed_from: Sequence[Path],
    evaluations: int | None,
    dashboard: socket.socket | None,
    dispatch: DispatchOptions,
    out: TextIO,
) -> RunOutcome:
    db.parent.mkdir(parents=True, exist_ok=True)
    with Store(db) as store:
        name = resolve_run_name(store, name, out)
        run_id, run_cfg = open_or_start(store, cfg, name, allow_change, seed_from, overrides, out)
        run_cfg.world.robot_file()  # the robot its evaluations load: missing or altered stops here
        n = processes or os.cpu_count() or 1
        mode = "in this process" if single_process else f"{n} local worker process(es) over loopback"
        print(f"run {name!r} (id {run_id}) in {db}: generation {store.run(run_id).generation}, target "
              f"{generations}, config {run_cfg.digest()[:12]}, evaluating {mode}", file=out, flush=True)
        _print_spot(dispatch, out, alone=single_process or n == 1)
        opened = OpenRun(store, run_id, name, run_cfg)
        loop = LoopOptions(generations=generations, lease_s=lease_s, allow_change=allow_change,
                           evaluations=evaluations, dispatch=dispatch)
        if single_process:
            with zenoh.open(embedded_config()) as session:
                return _drive(opened, loop, session, simulate.in_process_worker(session), out, dashboard)
        port = free_port()
        print(f"  live status: demewalk status --connect {loopback_endpoint(port)} [--watch]", file=out, flush=True)
        with zenoh.open(loopback_master_config(port)) as session:
            return _drive(opened, loop, session, simulate.local_workers([loopback_endpoint(port)], n), out, dashboard)


def run_master(
    db: Path,
    cfg: RunConfig | None,
    *,
    name: str | None = None,
    generations: int,
    listen: list[str],
    connect: list[str],
    overrides: Sequence[str] = (),
    lease_s: float = DEFAULT_LEASE_S,
    allow_change: bool = False,
    zenoh_config: str | None = None,
    evaluations: int | None = None,
    spot_check: float = 0.0,
    on_mismatch: MismatchPolicy = "warn",
    share_prewalks: bool = True,
    trial_jobs: TrialJobs = "auto",
    out: TextIO = sys.stdout,
) -> RunOutcome:
    """`demewalk master`: the same run loop, its jobs served to whatever workers reach the session
    (name, cfg, overrides, spot_check, on_mismatch: as for run_local; spot checks between any two of them)."""
    if name is not None:
        _check_name(name)
    dispatch = _dispatch_options(spot_check, on_mismatch, share_prewalks, trial_jobs)
    session_cfg = _session_config(listen, connect, zenoh_config)  # before the file is made
    cfg, overrides = _new_file_config(db, cfg, overrides)
    db.parent.mkdir(parents=True, exist_ok=True)
    with Store(db) as store:
        name = resolve_run_name(store, name, out)
        run_id, run_cfg = open_or_start(store, cfg, name, allow_change, overrides=overrides, out=out)
        print(f"master for run {name!r} (id {run_id}) in {db}: generation {store.run(run_id).generation}, "
              f"target {generations}, listen {listen or '-'}, connect {connect or '-'}", file=out, flush=True)
        _print_spot(dispatch, out)
        loop = LoopOptions(generations=generations, lease_s=lease_s, allow_change=allow_change,
                           evaluations=evaluations, dispatch=dispatch)
        with open_session(session_cfg, retry_s=None) as session:
            outcome = _drive(OpenRun(store, run_id, name, run_cfg), loop, session, contextlib.nullcontext(), out)
    if outcome.grown:  # its workers, wherever they are, hold the old config: a new master serves the new one
        print("  run the same command again to go on under the grown config", file=out, flush=True)
    return outcome
