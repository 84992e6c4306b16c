"""`demewalk campaign`: every run of a campaign file served at once by one master, over one session.

Each run gets what `demewalk master` gives its one run: its own store file, an Engine and a
Dispatcher serving `demewalk/<run>/...` (jobs, results, config, status, best, history). The
Dispatchers share the Zenoh session and are all declared before any engine starts, so a worker's
first discovery finds every run; each Engine then runs on its own thread with its own Store
connection. Workers pull from the runs in turn (worker/job_loop.py), so a run whose generation
is in its tail leaves the pool to the others, and no run waits while another has jobs queued.

A run that reaches its budget stops and its Dispatcher leaves the network; the campaign ends when
all have. One stop event is shared by every engine: Ctrl-C, SIGTERM and SIGHUP (master/cli.py
turns the latter into Ctrl-C) set it, every run stops between results with what it committed
kept, and the same command resumes them all. A run that fails (a job failing on every worker, a
spot-check mismatch under --on-mismatch stop, a store error) stops the others the same way, and
its error is the command's. Nothing here changes what a run computes: each run's history is the
one it would have served alone (tests/test_campaign.py).
"""

from __future__ import annotations

import contextlib
import io
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO, cast

from demewalk.common.config import RunConfig
from demewalk.common.genome import GenomeLayout
from demewalk.common.zconf import open_session
from demewalk.master.campaign import NO_GENERATION_LIMIT, CampaignSpec, RunSpec
from demewalk.master.dispatch import Dispatcher, DispatchOptions, StatusBoard
from demewalk.master.engine import Engine, GenerationReport, RunProgress, stop_on_sigint
from demewalk.master.history import HistorySource
from demewalk.master.run_cmd import (
    DEFAULT_LEASE_S,
    ProgressPrinter,
    RunOutcome,
    _best_fn,
    _new_file_config,
    _session_config,
    open_or_start,
)
from demewalk.master.store import Store

#: How long (s) the main thread waits for the runs' threads at each look (it must stay free for signals).
_JOIN_S = 0.2
#: How long (s) a run's thread may take to stop after the stop event, before the command leaves it.
_STOP_WAIT_S = 60.0


class _Prefixed(io.TextIOBase):
    """A text stream that writes each whole line to `out` as `[name] line`, one lock for all runs,
    so the runs' lines never interleave within a line."""

    def __init__(self, out: TextIO, name: str, lock: threading.Lock) -> None:
        self._out, self._prefix, self._lock, self._part = out, f"[{name}] ", lock, ""

    def write(self, s: str) -> int:
        text = self._part + s
        *lines, self._part = text.split("\n")
        if lines:
            with self._lock:
                self._out.write("".join(f"{self._prefix}{ln}\n" for ln in lines))
        return len(s)

    def flush(self) -> None:
        with self._lock:
            self._out.flush()


@dataclass
class _Served:
    """One run of the campaign as served: what opened it, its budget, and how its thread ended."""

    spec: RunSpec
    db: Path
    run_id: int
    cfg: RunConfig
    generations: int  # life cycles in total to stop at
    evaluations: int | None  # evaluations in total to stop at (None: no such budget)
    highest: int  # highest deme invaded so far (the home deme counts)
    generation: int  # where it starts
    out: TextIO
    progress: RunProgress | None = None
    error: BaseException | None = None
    dispatcher: Dispatcher | None = field(default=None, repr=False)

    @property
    def name(self) -> str:
        return self.spec.name


@dataclass(frozen=True, slots=True)
class CampaignOutcome:
    """Where a campaign left its runs: one RunOutcome per run, in the file's order."""

    runs: tuple[RunOutcome, ...]

    @property
    def stopped(self) -> bool:
        """Whether any run was stopped before its budget (the same command resumes it)."""
        return any(r.stopped for r in self.runs)


class _StopAll:
    """What stop_on_sigint asks to stop: every run of the campaign, through their shared event."""

    def __init__(self, stop: threading.Event) -> None:
        self.stop = stop

    def request_stop(self) -> None:
        self.stop.set()


def _budget_text(gens: int, evals: int | None) -> str:
    parts = ([] if gens == NO_GENERATION_LIMIT else [f"generation {gens}"]) + (
        [] if evals is None else [f"{evals} evaluations"])
    return " or ".join(parts)


def _open(spec: CampaignSpec, run: RunSpec, store_dir: Path, allow_change: bool, out: TextIO,
          lock: threading.Lock) -> _Served:
    """Start or resume one run in its file, as `demewalk master --db FILE --run NAME --set ...` does."""
    db = spec.db(run, store_dir)
    cfg, overrides = _new_file_config(db, None, spec.overrides(run))
    with Store(db) as store:
        run_id, run_cfg = open_or_start(store, cfg, run.name, allow_change, overrides=overrides, out=out)
        run_cfg.world.robot_file()  # the robot its evaluations load: missing or altered stops here
        rec = store.run(run_id)
        evo = run_cfg.evolution
        home = evo.n_demes - 1 if evo.single_deme else 0
        highest = max([home, *(i.deme for i in store.invasions(run_id))])
    gens, evals = spec.budget(run)
    return _Served(run, db, run_id, run_cfg, gens, evals, highest, rec.generation,
                   cast(TextIO, _Prefixed(out, run.name, lock)))


