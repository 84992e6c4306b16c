"""The commands that evolve a run: `demewalk run` (on this machine) and `demewalk master` (over Zenoh).

`register(subparsers)` adds them to the `demewalk` parser (master/cli.py); `spot_args` adds the
dispatch options they share with `demewalk campaign` (master/campaign_cli.py). The handlers parse
arguments and call master/run_cmd.py, which drives the run.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Final, TextIO

from demewalk.common.argtypes import fraction, nonnegative_int, positive_float, positive_int
from demewalk.common.cli_args import config_args, config_from_args, endpoints_arg, zenoh_config_arg
from demewalk.common.config import RunConfig
from demewalk.master.dispatch import POLICIES
from demewalk.master.dispatch.spot import DEFAULT_SPOT_FRACTION

if TYPE_CHECKING:
    from demewalk.common.cli_args import Subparsers
    from demewalk.master.run_cmd import RunOutcome

#: The exit code of a command stopped by Ctrl-C: 128 + SIGINT, what a shell reports for it.
INTERRUPTED: Final = 130


def _evaluations_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--evaluations", type=nonnegative_int, metavar="N",
                   help="also stop at the first generation boundary with N evaluations done in total "
                        "(an evaluation budget)")


def spot_args(p: argparse.ArgumentParser) -> None:
    """--spot-check and --on-mismatch: process options (like --lease), not part of the run's config."""
    p.add_argument("--spot-check", type=fraction, default=DEFAULT_SPOT_FRACTION, metavar="FRACTION",
                   help="evaluate this fraction of the jobs (chosen by job id) on a second worker and compare "
                        f"the two results bit for bit (default {DEFAULT_SPOT_FRACTION}; 0: off)")
    p.add_argument("--on-mismatch", choices=POLICIES, default="warn",
                   help="when a spot check's two results differ: warn (log it, keep the first result, go on) "
                        "or stop the run (default warn)")
    p.add_argument("--prewalks", choices=("shared", "local"), default="shared",
                   help="shared (default): each trial condition's pre-walk is simulated once, by one worker, "
                        "and served to the others; local: every worker process simulates its own (the same bits)")
    p.add_argument("--trial-jobs", choices=("auto", "on", "off"), default="auto",
                   help="on: one job per trial, five times the work units for a large cluster; auto (default): "
                        "when a generation would give the workers fewer than 4 jobs each; off: never (the same bits)")


# -- runs ------------------------------------------------------------------------------------------
def _config_request(args: argparse.Namespace) -> tuple[RunConfig | None, list[str]]:
    """(cfg, overrides) for run and master: --config FILE, with its --set, is a whole config (checked
    here, before anything is made); --set alone stays a list of overrides, to be laid on the stored
    config of the run it resumes (or on the defaults for a new run)."""
    if args.config:
        return config_from_args(args), []
    return None, list(args.overrides)


def _cmd_run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from demewalk.master.export import controller_path
    from demewalk.master.run_cmd import DEMO_GENERATIONS, run_local

    cfg, overrides = _config_request(args)
    generations = args.generations if args.generations is not None else (DEMO_GENERATIONS if args.demo else 50)
    db = Path(args.db or ("runs/demo.db" if args.demo else "runs/demewalk.db"))
    name = args.run
    if args.from_archive:
        from demewalk.master.archive import restore_for_run

        name, restored = restore_for_run(args.from_archive, db, args.run)
        print(f"run {name!r} restored from {args.from_archive} into {db}" if restored else
              f"run {name!r} is already in {db}: resuming it, --from-archive is not used")
    outcome = run_local(db, cfg, name=name, generations=generations, processes=args.processes,
                        single_process=args.single_process, overrides=overrides, lease_s=args.lease,
                        allow_change=args.allow_config_change,
                        seed_from=[controller_path(p) for p in args.seed_from],
                        evaluations=args.evaluations, dashboard_port=args.dashboard,
                        spot_check=args.spot_check, on_mismatch=args.on_mismatch,
                        share_prewalks=args.prewalks == "shared", trial_jobs=args.trial_jobs)
    prog = os.path.relpath(sys.argv[0]) if os.sep in sys.argv[0] else "demewalk"
    if args.demo and not outcome.stopped:
        fig, index = write_demo_pictures(outcome)
        print(f"Figure 6:    {fig.resolve()}")
        print(f"the report:  {index.resolve()}  (open it in a browser)")
    print(f"database: {outcome.db.resolve()} (run {outcome.run_name!r}, generation {outcome.generation})")
    print(f"  look at it:  {prog} plot {outcome.db} --out deme-scores.png   (Figure 6)")
    print(f"               {prog} report {outcome.db} --out report/   (an HTML page with a filmstrip and an animation)")
    target = generations if outcome.stopped else outcome.generation + generations
    budget = f" --evaluations {args.evaluations}" if outcome.stopped and args.evaluations is not None else ""
    print(f"  {'resume' if outcome.stopped else 'continue'}:    {prog} run --db {outcome.db} --run {outcome.run_name} "
          f"--generations {target}{budget}")
    print(f"  watch it:    {prog} run --db {outcome.db} --run {outcome.run_name} --generations {target}{budget} "
          "--dashboard 8080   (then open http://127.0.0.1:8080/)")
    return INTERRUPTED if outcome.stopped else 0


