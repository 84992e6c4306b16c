"""The commands that evaluate one genome on deme tests: `demewalk evaluate` and `demewalk ladder-check`.

`register(subparsers)` adds them to the `demewalk` parser (master/cli.py). --genome names an
exported controller (`demewalk export`, read by master/export.py: it carries its own config), a
raw float32 genome file, 'walker' (the shipped walker, common/data/walker.json), 'walker-robust'
(common/data/walker-robust.json, issue 28: a one-line error until it is shipped) or 'zero' (the
suggested walk alone). A deme outside the ladder, a file that does not exist or does not fit the
config is a ConfigError or FileNotFoundError, which the `demewalk` entry point prints as one line
with exit code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import TYPE_CHECKING

from demewalk.common.argtypes import positive_int
from demewalk.common.cli_args import config_args, config_from_args
from demewalk.common.config import ConfigError, RunConfig
from demewalk.worker import simulate

if TYPE_CHECKING:
    from demewalk.common.cli_args import Subparsers


def _genome_arg(args: argparse.Namespace) -> tuple[RunConfig, object | None, bytes | None]:
    """The config, and the genome named by --genome: an exported controller (which carries its own
    config), a raw float32 file (its bytes), or 'zero' (None for both)."""
    cfg = config_from_args(args)
    if args.genome == "zero":
        return cfg, None, None
    from demewalk.common.resources import CONTROLLER_NAMES
    from demewalk.master.export import controller_path, load_controller

    if args.genome in CONTROLLER_NAMES or args.genome.endswith(".json"):
        # An exported controller carries its own config: the walk is evaluated as it was evolved,
        # with --set changing fields of that config (never silently ignored).
        file_cfg, controller = load_controller(controller_path(args.genome))
        if getattr(args, "config", None):
            raise ConfigError(f"{args.genome!r} carries its own config; change fields of it with --set, "
                              "not --config")
        cfg = controller_config(args.genome, file_cfg, getattr(args, "overrides", None) or [])
        return cfg, controller, None
    return cfg, None, _read_file(args.genome)


def controller_config(name: str, file_cfg: RunConfig, overrides: list[str]) -> RunConfig:
    """An exported controller's own config with --set overrides laid on it (a trial field, say), saying
    so on stderr; ConfigError if they change the genome layout, which its weights would not fit."""
    from demewalk.common.config import apply_overrides
    from demewalk.common.genome import GenomeLayout

    if not overrides:
        return file_cfg
    cfg = apply_overrides(file_cfg, overrides)
    if GenomeLayout.from_config(cfg.trajectory, cfg.network).sizes != \
            GenomeLayout.from_config(file_cfg.trajectory, file_cfg.network).sizes:
        raise ConfigError(f"the --set overrides change the genome layout of {name!r}; its weights would not fit")
    print(f"config: {name}'s own ({file_cfg.digest()[:12]}) with {' '.join(overrides)} -> {cfg.digest()[:12]}",
          file=sys.stderr)
    return cfg


def _read_file(path: str) -> bytes:
    from pathlib import Path

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"file {path!r} does not exist")
    return p.read_bytes()


def _cmd_evaluate(args: argparse.Namespace) -> int:
    import time

    from demewalk.common.messages import EvalResult, mean_score
    from demewalk.common.seeding import trial_seeds
    cfg, controller, raw = _genome_arg(args)
    with simulate.trial_runner(cfg) as runner:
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
        # The trials of runner.evaluate(), each with its stance feet's slip measured (the same results).
        t0 = time.perf_counter()
        genome = runner.layout.check(genome)
        measured = [simulate.measure_trial(runner, genome, runner.tests[args.deme], s) for s in seeds]
        trials = tuple(tr for tr, _ in measured)
        result = EvalResult(run_id="cli", job_id="cli", score=mean_score(trials), trials=trials, worker="cli",
                            wall_time_s=time.perf_counter() - t0)
    test = runner.tests[args.deme]
    print(f"deme {args.deme}: test {test.end_s:.1f} s, networks inhibited after {test.control_end_s:.1f} s "
          f"({test.after})")
    names = list(result.trials[0].terms)
    header = " ".join(f"{n:>8}" for n in names)
    print(f"{'seed':>20} {'survived':>8} {'fell':>5} {header} {'total':>9} {'slip m':>7} {'max/st':>7}")
    for tr, (_, slip) in zip(result.trials, measured, strict=True):
        print(f"{tr.seed:>20} {tr.time_survived_s:>8.2f} {tr.fell!s:>5} "
              + " ".join(f"{tr.terms[n]:>8.3f}" for n in names) + f" {tr.total:>9.3f}"
              + f" {slip.total_m:>7.3f} {slip.max_stance_m:>7.3f}")
    print(f"score (mean of {len(result.trials)} totals): {result.score:.4f}   "
          f"wall {result.wall_time_s:.2f} s")
    print("slip m: how far the stance feet slid over the walk, both feet; max/st: the most in one stance "
          "phase (worker/foot_slip.py)")
    if args.json:
        # The result as it travels, and beside it (not in it: TrialResult is the wire's and the
        # store's form) each trial's slip.
        out = result.model_dump(mode="json")
        out["foot_slip"] = [slip.summary() for _, slip in measured]
        print(json.dumps(out))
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
    from demewalk.master.ladder_check import DemeCheck, check_ladder

    cfg, controller, raw = _genome_arg(args)
    genome = controller
    if raw is not None:
        from demewalk.common.genome import GenomeLayout

        genome = GenomeLayout.from_config(cfg.trajectory, cfg.network).from_bytes(raw)
    print(f"genome {args.genome}, {args.conditions} held-out conditions (seed {args.seed}), config "
          f"{cfg.digest()[:12]}; reach = chance that the mean of {cfg.trial.n_trials} trials meets the threshold")
    print("slip/st = mean slip of a stance foot per stance phase, max/st = the most in one, m (worker/foot_slip.py)")
    print(f"{'deme':>4} {'test s':>6} {'whole':>6} {'mean s':>6} {'errors':>7} {'total':>7} {'thresh':>7} {'reach':>6} "
          f"{'slip/st':>7} {'max/st':>7}")

    def show(r: DemeCheck) -> None:
        thr = "-" if r.threshold is None else f"{r.threshold:.2f}"
        print(f"{r.deme:>4} {r.test_length_s:>6.1f} {r.survived_whole:>6.0%} {r.mean_time_s:>6.2f} "
              f"{r.error_share:>7.1%} {r.mean_total:>7.2f} {thr:>7} {r.p_reach:>6.0%} "
              f"{r.stance_slip_m or 0.0:>7.4f} {r.stance_slip_max_m or 0.0:>7.4f}", flush=True)

    try:
        rows = check_ladder(cfg, genome, args.demes, args.conditions, args.seed, on_deme=show)  # type: ignore[arg-type]
    except ValueError as err:
        raise ConfigError(str(err)) from None
    if args.json:
        import dataclasses

        print(json.dumps([dataclasses.asdict(r) for r in rows]))
    return 0


def register(sub: Subparsers) -> None:
    """Add `demewalk evaluate` and `demewalk ladder-check`."""
    p = sub.add_parser("evaluate", help="evaluate one genome on one deme's test and print the trials")
    p.add_argument("--genome", required=True,
                   help="exported controller (.json from `demewalk export`), raw float32 genome, 'walker' (the shipped "
                        "walker), 'walker-robust' or 'zero'")
    p.add_argument("--deme", type=int, required=True)
    p.add_argument("--seed", type=int, action="append", help="trial seed (repeatable); default: derived")
    p.add_argument("--json", action="store_true", help="end with the result as one JSON line")
    config_args(p)
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("ladder-check", help="how a genome's trial scores sit against each deme's threshold")
    p.add_argument("--genome", default="zero",
                   help="exported controller (.json), raw float32 genome, 'walker' (the shipped walker), "
                        "'walker-robust' or 'zero' (default: the suggested walk)")
    p.add_argument("--demes", type=_deme_list, metavar="LIST", help="deme tests to check, e.g. 0-7 (default all)")
    p.add_argument("--conditions", type=positive_int, default=60, metavar="N",
                   help="held-out trial conditions (default 60)")
    p.add_argument("--seed", type=int, default=0, help="seed of the held-out conditions (default 0)")
    p.add_argument("--json", action="store_true", help="end with the table as one JSON line")
    config_args(p)
    p.set_defaults(func=_cmd_ladder_check)
