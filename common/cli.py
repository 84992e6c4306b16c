"""The `demewalk` command: one entry point, a subcommand per job.

Each subcommand's work lives in the module that owns it; this file only parses arguments and
turns expected failures (bad config, missing files) into one clear line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from typing import NoReturn

from common.argtypes import nonnegative_int, positive_float, positive_int
from common.config import ConfigError, RunConfig, load_config
from common.genome import GenomeError
from master import archive_cli, viz_cli
from master.archive import ArchiveError
from master.dispatch import JobFailedError
from master.store import StoreError

Handler = Callable[[argparse.Namespace], int]


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line on stderr and exit code 2, like every bad input.

    Subcommand parsers inherit the class (argparse makes them with the parent's type).
    """

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="run config (JSON); defaults if omitted")
    p.add_argument(
        "--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
        help="override one config field, e.g. --set world.physics_hz=1000 (repeatable)",
    )


def _client_args(p: argparse.ArgumentParser) -> None:
    """Where a status client finds the master, and which run it asks about."""
    p.add_argument("--connect", action="append", default=[], metavar="EP",
                   help="Zenoh endpoint of a router or master (default tcp/127.0.0.1:7447)")
    p.add_argument("--run", metavar="ID", help="run name (default: the only run on the network)")


def _evaluations_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--evaluations", type=nonnegative_int, metavar="N",
                   help="also stop at the first generation boundary with N evaluations done in total "
                        "(an evaluation budget)")


def _zenoh_config_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="Zenoh config file (json5), e.g. deploy/zenoh/client-tls.json5 for TLS and a password")


def config_from_args(args: argparse.Namespace) -> RunConfig:
    """The RunConfig named by --config and --set."""
    return load_config(getattr(args, "config", None), getattr(args, "overrides", None))


