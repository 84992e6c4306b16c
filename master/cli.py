"""The `demewalk` command: one entry point, a subcommand per job.

build_parser() mounts every package's commands in the order the help lists them: config and the
master's benchmarks are here; run and master are in master/run_cli.py, campaign in
master/campaign_cli.py, router, status, dashboard and best in master/client_cli.py; bench, worker
and balance are the worker's (worker/cli.py); evaluate and ladder-check evaluate one genome
(master/genome_cli.py); the commands that show a run are in master/viz_cli.py, the run archives in
master/archive_cli.py. Each subcommand's work lives in the module that owns it; the handlers only
parse arguments. main() runs each through the one guard of the command line
(master/cli_support.py run_command): an expected failure (a CliError: bad config, a foreign or
missing file, no such run) is one clear line on stderr and exit code 2. In `run`, `master` and
`campaign`, SIGTERM and SIGHUP (`kill`, systemd, `docker stop`, a batch scheduler, a closed
terminal) stop the run as Ctrl-C does; the exit code is then 128 + the signal's number (143 for
SIGTERM), as for a process the signal had ended.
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
from typing import Any, Final

from demewalk.common.argtypes import nonnegative_int, positive_int
from demewalk.common.cli_args import OneLineParser, config_args, config_from_args
from demewalk.common.config import ConfigError, RunConfig
from demewalk.master import archive_cli, campaign_cli, client_cli, genome_cli, robustness, run_cli, viz_cli
from demewalk.master.cli_support import run_command
from demewalk.master.run_cli import INTERRUPTED
from demewalk.worker import cli as worker_cli

#: The commands that evolve a run, and the signals that stop them as Ctrl-C does.
_STOPPABLE: Final = frozenset({"run", "master", "campaign"})
_STOP_SIGNALS: Final = tuple(getattr(signal, n) for n in ("SIGTERM", "SIGHUP") if hasattr(signal, n))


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


# -- the parser ------------------------------------------------------------------------------------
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
    run_cli.register(sub)
    campaign_cli.register(sub, run_cli.spot_args)
    worker_cli.add_worker(sub)
    client_cli.register(sub)
    worker_cli.add_balance(sub)
    genome_cli.register(sub)
    viz_cli.register(sub)
    archive_cli.register(sub)
    robustness.register(sub)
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
