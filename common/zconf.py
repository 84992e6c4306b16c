"""Building zenoh.Config for demewalk's processes, and opening sessions with retry.

Rules: multicast scouting is off unless asked for (a default peer would join any zenoh peer on the
LAN); listen endpoints are always set explicitly (the default listens on tcp/[::]:0). Layering
follows the zenoh examples: an optional config file, then mode/connect/listen, then our rules.
"""

from __future__ import annotations

import json
import logging
import re
import socket
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import zenoh

from demewalk.common.config import ConfigError

log = logging.getLogger(__name__)

Mode = Literal["peer", "client", "router"]
MODES: tuple[Mode, ...] = ("peer", "client", "router")

#: The port zenohd listens on by default.
DEFAULT_PORT = 7447
DEFAULT_ROUTER_LISTEN = (f"tcp/0.0.0.0:{DEFAULT_PORT}",)
DEFAULT_MASTER_LISTEN = (f"tcp/0.0.0.0:{DEFAULT_PORT}",)
DEFAULT_CONNECT = (f"tcp/127.0.0.1:{DEFAULT_PORT}",)


def zenoh_reason(err: Exception) -> str:
    """The part of a Zenoh error a user can act on, for a one-line message.

    Zenoh's messages carry the Rust source location of the failure (" at /path/file.rs:86."), and a
    config error wraps its message in a parser's debug form (`Message { msg: "...", location: ... }`):
    this is the message alone, or the text before the first source location.
    """
    text = str(err)
    found = re.search(r'msg: "(.*?)(?: at /|", location|" \})', text, re.DOTALL)
    return found.group(1) if found else text.split(" at /", 1)[0]


def _set(conf: zenoh.Config, key: str, value: Any) -> None:
    # insert_json5 takes JSON5 text, not a Python value (zenoh.md (e)).
    try:
        conf.insert_json5(key, json.dumps(value))
    except zenoh.ZError as err:
        raise ConfigError(f"bad Zenoh setting {key}={json.dumps(value)}: {zenoh_reason(err)}") from None


def _from_file(path: Path) -> zenoh.Config:
    """A Zenoh config file, or a ConfigError of one line naming the file and, for bad JSON5, where."""
    if not path.is_file():
        raise ConfigError(f"Zenoh config file {str(path)!r} does not exist")
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as err:
        text = str(err)
        # A JSON5 syntax error comes as a parser's multi-line picture: " --> LINE:COL ... = what it expected".
        where = re.search(r"-->\s*(\d+):(\d+)", text)
        what = re.search(r"^\s*=\s*(.+?)(?: at /\S+)?\s*$", text, re.MULTILINE)
        if where and what:
            reason = f"line {where.group(1)}, column {where.group(2)}: {what.group(1).rstrip('.')}"
        else:
            reason = " ".join(zenoh_reason(err).split())
        raise ConfigError(f"Zenoh config file {str(path)!r} is not valid: {reason}") from None


def make_config(
    mode: Mode = "peer",
    *,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    multicast: bool = False,
    gossip: bool | None = None,
    lease_s: float | None = None,
    config_file: str | Path | None = None,
) -> zenoh.Config:
    """A config of this mode and these endpoints; lease_s is the announced link lease (s)."""
    if mode not in MODES:
        raise ValueError(f"zenoh mode {mode!r} is not one of {MODES}")
    conf = _from_file(Path(config_file)) if config_file else zenoh.Config()
    _set(conf, "mode", mode)
    if connect or not config_file:
        _set(conf, "connect/endpoints", list(connect))
    if listen or not config_file:
        _set(conf, "listen/endpoints", list(listen))
    _set(conf, "scouting/multicast/enabled", bool(multicast))
    if gossip is not None:
        _set(conf, "scouting/gossip/enabled", bool(gossip))
    if lease_s is not None:
        if lease_s <= 0:
            raise ValueError(f"lease_s={lease_s} must be positive")
        _set(conf, "transport/link/tx/lease", max(1, round(lease_s * 1000)))
    return conf


def embedded_config() -> zenoh.Config:
    """A peer that opens nothing on the network: for a master and its workers inside one process."""
    return make_config("peer", listen=(), connect=(), gossip=False)


def loopback_endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loopback_master_config(port: int) -> zenoh.Config:
    """A master for a local run: a peer listening on 127.0.0.1 only."""
    return make_config("peer", listen=[loopback_endpoint(port)])


def loopback_worker_config(port: int, lease_s: float | None = None) -> zenoh.Config:
    """A local worker: a client of the loopback master."""
    return make_config("client", connect=[loopback_endpoint(port)], lease_s=lease_s)


def master_config(
    listen: Sequence[str] = (), connect: Sequence[str] = (), config_file: str | Path | None = None
) -> zenoh.Config:
    """The master's config: a client of routers when only --connect is given, else a listening peer."""
    if connect and not listen:
        return make_config("client", connect=connect, config_file=config_file)
    return make_config(
        "peer", listen=listen or DEFAULT_MASTER_LISTEN, connect=connect, config_file=config_file
    )


def open_session(
    conf: zenoh.Config,
    *,
    retry_s: float | None = 0.0,
    stop: threading.Event | None = None,
    first_delay_s: float = 0.2,
    max_delay_s: float = 5.0,
) -> zenoh.Session:
    """zenoh.open, retried with backoff for up to retry_s (None: until stop is set: InterruptedError).

    A client's open fails at once when its router is down (zenoh.md (d)), so clients retry here.
    """
    deadline = None if retry_s is None else time.monotonic() + retry_s
    delay = first_delay_s
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError as err:
            if (deadline is not None and time.monotonic() + delay > deadline) or (stop and stop.is_set()):
                raise
            log.warning("zenoh open failed (%s); retrying in %.1f s", zenoh_reason(err), delay)
        if stop is not None:
            if stop.wait(delay):
                raise InterruptedError("stopped while waiting to open the zenoh session")
        else:
            time.sleep(delay)  # backoff between connection attempts, not synchronisation
        delay = min(delay * 2, max_delay_s)