def _cmd_config(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    print(json.dumps(cfg.model_dump(mode="json"), indent=2, sort_keys=True))
    print(f"# digest {cfg.digest()}", file=sys.stderr)
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from worker import benchmarks

    cfg = config_from_args(args)
    if args.what == "cluster":
        from master.bench_cluster import bench_cluster

        benchmarks.print_report(bench_cluster(cfg, args.workers, n_jobs=args.jobs, deme=args.deme), args.json)
        return 0
    if args.what == "master":
        from common.genome import GenomeLayout
        from master.engine import measure_lifecycle_ms

        layout = GenomeLayout.from_config(cfg.trajectory, cfg.network)
        benchmarks.print_report(measure_lifecycle_ms(layout), args.json)
        return 0
    return benchmarks.main(args.what, cfg, args.seconds, args.json)


def _genome_arg(args: argparse.Namespace) -> tuple[RunConfig, object | None, bytes | None]:
    """The config, and the genome named by --genome: an exported controller (which carries its own
    config), a raw float32 file (its bytes), or 'zero' (None for both)."""
    cfg = config_from_args(args)
    if args.genome == "zero":
        return cfg, None, None
    if args.genome.endswith(".json"):
        from common.config import apply_overrides
        from common.genome import GenomeLayout
        from master.export import load_controller

        # An exported controller carries its own config: the walk is evaluated as it was evolved,
        # with --set changing fields of that config (never silently ignored).
        file_cfg, controller = load_controller(args.genome)
        if getattr(args, "config", None):
            raise ConfigError(f"{args.genome!r} carries its own config; change fields of it with --set, "
                              "not --config")
        overrides = getattr(args, "overrides", None) or []
        cfg = apply_overrides(file_cfg, overrides)
        if GenomeLayout.from_config(cfg.trajectory, cfg.network).sizes != \
                GenomeLayout.from_config(file_cfg.trajectory, file_cfg.network).sizes:
            raise ConfigError(f"the --set overrides change the genome layout of {args.genome!r}; its weights "
                              "would not fit")
        if overrides:
            print(f"config: {args.genome}'s own ({file_cfg.digest()[:12]}) with {' '.join(overrides)} "
                  f"-> {cfg.digest()[:12]}", file=sys.stderr)
        return cfg, controller, None
    return cfg, None, _read_file(args.genome)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from common.messages import EvalJob
    from common.seeding import trial_seeds
    from worker.trial import TrialRunner

    cfg, controller, raw = _genome_arg(args)
    with TrialRunner(cfg) as runner:
        if controller is not None:
            genome = controller
        elif raw is None:
            genome = runner.layout.zeros()
        else:
            genome = runner.layout.from_bytes(raw)
        if not 0 <= args.deme < len(runner.tests):
            raise ConfigError(f"deme {args.deme} outside the ladder 0..{len(runner.tests) - 1}")
        seeds = tuple(args.seed) if args.seed else trial_seeds(
            cfg.seed, 0, args.deme, 0, common_random_numbers=True, n=cfg.trial.n_trials
        )
        job = EvalJob(run_id="cli", job_id="cli", generation=0, deme=args.deme,
                      genome=runner.layout.to_bytes(genome), trial_seeds=seeds,
                      config_digest=cfg.digest())
        result = runner.evaluate(job, worker="cli")
    test = runner.tests[args.deme]
    print(f"deme {args.deme}: test {test.end_s:.1f} s, networks inhibited after {test.control_end_s:.1f} s "
          f"({test.after})")
    names = list(result.trials[0].terms)
    header = " ".join(f"{n:>8}" for n in names)
    print(f"{'seed':>20} {'survived':>8} {'fell':>5} {header} {'total':>9}")
    for tr in result.trials:
        print(f"{tr.seed:>20} {tr.time_survived_s:>8.2f} {tr.fell!s:>5} "
              + " ".join(f"{tr.terms[n]:>8.3f}" for n in names) + f" {tr.total:>9.3f}")
    print(f"score (mean of {len(result.trials)} totals): {result.score:.4f}   "
          f"wall {result.wall_time_s:.2f} s")
    if args.json:
        print(json.dumps(result.model_dump(mode="json")))
    return 0


def _deme_list(text: str) -> list[int]:
    """'0-7' or '0,3,5' (or a mix) as a list of deme indices."""
    out: list[int] = []
    try:
        for part in text.split(","):
            lo, _, hi = part.strip().partition("-")
            out += list(range(int(lo), int(hi) + 1)) if hi else [int(lo)]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a deme list like 0-7 or 0,3,5") from None
    return out


def _cmd_ladder_check(args: argparse.Namespace) -> int:
    from master.ladder_check import DemeCheck, check_ladder

    cfg, controller, raw = _genome_arg(args)
    genome = controller
    if raw is not None:
        from common.genome import GenomeLayout

        genome = GenomeLayout.from_config(cfg.trajectory, cfg.network).from_bytes(raw)
    print(f"genome {args.genome}, {args.conditions} held-out conditions (seed {args.seed}), config "
          f"{cfg.digest()[:12]}; reach = chance that the mean of {cfg.trial.n_trials} trials meets the threshold")
    print(f"{'deme':>4} {'test s':>6} {'whole':>6} {'mean s':>6} {'errors':>7} {'total':>7} {'thresh':>7} {'reach':>6}")

    def show(r: DemeCheck) -> None:
        thr = "-" if r.threshold is None else f"{r.threshold:.2f}"
        print(f"{r.deme:>4} {r.test_length_s:>6.1f} {r.survived_whole:>6.0%} {r.mean_time_s:>6.2f} "
              f"{r.error_share:>7.1%} {r.mean_total:>7.2f} {thr:>7} {r.p_reach:>6.0%}", flush=True)

    try:
        rows = check_ladder(cfg, genome, args.demes, args.conditions, args.seed, on_deme=show)  # type: ignore[arg-type]
    except ValueError as err:
        raise ConfigError(str(err)) from None
    if args.json:
        import dataclasses

        print(json.dumps([dataclasses.asdict(r) for r in rows]))
    return 0


def _cmd_balance(args: argparse.Namespace) -> int:
    import os
    from pathlib import Path

    import numpy as np

    from common.config.controller import BALANCER_FILE
    from worker import balancer
    from worker.controller import load_balancer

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


def _cmd_run(args: argparse.Namespace) -> int:
    import os
    from pathlib import Path

    from master.dashboard.server import DashboardError
    from master.run_cmd import DEMO_GENERATIONS, run_local, write_demo_pictures

    cfg = config_from_args(args) if (args.config or args.overrides) else None
    generations = args.generations if args.generations is not None else (DEMO_GENERATIONS if args.demo else 50)
    db = Path(args.db or ("runs/demo.db" if args.demo else "runs/demewalk.db"))
    name = args.run or "main"
    if args.from_archive:
        from master.archive import restore_for_run

        name, restored = restore_for_run(args.from_archive, db, args.run)
        print(f"run {name!r} restored from {args.from_archive} into {db}" if restored else
              f"run {name!r} is already in {db}: resuming it, --from-archive is not used")
    try:
        outcome = run_local(db, cfg, name=name, generations=generations, processes=args.processes,
                            single_process=args.single_process, lease_s=args.lease,
                            allow_change=args.allow_config_change, seed_from=[Path(p) for p in args.seed_from],
                            evaluations=args.evaluations, dashboard_port=args.dashboard)
    except DashboardError as err:
        print(f"demewalk run: {err}", file=sys.stderr)
        return 2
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
    return 130 if outcome.stopped else 0


def _cmd_master(args: argparse.Namespace) -> int:
    from pathlib import Path

    from master.run_cmd import run_master

    cfg = config_from_args(args) if (args.config or args.overrides) else None
    outcome = run_master(Path(args.db), cfg, name=args.run, generations=args.generations, listen=args.listen,
                         connect=args.connect, lease_s=args.lease, allow_change=args.allow_config_change,
                         zenoh_config=args.zenoh_config, evaluations=args.evaluations)
    print(f"run {outcome.run_name!r} at generation {outcome.generation} in {outcome.db}")
    return 130 if outcome.stopped else 0


def _cmd_worker(args: argparse.Namespace) -> int:
    import os

    from common.zconf import make_config
    from worker.service import run_worker

    make_config("client", connect=args.connect)  # a bad endpoint is one line here, not one per process
    return run_worker(args.connect, args.processes or os.cpu_count() or 1, config_file=args.zenoh_config)


def _cmd_router(args: argparse.Namespace) -> int:
    from master.router import run_router

    return int(run_router(args.listen, config_file=args.zenoh_config) or 0)


def _unreachable(args: argparse.Namespace, err: Exception) -> int:
    where = ", ".join(args.connect) or "tcp/127.0.0.1:7447"
    print(f"demewalk {args.command}: cannot reach {where} ({str(err).split(' at ')[0]}); is a master or router "
          "running there? (`demewalk run` prints its own endpoint)", file=sys.stderr)
    return 2


def _cmd_status(args: argparse.Namespace) -> int:
    import zenoh

    from master.status_client import status_main

    try:
        return status_main(args.connect, args.run, args.json, args.watch or 0.0, config_file=args.zenoh_config)
    except zenoh.ZError as err:
        return _unreachable(args, err)


def _cmd_best(args: argparse.Namespace) -> int:
    import zenoh

    from master.status_client import best_main

    try:
        return best_main(args.connect, args.deme, args.out, args.run, config_file=args.zenoh_config)
    except zenoh.ZError as err:
        return _unreachable(args, err)


def _cmd_dashboard(args: argparse.Namespace) -> int:
    import zenoh

    from master.dashboard.server import DashboardError, dashboard_main

    try:
        return dashboard_main(args.connect, args.run, args.port, args.host, config_file=args.zenoh_config)
    except DashboardError as err:
        print(f"demewalk dashboard: {err}", file=sys.stderr)
        return 2
    except zenoh.ZError as err:
        return _unreachable(args, err)


def _read_file(path: str) -> bytes:
    from pathlib import Path

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"file {path!r} does not exist")
    return p.read_bytes()


