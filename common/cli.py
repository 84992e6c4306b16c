"""The `demewalk` command: one entry point, a subcommand per job.

Each subcommand's work lives in the module that owns it; this file only parses arguments and
turns expected failures (bad config, missing files) into one clear line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence

from common.config import ConfigError, RunConfig, load_config

Handler = Callable[[argparse.Namespace], int]


def _config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="run config (JSON); defaults if omitted")
    p.add_argument(
        "--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
        help="override one config field, e.g. --set world.physics_hz=1000 (repeatable)",
    )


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

    return benchmarks.main(args.what, config_from_args(args), args.seconds, args.json)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="demewalk",
        description="Evolve neural walking controllers for a pneumatic biped over a ladder of demes.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("config", help="print the effective config as JSON")
    _config_args(p)
    p.set_defaults(func=_cmd_config)

    p = sub.add_parser("bench", help="benchmarks that print their figures")
    p.add_argument("what", choices=["sim"], help="which benchmark")
    p.add_argument("--json", action="store_true", help="end with one JSON line")
    p.add_argument("--seconds", type=float, default=5.0, help="simulated seconds to time")
    _config_args(p)
    p.set_defaults(func=_cmd_bench)

    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except ConfigError as err:
        print(f"demewalk: {err}", file=sys.stderr)
        return 2
    except FileNotFoundError as err:
        print(f"demewalk: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("demewalk: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
