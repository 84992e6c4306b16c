"""The commands that ask a running master, and the router they reach it through: router, status, dashboard, best.

`register(subparsers)` adds them to the `demewalk` parser (master/cli.py). A client that reaches
no master is an Unreachable error: one line that says where it looked and why it found none.
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from demewalk.common.argtypes import positive_float, positive_int
from demewalk.common.cli_args import endpoints_arg, zenoh_config_arg
from demewalk.common.errors import CliError

if TYPE_CHECKING:
    from demewalk.common.cli_args import Subparsers


def _client_args(p: argparse.ArgumentParser) -> None:
    """Where a status client finds the master, and which run it asks about."""
    endpoints_arg(p, "--connect", "Zenoh endpoint of a router or master (default tcp/127.0.0.1:7447)")
    p.add_argument("--run", metavar="ID", help="run name (default: the only run on the network)")


def _cmd_router(args: argparse.Namespace) -> int:
    from demewalk.master.router import run_router

    return int(run_router(args.listen, config_file=args.zenoh_config) or 0)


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


def register(sub: Subparsers) -> None:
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
