"""The worker's commands: `demewalk worker`, `demewalk balance`, and `demewalk bench`'s simulation benchmarks.

master/cli.py mounts them on the `demewalk` parser, in the places its help lists them, and runs
them under its one-line error handling. `demewalk evaluate` (one genome on one deme's test) is in
master/genome_cli.py, not here: its --genome reads the controller files master/export.py writes,
and worker/ imports nothing of master/.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from demewalk.common.argtypes import nonnegative_int, positive_float, positive_int
from demewalk.common.cli_args import config_args, config_from_args, endpoints_arg, zenoh_config_arg
from demewalk.common.config import RunConfig

if TYPE_CHECKING:
    from demewalk.common.cli_args import Subparsers

#: A benchmark of another package: (config, parsed arguments) -> its figures, one per key.
Benchmark = Callable[[RunConfig, argparse.Namespace], dict[str, Any]]
#: The benchmarks this package runs (worker/benchmarks.py).
SIMULATION_BENCHMARKS = ("sim", "eval")


def add_bench(sub: Subparsers, more: Mapping[str, Benchmark], more_args: Callable[[argparse.ArgumentParser], None]
              ) -> None:
    """`demewalk bench`: the simulation benchmarks, then those of `more` (whose options more_args adds)."""
    def run(args: argparse.Namespace) -> int:
        from demewalk.worker import benchmarks

        cfg = config_from_args(args)
        if args.what in more:
            benchmarks.print_report(more[args.what](cfg, args), args.json)
            return 0
        return benchmarks.main(args.what, cfg, args.seconds, args.json)

    p = sub.add_parser("bench", help="benchmarks that print their figures")
    p.add_argument("what", choices=[*SIMULATION_BENCHMARKS, *more], help="which benchmark")
    more_args(p)
    p.add_argument("--json", action="store_true", help="end with one JSON line")
    p.add_argument("--seconds", type=positive_float, default=20.0,
                   help="simulated seconds to time (default 20; shorter runs vary more)")
    config_args(p)
    p.set_defaults(func=run)


def _cmd_worker(args: argparse.Namespace) -> int:
    import os

    from demewalk.common.zconf import make_config
    from demewalk.worker.service import run_worker

    # A bad endpoint or Zenoh config file is one line here, not a traceback in every process.
    make_config("client", connect=args.connect, config_file=args.zenoh_config)
    RunConfig().world.robot_file()  # this install's robot: a missing or altered file stops here, not each job
    return run_worker(args.connect, args.processes or os.cpu_count() or 1, config_file=args.zenoh_config)


def add_worker(sub: Subparsers) -> None:
    """`demewalk worker`: evaluating processes that serve any run on the network."""
    p = sub.add_parser("worker", help="evaluate jobs for any run on the network")
    endpoints_arg(p, "--connect", "Zenoh endpoint of a router or master, e.g. tcp/router:7447 (repeatable)")
    p.add_argument("--processes", type=nonnegative_int, default=0, help="evaluating processes (0: one per core)")
    zenoh_config_arg(p)
    p.set_defaults(func=_cmd_worker)


def _cmd_balance(args: argparse.Namespace) -> int:
    import os
    from pathlib import Path

    import numpy as np

    from demewalk.common.config.controller import BALANCER_FILE
    from demewalk.worker import balancer
    from demewalk.worker.controller import load_balancer

    cfg = config_from_args(args)
    procs = args.processes or os.cpu_count() or 1
    if args.action == "evolve":
        def progress(gen: int, best: float, survival: float) -> None:
            print(f"generation {gen:3d}  best fitness {best:7.4f}  best survival {survival:5.0%}", flush=True)

        out = Path(args.out or str(BALANCER_FILE))
        base_meta = {"command": "demewalk balance evolve", "start": args.start, "seed": args.seed,
                     "generations": args.generations,
                     "population": args.population, "trials": args.trials, "duration_s": args.duration,
                     "config_digest": cfg.digest()}

        def checkpoint(elite: np.ndarray, history: list[dict[str, float]]) -> None:
            balancer.write_balancer(cfg, elite, {**base_meta, "history": history, "complete": False}, out)

        weights, history = balancer.evolve_balancer(
            cfg, generations=args.generations, population=args.population, trials=args.trials,
            duration_s=args.duration, seed=args.seed, processes=procs, progress=progress, checkpoint=checkpoint,
            start=load_balancer(cfg, args.start) if args.start else None,
        )
        report = balancer.check_balancer(cfg, weights, trials=args.check_trials, duration_s=args.check_duration,
                                         seed=args.seed, processes=procs)
        balancer.write_balancer(cfg, weights, {**base_meta, "history": history, "check": report, "complete": True},
                                out)
        print(f"wrote {out}: survival {report['survival']:.0%}, "
              f"fixed pose {report['survival_fixed_pose']:.0%}")
        return 0
    weights = load_balancer(cfg, args.file)
    report = balancer.check_balancer(cfg, weights, trials=args.trials, duration_s=args.duration,
                                     seed=args.seed, processes=procs)
    for k, v in report.items():
        print(f"{k:>24}: {v}")
    if args.json:
        print(json.dumps(report, sort_keys=True))
    return 0


def add_balance(sub: Subparsers) -> None:
    """`demewalk balance evolve|check`: the pre-evolved balance network."""
    p = sub.add_parser("balance", help="evolve or check the pre-evolved balance network")
    bsub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    e = bsub.add_parser("evolve", help="evolve the balance network and write it to the shipped file")
    e.add_argument("--generations", type=positive_int, default=25)
    e.add_argument("--population", type=positive_int, default=24)
    e.add_argument("--trials", type=positive_int, default=6, help="pushed standing trials per individual")
    e.add_argument("--check-trials", type=positive_int, default=40)
    e.add_argument("--check-duration", type=positive_float, default=10.0, help="seconds of standing per check trial")
    e.add_argument("--duration", type=positive_float, default=10.0, help="seconds of standing per trial")
    e.add_argument("--seed", type=int, default=1)
    e.add_argument("--processes", type=nonnegative_int, default=0, help="0: one per core")
    e.add_argument("--out", help="network file to write (default: the shipped one)")
    e.add_argument("--start", metavar="FILE", help="start from this balance network instead of zero weights")
    config_args(e)
    e.set_defaults(func=_cmd_balance)
    c = bsub.add_parser("check", help="survival rate of the balancer and of the fixed pose under pushes")
    c.add_argument("--trials", type=positive_int, default=20)
    c.add_argument("--duration", type=positive_float, default=10.0, help="seconds of standing per trial")
    c.add_argument("--seed", type=int, default=12345)
    c.add_argument("--processes", type=nonnegative_int, default=0, help="0: one per core")
    c.add_argument("--file", help="network file (default: the config's balancer, i.e. the shipped one)")
    c.add_argument("--json", action="store_true", help="end with one JSON line")
    config_args(c)
    c.set_defaults(func=_cmd_balance)