def build_parser() -> argparse.ArgumentParser:
    from master.run_cmd import DEFAULT_LEASE_S

    parser = OneLineParser(
        prog="demewalk",
        description="Evolve neural walking controllers for a pneumatic biped over a ladder of demes.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("config", help="print the effective config as JSON")
    _config_args(p)
    p.set_defaults(func=_cmd_config)

    p = sub.add_parser("bench", help="benchmarks that print their figures")
    p.add_argument("what", choices=["sim", "eval", "master", "cluster"], help="which benchmark")
    p.add_argument("--workers", type=positive_int, default=2, help="cluster: worker processes")
    p.add_argument("--jobs", type=positive_int, default=200, help="cluster: evaluations to time on each side")
    p.add_argument("--deme", type=nonnegative_int, default=8, help="cluster: the deme whose test the jobs run")
    p.add_argument("--json", action="store_true", help="end with one JSON line")
    p.add_argument("--seconds", type=positive_float, default=20.0,
                   help="simulated seconds to time (default 20; shorter runs vary more)")
    _config_args(p)
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser("run", help="start or resume a run and evolve it on this machine")
    p.add_argument("--db", metavar="PATH", help="SQLite file (default runs/demewalk.db; runs/demo.db with --demo)")
    p.add_argument("--run", metavar="NAME", help="run name inside the file (default main, or the archived name)")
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
                   help="resume an existing run with a different config (recorded)")
    p.add_argument("--lease", type=positive_float, default=DEFAULT_LEASE_S, metavar="S",
                   help=f"seconds before a silent worker's job is re-issued (default {DEFAULT_LEASE_S:g})")
    p.add_argument("--seed-from", action="append", default=[], metavar="FILE",
                   help="start a new run from an exported controller (demewalk export), in its deme (repeatable)")
    _config_args(p)
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("master", help="run (or resume) the evolution, dispatching jobs over Zenoh")
    p.add_argument("--db", required=True, metavar="PATH", help="SQLite file of the run")
    p.add_argument("--run", default="main", metavar="NAME", help="run name inside the file (default main)")
    p.add_argument("--generations", type=nonnegative_int, default=5000, help="run until this many generations in total")
    _evaluations_arg(p)
    p.add_argument("--listen", action="append", default=[], metavar="EP",
                   help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    p.add_argument("--connect", action="append", default=[], metavar="EP",
                   help="Zenoh router to connect to, e.g. tcp/router:7447 (repeatable)")
    p.add_argument("--lease", type=positive_float, default=DEFAULT_LEASE_S, metavar="S",
                   help=f"seconds before a silent worker's job is re-issued (default {DEFAULT_LEASE_S:g})")
    p.add_argument("--allow-config-change", action="store_true",
                   help="resume an existing run with a different config (recorded)")
    _config_args(p)
    _zenoh_config_arg(p)
    p.set_defaults(func=_cmd_master)

    p = sub.add_parser("worker", help="evaluate jobs for any run on the network")
    p.add_argument("--connect", action="append", default=[], metavar="EP",
                   help="Zenoh endpoint of a router or master, e.g. tcp/router:7447 (repeatable)")
    p.add_argument("--processes", type=nonnegative_int, default=0, help="evaluating processes (0: one per core)")
    _zenoh_config_arg(p)
    p.set_defaults(func=_cmd_worker)

    p = sub.add_parser("router", help="a Zenoh router, for sites without zenohd")
    p.add_argument("--listen", action="append", default=[], metavar="EP",
                   help="endpoint to listen on (default tcp/0.0.0.0:7447; repeatable)")
    _zenoh_config_arg(p)
    p.set_defaults(func=_cmd_router)

    p = sub.add_parser("status", help="ask a running master for its run's status")
    _client_args(p)
    p.add_argument("--json", action="store_true", help="print the status as JSON")
    p.add_argument("--watch", type=positive_float, nargs="?", const=2.0, default=None, metavar="S",
                   help="repeat every S seconds (default 2) until Ctrl-C")
    _zenoh_config_arg(p)
    p.set_defaults(func=_cmd_status)

    p = sub.add_parser("dashboard", help="a local web page that follows live runs over Zenoh")
    _client_args(p)
    p.add_argument("--port", type=positive_int, default=8080, help="TCP port of the page (default 8080)")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1: this machine only)")
    _zenoh_config_arg(p)
    p.set_defaults(func=_cmd_dashboard)

    p = sub.add_parser("best", help="fetch a deme's best genome from a running master")
    _client_args(p)
    p.add_argument("--deme", type=int, required=True)
    p.add_argument("--out", required=True, metavar="FILE", help=".npy, or raw float32 for any other name")
    _zenoh_config_arg(p)
    p.set_defaults(func=_cmd_best)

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
    _config_args(e)
    e.set_defaults(func=_cmd_balance)
    c = bsub.add_parser("check", help="survival rate of the balancer and of the fixed pose under pushes")
    c.add_argument("--trials", type=positive_int, default=20)
    c.add_argument("--duration", type=positive_float, default=10.0, help="seconds of standing per trial")
    c.add_argument("--seed", type=int, default=12345)
    c.add_argument("--processes", type=nonnegative_int, default=0, help="0: one per core")
    c.add_argument("--file", help="network file (default: the config's balancer, i.e. the shipped one)")
    c.add_argument("--json", action="store_true", help="end with one JSON line")
    _config_args(c)
    c.set_defaults(func=_cmd_balance)

    p = sub.add_parser("evaluate", help="evaluate one genome on one deme's test and print the trials")
    p.add_argument("--genome", required=True,
                   help="exported controller (.json from `demewalk export`), raw float32 genome, or 'zero'")
    p.add_argument("--deme", type=int, required=True)
    p.add_argument("--seed", type=int, action="append", help="trial seed (repeatable); default: derived")
    p.add_argument("--json", action="store_true", help="end with the result as one JSON line")
    _config_args(p)
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("ladder-check", help="how a genome's trial scores sit against each deme's threshold")
    p.add_argument("--genome", default="zero",
                   help="exported controller (.json), raw float32 genome, or 'zero' (default: the suggested walk)")
    p.add_argument("--demes", type=_deme_list, metavar="LIST", help="deme tests to check, e.g. 0-7 (default all)")
    p.add_argument("--conditions", type=positive_int, default=60, metavar="N",
                   help="held-out trial conditions (default 60)")
    p.add_argument("--seed", type=int, default=0, help="seed of the held-out conditions (default 0)")
    p.add_argument("--json", action="store_true", help="end with the table as one JSON line")
    _config_args(p)
    p.set_defaults(func=_cmd_ladder_check)
    viz_cli.register(sub)
    archive_cli.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except ConfigError as err:
        print(f"demewalk: {err}", file=sys.stderr)
        return 2
    except (StoreError, GenomeError, ArchiveError) as err:
        print(f"demewalk: {err}", file=sys.stderr)
        return 2
    except JobFailedError as err:
        print(f"demewalk: {err}; the run stopped, its committed results are kept (fix the cause and run the "
              "same command to resume)", file=sys.stderr)
        return 2
    except FileNotFoundError as err:
        print(f"demewalk: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("demewalk: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
