"""The `demewalk` command: one entry point, a subcommand per job.

build_parser() mounts every package's commands in the order the help lists them: config, run,
master, router, status, dashboard, best and the master's benchmarks are here; campaign is in
master/campaign_cli.py; bench, worker and balance are the worker's (worker/cli.py); evaluate and
ladder-check evaluate one genome (master/genome_cli.py); the commands that show a run are in
master/viz_cli.py, the run archives in master/archive_cli.py. Each subcommand's work lives in the
module that owns it; the handlers only parse arguments. main() runs each through the one guard of
the command line (master/cli_support.py run_command): an expected failure (a CliError: bad config,
a foreign or missing file, no such run) is one clear line on stderr and exit code 2. In `run`,
`master` and `campaign`, SIGTERM and SIGHUP (`kill`, systemd, `docker stop`, a batch scheduler, a
closed terminal) stop the run as Ctrl-C does; the exit code is then 128 + the signal's number (143
for SIGTERM), as for a process the signal had ended.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import os
import signal
import sys
import threading
from collections.abc import Iterator, Sequence
from types import FrameType
from typing import TYPE_CHECKING, Any, Final

from demewalk.common.argtypes import fraction, nonnegative_int, positive_float, positive_int
from demewalk.common.cli_args import OneLineParser, config_args, config_from_args, endpoints_arg, zenoh_config_arg
from demewalk.common.config import ConfigError, RunConfig
from demewalk.common.errors import CliError
from demewalk.master import archive_cli, campaign_cli, genome_cli, viz_cli
from demewalk.master.cli_support import run_command
from demewalk.master.dispatch import POLICIES
from demewalk.master.dispatch.spot import DEFAULT_SPOT_FRACTION
from demewalk.worker import cli as worker_cli

if TYPE_CHECKING:
    from demewalk.common.cli_args import Subparsers

#: The exit code of a command stopped by Ctrl-C: 128 + SIGINT, what a shell reports for it.
INTERRUPTED: Final = 130
#: The commands that evolve a run, and the signals that stop them as Ctrl-C does.
_STOPPABLE: Final = frozenset({"run", "master", "campaign"})
_STOP_SIGNALS: Final = tuple(getattr(signal, n) for n in ("SIGTERM", "SIGHUP") if hasattr(signal, n))


def _client_args(p: argparse.ArgumentParser) -> None:
    """Where a status client finds the master, and which run it asks about."""
    endpoints_arg(p, "--connect", "Zenoh endpoint of a router or master (default tcp/127.0.0.1:7447)")
    p.add_argument("--run", metavar="ID", help="run name (default: the only run on the network)")


def _evaluations_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--evaluations", type=nonnegative_int, metavar="N",
                   help="also stop at the first generation boundary with N evaluations done in total "
                        "(an evaluation budget)")


def _spot_args(p: argparse.ArgumentParser) -> None:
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


def _cmd_config(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    print(json.dumps(cfg.model_dump(mode="json"), indent=2, sort_keys=True))
    print(f"# digest {cfg.digest()}", file=sys.stderr)
    return 0


# -- the master's benchmarks, run by `demewalk bench` (worker/cli.py) ---------------------------------
def _bench_master(cfg: RunConfig, args: argparse.Namespace) -> dict[str, Any]:
    from demewalk.common.genome import GenomeLayout
    from demewalk.master.bench_master import measure_commit_results_per_s, measure_lifecycle_ms

    return {**measure_lifecycle_ms(GenomeLayout.from_config(cfg.trajectory, cfg.network)),
            **measure_commit_results_per_s(cfg)}


def _bench_cluster(cfg: RunConfig, args: argparse.Namespace) -> dict[str, Any]:
    from demewalk.master.bench_cluster import bench_cluster

    if len(args.workers) != 1:
        raise ConfigError("bench cluster: give one --workers N")
    return bench_cluster(cfg, args.workers[0], n_jobs=args.jobs, demes=args.demes, walker=args.genomes == "walker")


def _bench_scale(cfg: RunConfig, args: argparse.Namespace) -> dict[str, Any]:
    from pathlib import Path

    from demewalk.master.bench_scale import bench_scale

    first, _, last = args.generations.partition("-")
    try:
        g0, g1 = int(first), int(last or first)
    except ValueError:
        raise ConfigError(f"--generations {args.generations!r}: give FIRST-LAST, e.g. 600-750") from None
    return bench_scale(Path(args.from_archive), args.workers, g0, g1, args.every, today=not args.no_today)


def _bench_cluster_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", type=positive_int, nargs="+", default=[2],
                   help="cluster: worker processes; scale: the numbers of stand-in workers to replay with")
    p.add_argument("--from-archive", default="runs/ladder-r6.dwa", help="scale: the run whose generations to replay")
    p.add_argument("--generations", default="600-750", metavar="FIRST-LAST", help="scale: which generations")
    p.add_argument("--every", type=positive_int, default=10, help="scale: replay every N-th of those generations")
    p.add_argument("--no-today", action="store_true", help="scale: skip the replay with every new option off")
    p.add_argument("--jobs", type=positive_int, default=360, help="cluster: evaluations to time on each side")
    p.add_argument("--demes", type=nonnegative_int, nargs="+", default=[15, 16, 17, 18],
                   help="cluster: the demes whose tests the jobs run, spread evenly (default 15 16 17 18)")
    p.add_argument("--genomes", choices=("walker", "random"), default="walker",
                   help="cluster: genomes near the shipped walker's (they walk), or random ones (they fall early)")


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
    from demewalk.master.run_cmd import DEMO_GENERATIONS, run_local, write_demo_pictures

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


def _cmd_router(args: argparse.Namespace) -> int:
    from demewalk.master.router import run_router

    return int(run_router(args.listen, config_file=args.zenoh_config) or 0)


# -- asking a running master -----------------------------------------------------------------------
class Unreachable(CliError):
    """No master or router answered at the endpoints a client command was given."""


def _unreachable(args: argparse.Namespace, err: Exception) -> Unreachable:
    """The error that says where a client command looked for a master, and why it found none."""
    from demewalk.common.zconf import zenoh_reason

    where = ", ".join(args.connect) or "tcp/127.0.0.1:7447"
    return Unreachable(f"cannot reach {where} ({zenoh_reason(err)}); is a master or router running there? "
                       "(`demewalk run` prints its own endpoint)")


def _cmd_status(args: argparse.Namespace) -> int:
    import zenoh

    from demewalk.master.status_client import status_main

    try:
        return status_main(args.connect, args.run, args.json, args.watch or 0.0, config_file=args.zenoh_config)
    except zenoh.ZError as err:
        raise _unreachable(args, err) from None


def _cmd_best(args: argparse.Namespace) -> int:
    import zenoh

    from demewalk.master.status_client import best_main

    try:
        return best_main(args.connect, args.deme, args.out, args.run, config_file=args.zenoh_config)
    except zenoh.ZError as err:
        raise _unreachable(args, err) from None


def _cmd_dashboard(args: argparse.Namespace) -> int:
    import zenoh

    from demewalk.master.dashboard.server import dashboard_main

    try:
        return dashboard_main(args.connect, args.run, args.port, args.host, config_file=args.zenoh_config)
    except zenoh.ZError as err:
        raise _unreachable(args, err) from None


# -- the parser ------------------------------------------------------------------------------------
def _add_run_commands(sub: Subparsers) -> None:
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
    p.add_argument("--seed-from", action="append", default=[], metavar="FILE|walker",
                   help="start a new run from an exported controller (demewalk export) or the shipped walker, "
                        "in its deme (repeatable)")
    _spot_args(p)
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
    _spot_args(p)
    config_args(p)
    zenoh_config_arg(p)
    p.set_defaults(func=_cmd_master)


def _add_router_and_clients(sub: Subparsers) -> None:
    """`demewalk router`, and the commands that ask a running master: status, dashboard, best."""
    p = sub.add_parser("router", help="a Zenoh router, for sites without zenohd")
    endpoints_arg(p, "--listen", "endpoint to listen on (default tcp/0.0.0.0:7447; repeatable)")
    zenoh_config_arg(p)
    p.set_defaults(func=_cmd_router)

    p = sub.add_parser("status", help="ask a running master for its run's status")
    _client_args(p)
    p.add_argument("--json", action="store_true", help="print the status as JSON")
    p.add_argument("--watch", type=positive_float, nargs="?", const=2.0, default=None, metavar="S",
                   help="repeat every S seconds (default 2) until Ctrl-C")
    zenoh_config_arg(p)
    p.set_defaults(func=_cmd_status)

    p = sub.add_parser("dashboard", help="a local web page that follows live runs over Zenoh")
    _client_args(p)
    p.add_argument("--port", type=positive_int, default=8080, help="TCP port of the page (default 8080)")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1: this machine only)")
    zenoh_config_arg(p)
    p.set_defaults(func=_cmd_dashboard)

    p = sub.add_parser("best", help="fetch a deme's best genome from a running master")
    _client_args(p)
    p.add_argument("--deme", type=int, required=True)
    p.add_argument("--out", required=True, metavar="FILE", help=".npy, or raw float32 for any other name")
    zenoh_config_arg(p)
    p.set_defaults(func=_cmd_best)


def build_parser() -> argparse.ArgumentParser:
    """The `demewalk` parser with every package's commands."""
    parser = OneLineParser(
        prog="demewalk",
        description="Evolve neural walking controllers for a pneumatic biped over a ladder of demes.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("config", help="print the effective config as JSON")
    config_args(p)
    p.set_defaults(func=_cmd_config)
    worker_cli.add_bench(sub, {"master": _bench_master, "cluster": _bench_cluster, "scale": _bench_scale},
                         _bench_cluster_args)
    _add_run_commands(sub)
    campaign_cli.register(sub, _spot_args)
    worker_cli.add_worker(sub)
    _add_router_and_clients(sub)
    worker_cli.add_balance(sub)
    genome_cli.register(sub)
    viz_cli.register(sub)
    archive_cli.register(sub)
    return parser


@contextlib.contextmanager
def signals_as_ctrl_c(signals: Sequence[signal.Signals]) -> Iterator[list[int]]:
    """While active, each of `signals` does what Ctrl-C would do at that moment; yields the list of
    the signals received, in order.

    Inside a run's loop a Ctrl-C asks the engine to stop between results (master/engine.py
    stop_on_sigint): the results committed so far stay, the generation's life cycle is not
    committed, and leaving the loop's blocks stops the local workers. Anywhere else (and for a
    second signal) it raises KeyboardInterrupt, which unwinds through the same blocks; the store
    commits whole transactions or nothing, so that too leaves the run resumable. Without a handler
    these signals end the process at once, skipping every `finally`: the local workers' supervisor
    would live on. A signal that the parent set to be ignored (nohup) stays ignored.
    """
    received: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield received  # handlers can only be installed from the main thread
        return

    def as_ctrl_c(signum: int, frame: FrameType | None) -> None:
        received.append(signum)
        on_ctrl_c = signal.getsignal(signal.SIGINT)
        if callable(on_ctrl_c):
            on_ctrl_c(signal.SIGINT, frame)
        else:
            raise KeyboardInterrupt  # Ctrl-C ignored (a background job's SIGINT) must not make these ignored

    previous = {sig: signal.getsignal(sig) for sig in signals}
    for sig, old in previous.items():
        if old != signal.SIG_IGN:
            signal.signal(sig, as_ctrl_c)
    try:
        yield received
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one `demewalk` command; its exit code (2 for bad input, 130 when interrupted, 128 + the
    signal's number when `run` or `master` was stopped by SIGTERM or SIGHUP)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    with signals_as_ctrl_c(_STOP_SIGNALS if args.command in _STOPPABLE else ()) as received:
        try:
            try:
                code = run_command(args)
            except KeyboardInterrupt:
                code = INTERRUPTED
                if received:
                    print(f"demewalk: stopped by {signal.Signals(received[0]).name}; the committed results are "
                          "kept (run the same command to resume)", file=sys.stderr)
                else:
                    print("demewalk: interrupted", file=sys.stderr)
        except OSError as err:
            if args.command not in _STOPPABLE or err.errno not in _LOST_OUTPUT:
                raise
            # The terminal closed (EIO) or the reader of a pipe left (EPIPE): there is no one to tell,
            # and the store commits whole transactions, so the run is as resumable as after Ctrl-C.
            _silence_output()
            return 128 + (received[0] if received else signal.SIGPIPE)
    return 128 + received[0] if received and code == INTERRUPTED else code


#: errno values of a write to an output that is gone: a hung-up terminal, a pipe with no reader.
_LOST_OUTPUT: Final = frozenset({errno.EIO, errno.EPIPE})


def _silence_output() -> None:
    """Point stdout and stderr at the null device, so that flushing them at exit cannot fail again."""
    null = os.open(os.devnull, os.O_WRONLY)
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):
            os.dup2(null, stream.fileno())
    os.close(null)


if __name__ == "__main__":
    sys.exit(main())