def _cmd_master(args: argparse.Namespace) -> int:
    from pathlib import Path

    from demewalk.master.run_cmd import run_master

    cfg, overrides = _config_request(args)
    outcome = run_master(Path(args.db), cfg, name=args.run, generations=args.generations, listen=args.listen,
                         connect=args.connect, overrides=overrides, lease_s=args.lease,
                         allow_change=args.allow_config_change, zenoh_config=args.zenoh_config,
                         evaluations=args.evaluations, spot_check=args.spot_check, on_mismatch=args.on_mismatch,
                         share_prewalks=args.prewalks == "shared", trial_jobs=args.trial_jobs)
    print(f"run {outcome.run_name!r} at generation {outcome.generation} in {outcome.db}")
    return INTERRUPTED if outcome.stopped else 0


def register(sub: Subparsers) -> None:
    """`demewalk run` (a run on this machine) and `demewalk master` (a run served over Zenoh)."""
    from demewalk.master.run_cmd import DEFAULT_LEASE_S

    p = sub.add_parser("run", help="start or resume a run and evolve it on this machine")
    p.add_argument("--db", metavar="PATH", help="SQLite file (default runs/demewalk.db; runs/demo.db with --demo)")
    p.add_argument("--run", metavar="NAME",
                   help="run name inside the file (default: the file's only run, main in a file without runs, "
                        "or the archived name)")
    p.add_argument("--generations", type=nonnegative_int, help="run until this many generations are done in total")
    _evaluations_arg(p)
    p.add_argument("--processes", type=nonnegative_int, default=0, help="local worker processes (0: one per core)")
    p.add_argument("--single-process", action="store_true", help="evaluate in this process")
    p.add_argument("--demo", action="store_true", help="a short demonstration run (make run)")
    p.add_argument("--from-archive", metavar="FILE",
                   help="continue the run of an archive (`demewalk archive`): restored into --db unless it is there")
    p.add_argument("--dashboard", type=positive_int, nargs="?", const=8080, default=None, metavar="PORT",
                   help="serve the live dashboard on this machine's PORT (default 8080) while the run goes")
    p.add_argument("--allow-config-change", action="store_true",
                   help="resume an existing run with a different config (recorded): --set alone changes "
                        "the stored config, --config FILE replaces it")
    p.add_argument("--lease", type=positive_float, default=DEFAULT_LEASE_S, metavar="S",
                   help=f"seconds before a silent worker's job is re-issued (default {DEFAULT_LEASE_S:g})")
    p.add_argument("--seed-from", action="append", default=[], metavar="FILE|walker|walker-robust",
                   help="start a new run from an exported controller (demewalk export) or a shipped walker "
                        "('walker', 'walker-robust'), in its deme (repeatable)")
    spot_args(p)
    config_args(p)
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("master", help="run (or resume) the evolution, dispatching jobs over Zenoh")
    p.add_argument("--db", required=True, metavar="PATH", help="SQLite file of the run")
    p.add_argument("--run", metavar="NAME",
                   help="run name inside the file (default: the file's only run, main in a file without runs)")
    p.add_argument("--generations", type=nonnegative_int, default=5000, help="run until this many generations in total")
    _evaluations_arg(p)
    endpoints_arg(p, "--listen", "Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    endpoints_arg(p, "--connect", "Zenoh router to connect to, e.g. tcp/router:7447 (repeatable)")
    p.add_argument("--lease", type=positive_float, default=DEFAULT_LEASE_S, metavar="S",
                   help=f"seconds before a silent worker's job is re-issued (default {DEFAULT_LEASE_S:g})")
    p.add_argument("--allow-config-change", action="store_true",
                   help="resume an existing run with a different config (recorded): --set alone changes "
                        "the stored config, --config FILE replaces it")
    spot_args(p)
    config_args(p)
    zenoh_config_arg(p)
    p.set_defaults(func=_cmd_master)


def write_demo_pictures(outcome: RunOutcome, out: TextIO = sys.stdout) -> tuple[Path, Path]:
    """After the demo: Figure 6 as PNG and the HTML report, beside its database; their paths."""
    import time

    from demewalk.master.export import pick_run
    from demewalk.master.plots import plot_run
    from demewalk.master.report import build_report
    from demewalk.master.store import Store

    fig = outcome.db.with_name(f"{outcome.db.stem}-fig6.png")
    report_dir = outcome.db.with_name(f"{outcome.db.stem}-report")
    print("writing Figure 6 and the HTML report (it simulates and draws the best walks) ...", file=out, flush=True)
    t0 = time.perf_counter()
    with Store(outcome.db, create=False) as store:
        run = pick_run(store, outcome.run_name)
        plot_run(store, run, fig)
        index, _ = build_report(store, run, report_dir)
    print(f"  written in {time.perf_counter() - t0:.0f} s", file=out, flush=True)
    return fig, index
