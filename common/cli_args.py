"""Arguments every side's command line shares: the one-line-error parser, the config, Zenoh's settings.

The commands themselves live with the package that owns them (master/cli.py mounts them all,
worker/cli.py adds the worker's); the argument types (counts, durations) are in common/argtypes.py.
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING, NoReturn

from demewalk.common.config import RunConfig, load_config

if TYPE_CHECKING:
    from typing import TypeAlias

    #: What add_subparsers() returns: the commands of a parser, to which each package adds its own.
    Subparsers: TypeAlias = argparse._SubParsersAction[argparse.ArgumentParser]


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line on stderr and exit code 2, like every bad input.

    Subcommand parsers inherit the class (argparse makes them with the parent's type).
    """

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def config_args(p: argparse.ArgumentParser) -> None:
    """--config FILE and repeatable --set KEY=VALUE: the run config a command works with."""
    p.add_argument("--config", metavar="FILE", help="run config (JSON); defaults if omitted")
    p.add_argument(
        "--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
        help="override one config field, e.g. --set world.physics_hz=1000 (repeatable)",
    )


def config_from_args(args: argparse.Namespace) -> RunConfig:
    """The RunConfig named by --config and --set, with its robot file checked (the commands load it)."""
    cfg = load_config(getattr(args, "config", None), getattr(args, "overrides", None))
    cfg.world.robot_file()
    return cfg


def endpoints_arg(p: argparse.ArgumentParser, flag: str, help: str) -> None:
    """A repeatable Zenoh endpoint option (--connect or --listen), collected into a list."""
    p.add_argument(flag, action="append", default=[], metavar="EP", help=help)


def zenoh_config_arg(p: argparse.ArgumentParser) -> None:
    """--zenoh-config FILE: a Zenoh config file under the command's own settings."""
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="Zenoh config file (json5), e.g. deploy/zenoh/client-tls.json5 for TLS and a password")
