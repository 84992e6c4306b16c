"""`demewalk router`: a Zenoh router in Python, for sites without zenohd.

    python -m demewalk.master.router --listen tcp/0.0.0.0:7447

Masters and workers connect to it as clients; after a restart they reconnect by themselves. It
prints one "ready" line with its id and endpoints once it listens, and stops on SIGTERM/Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

import zenoh

from demewalk.common.zconf import DEFAULT_ROUTER_LISTEN, make_config

log = logging.getLogger(__name__)


def run_router(
    listen: Sequence[str] = DEFAULT_ROUTER_LISTEN,
    *,
    connect: Sequence[str] = (),
    config_file: str | Path | None = None,
    stop: threading.Event | None = None,
) -> int:
    """Serve as a router on these endpoints until stop is set or SIGTERM/SIGINT arrives; exit code."""
    stop = stop or threading.Event()
    # With a config file and no --listen, the file's own endpoints (e.g. tls/...) stand.
    endpoints = list(listen) if (listen or config_file) else list(DEFAULT_ROUTER_LISTEN)
    conf = make_config("router", listen=endpoints, connect=connect, config_file=config_file)
    previous: dict[int, object] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            previous[sig] = signal.signal(sig, lambda signum, frame: stop.set())
    try:
        with zenoh.open(conf) as session:
            print(json.dumps({"router": "ready", "zid": str(session.zid()), "listen": list(listen)}), flush=True)
            while not stop.wait(1.0):  # wakes every second so a signal is handled promptly
                pass
    finally:  # a caller in the same process (the tests, `demewalk` called as a function) keeps its own
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    log.info("router stopped")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="demewalk router", description=__doc__.splitlines()[0])
    ap.add_argument("--listen", metavar="EP", action="append", default=[], help="endpoint (repeatable)")
    ap.add_argument("--connect", metavar="EP", action="append", default=[], help="another router")
    ap.add_argument("--zenoh-config", default=None, help="zenoh config file (json5)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s router %(levelname)s %(message)s")
    return run_router(args.listen, connect=args.connect, config_file=args.zenoh_config)


if __name__ == "__main__":
    sys.exit(main())