def _serve_one(s: _Served, stop: threading.Event, allow_change: bool, board: StatusBoard) -> None:
    """A run's thread: its engine, on a Store of its own, until its budget or the stop event."""
    assert s.dispatcher is not None
    printer = ProgressPrinter(s.out, s.highest)

    def on_generation(rep: GenerationReport) -> None:
        board.update(rep)
        printer(rep)

    try:
        with Store(s.db, create=False) as store:
            layout = GenomeLayout.from_config(s.cfg.trajectory, s.cfg.network)
            engine = Engine(store, s.run_id, s.cfg, layout, s.dispatcher.evaluate_batch,
                            allow_config_change=allow_change, on_generation=on_generation,
                            foresee=s.dispatcher.foresee)
            engine.stop = stop  # one event stops every run of the campaign
            s.dispatcher.stop = stop
            s.progress = engine.run(s.generations, s.evaluations)
    except BaseException as err:  # handed to the main thread, which raises it after the others stop
        s.error = err
        stop.set()
    finally:
        s.dispatcher.close()  # a finished run leaves the network: workers stop asking it for jobs


def serve_campaign(
    spec: CampaignSpec,
    store_dir: Path,
    *,
    listen: Sequence[str],
    connect: Sequence[str],
    lease_s: float = DEFAULT_LEASE_S,
    allow_change: bool = False,
    zenoh_config: str | None = None,
    dispatch: DispatchOptions | None = None,
    out: TextIO,
) -> CampaignOutcome:
    """Serve every run of `spec` (their files in store_dir) over one session until each reaches its
    budget or the campaign is stopped; lease_s: a silent worker's job is issued again after this
    many seconds; dispatch: spot checks, shared pre-walks, trial jobs (none changes a result).
    Raises the first error a run's thread ended with (ConfigError etc. before anything is served)."""
    session_cfg = _session_config(list(listen), list(connect), zenoh_config)  # before any file is made
    store_dir.mkdir(parents=True, exist_ok=True)
    lock = threading.Lock()
    served = [_open(spec, r, store_dir, allow_change, out, lock) for r in spec.runs]
    for s in served:
        print(f"run {s.name!r} (id {s.run_id}) in {s.db}: generation {s.generation}, until "
              f"{_budget_text(s.generations, s.evaluations)}, config {s.cfg.digest()[:12]}", file=out, flush=True)
    stop = threading.Event()
    threads: list[threading.Thread] = []
    with open_session(session_cfg, retry_s=None) as session, contextlib.ExitStack() as stack:
        boards = []
        for s in served:
            reader = stack.enter_context(Store(s.db, create=False))  # the queryables' own connection
            board = StatusBoard(s.generation, s.highest)
            s.dispatcher = stack.enter_context(Dispatcher(
                session, s.name, s.cfg, lease_s, status_fn=board.status, best_fn=_best_fn(reader, s.run_id, s.name),
                history_fn=HistorySource(s.db, s.run_id, s.name),
                **(dispatch or DispatchOptions()).dispatcher_kwargs(),  # type: ignore[arg-type]
            ))
            boards.append(board)
        print(f"master for {len(served)} runs ({', '.join(s.name for s in served)}): listen {list(listen) or '-'}, "
              f"connect {list(connect) or '-'}", file=out, flush=True)
        for s, board in zip(served, boards, strict=True):
            t = threading.Thread(target=_serve_one, args=(s, stop, allow_change, board), name=f"run-{s.name}")
            threads.append(t)
            t.start()
        try:
            with stop_on_sigint(_StopAll(stop)):
                while any(t.is_alive() for t in threads):
                    for t in threads:
                        t.join(_JOIN_S)
        finally:
            stop.set()  # a second Ctrl-C leaves here: the runs stop between results first
            for t in threads:
                t.join(_STOP_WAIT_S)
    errors = [s.error for s in served if s.error is not None]
    if errors:
        raise errors[0]
    outcomes = []
    for s in served:
        assert s.progress is not None
        if s.progress.stopped:
            print(f"stopped at generation {s.progress.generation}", file=s.out, flush=True)
        else:
            print(f"done at generation {s.progress.generation}", file=s.out, flush=True)
        outcomes.append(RunOutcome(s.db, s.name, s.run_id, s.progress.generation, s.progress.stopped))
    result = CampaignOutcome(tuple(outcomes))
    if result.stopped:
        print("campaign stopped; run the same command again to resume", file=out, flush=True)
    return result
