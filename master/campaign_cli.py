"""`demewalk campaign FILE`: the command line of master/campaign_run.py (the file: master/campaign.py).

It takes `demewalk master`'s options of the session and the dispatch (--listen, --connect,
--lease, --zenoh-config, --spot-check, ...) and --store DIR, the directory of the runs' files
(the file's `store` otherwise). Exit codes are master's: 0 when every run reached its budget,
130 (or 128 + SIGTERM/SIGHUP, master/cli.py) when stopped, 2 for a bad file or option.
"""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Final

from demewalk.common.argtypes import positive_float
from demewalk.common.cli_args import endpoints_arg, zenoh_config_arg
from demewalk.common.config import ConfigError

if TYPE_CHECKING:
    from demewalk.common.cli_args import Subparsers

#: The exit code of a stopped campaign, as of a stopped `demewalk master` (128 + SIGINT).
INTERRUPTED: Final = 128 + signal.SIGINT


def _cmd_campaign(args: argparse.Namespace) -> int:
    from demewalk.master.campaign import load_campaign
    from demewalk.master.campaign_run import serve_campaign
    from demewalk.master.run_cmd import _dispatch_options

    spec = load_campaign(args.file)
    store = args.store or spec.store
    if store is None:
        raise ConfigError(f"campaign file {args.file!r} names no `store` directory: give one there or --store DIR")
    dispatch = _dispatch_options(args.spot_check, args.on_mismatch, args.prewalks == "shared", args.trial_jobs)
    outcome = serve_campaign(spec, Path(store), listen=args.listen, connect=args.connect, lease_s=args.lease,
                             allow_change=args.allow_config_change, zenoh_config=args.zenoh_config,
                             dispatch=dispatch, out=sys.stdout)
    for r in outcome.runs:
        print(f"run {r.run_name!r} at generation {r.generation} in {r.db}")
    return INTERRUPTED if outcome.stopped else 0


def register(sub: Subparsers, dispatch_args: Callable[[argparse.ArgumentParser], None]) -> None:
    """Mount `demewalk campaign`; dispatch_args adds master's --spot-check, --on-mismatch, --prewalks
    and --trial-jobs (master/cli.py owns them)."""
    from demewalk.master.run_cmd import DEFAULT_LEASE_S

    p = sub.add_parser("campaign", help="serve every run of a campaign file (TOML) at once, to one pool of workers")
    p.add_argument("file", metavar="FILE", help="the campaign file (README: Campaigns; docs/campaign-example.toml)")
    p.add_argument("--store", metavar="DIR", help="directory of the runs' SQLite files, <DIR>/<run>.db "
                                                  "(default: the file's `store`)")
    endpoints_arg(p, "--listen", "Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    endpoints_arg(p, "--connect", "Zenoh router to connect to, e.g. tcp/router:7447 (repeatable)")
    p.add_argument("--lease", type=positive_float, default=DEFAULT_LEASE_S, metavar="S",
                   help=f"seconds before a silent worker's job is re-issued (default {DEFAULT_LEASE_S:g})")
    p.add_argument("--allow-config-change", action="store_true",
                   help="resume runs whose `set` in the file changed their stored config (recorded)")
    dispatch_args(p)
    zenoh_config_arg(p)
    p.set_defaults(func=_cmd_campaign)
