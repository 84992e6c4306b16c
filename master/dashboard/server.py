"""`demewalk dashboard`: a local web page that follows live runs over Zenoh.

The page (static/index.html, dashboard.js, dashboard.css: all served from this package, nothing
from the internet) asks this server once a second for the chosen run's state, and draws the
ladder, Figure 6 and the run's figures itself as inline SVG. Routes:

    GET /                              the page (?run=ID picks a run)
    GET /static/<file>                 its script and style
    GET /api/runs                      every run seen: [{run_id, protocol, compatible, connected, generation}]
    GET /api/overview                  every run side by side: figures now, first invasions (the climb)
    GET /api/run/<id>?since=G          one run: status, history from generation G, invasions, animation
    GET /api/run/<id>/animation.gif    the latest walk of the highest deme's best (404 until there is one)

The server runs in a thread with its own event loop, so `demewalk run --dashboard` can serve it
beside the run; the socket is bound before anything starts, so a port in use is a clear error.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import socket
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Final

import zenoh
from aiohttp import web

from demewalk.common.errors import CliError
from demewalk.common.messages import PROTOCOL_VERSION
from demewalk.common.resources import dashboard_file
from demewalk.master.dashboard.follower import Follower, Renderer

DEFAULT_PORT: Final = 8080
DEFAULT_HOST: Final = "127.0.0.1"
#: Polls (about a second each) to wait at start for the runs on the network.
STARTUP_POLLS: Final = 4
_STATIC: Final = {"dashboard.js": "text/javascript", "dashboard.css": "text/css"}


class DashboardError(CliError, RuntimeError):
    """A dashboard that cannot start as asked (port in use, unknown run, foreign master)."""


def bind(port: int, host: str = DEFAULT_HOST) -> socket.socket:
    """A listening socket on host:port; DashboardError if the port is taken or not allowed."""
    if not 0 < port < 65536:
        raise DashboardError(f"port {port} is not a TCP port (1-65535)")
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
    try:
        sock.bind((host, port))
        sock.listen(128)
    except OSError as err:
        sock.close()
        if err.errno == errno.EADDRINUSE:
            raise DashboardError(f"port {port} on {host} is already in use (another dashboard?); "
                                 "choose another with --port") from None
        raise DashboardError(f"cannot listen on {host}:{port}: {err.strerror or err}") from None
    sock.setblocking(False)
    return sock


def _asset(name: str) -> bytes:
    return dashboard_file(name).read_bytes()


def make_app(follower: Follower, default_run: str | None = None) -> web.Application:
    """The aiohttp application serving the page and the follower's state."""
    index = _asset("index.html")
    assets = {name: (_asset(name), ctype) for name, ctype in _STATIC.items()}

    async def page(request: web.Request) -> web.Response:
        return web.Response(body=index, content_type="text/html", charset="utf-8",
                            headers={"Cache-Control": "no-store"})

    async def static(request: web.Request) -> web.Response:
        found = assets.get(request.match_info["name"])
        if found is None:
            raise web.HTTPNotFound(text="no such file")
        return web.Response(body=found[0], content_type=found[1], headers={"Cache-Control": "no-store"})

    async def runs(request: web.Request) -> web.Response:
        return web.json_response({"protocol": PROTOCOL_VERSION, "default_run": default_run,
                                  "runs": follower.runs()})

    async def overview(request: web.Request) -> web.Response:
        return web.json_response({"protocol": PROTOCOL_VERSION, "runs": follower.overview()},
                                 headers={"Cache-Control": "no-store"})

    async def run(request: web.Request) -> web.Response:
        run_id = request.match_info["run"]
        text = request.query.get("since", "0")
        if not (text.isascii() and text.isdigit() and len(text) <= 18):  # "²".isdigit(), but int("²") fails
            return web.json_response({"error": f"since={text!r} is not a generation number"}, status=400)
        state = follower.run(run_id, int(text))
        if state is None:
            known = ", ".join(r["run_id"] for r in follower.runs()) or "none"
            return web.json_response({"error": f"no master has announced run {run_id!r} (runs seen: {known})"},
                                     status=404)
        return web.json_response(state, headers={"Cache-Control": "no-store"})

    async def animation(request: web.Request) -> web.Response:
        gif = follower.animation(request.match_info["run"])
        if gif is None:
            raise web.HTTPNotFound(text="no animation yet")
        return web.Response(body=gif, content_type="image/gif", headers={"Cache-Control": "no-store"})

    app = web.Application()
    app.router.add_get("/", page)
    app.router.add_get("/static/{name}", static)
    app.router.add_get("/api/runs", runs)
    app.router.add_get("/api/overview", overview)
    app.router.add_get("/api/run/{run}", run)
    app.router.add_get("/api/run/{run}/animation.gif", animation)
    return app


class Dashboard:
    """The follower and the web server, each in a thread; `with Dashboard(...)` serves until the block ends."""

    def __init__(self, session: zenoh.Session, sock: socket.socket, *, default_run: str | None = None,
                 poll_s: float = 1.0, animate_every: int = 5, renderer: Renderer | None = None) -> None:
        self.sock = sock
        host, port = sock.getsockname()[:2]
        self.url = f"http://{host if ':' not in host else f'[{host}]'}:{port}/"
        self.follower = Follower(session, poll_s=poll_s, animate_every=animate_every, renderer=renderer)
        self._app = make_app(self.follower, default_run)
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._stopped: asyncio.Event | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._serve, name="dashboard-web", daemon=True)

    def start(self) -> Dashboard:
        self.follower.start()
        self._thread.start()
        self._ready.wait(timeout=30)
        if self._error is not None:
            raise DashboardError(f"the web server did not start: {self._error}")
        return self

    def _serve(self) -> None:
        asyncio.set_event_loop(self._loop)
        runner = web.AppRunner(self._app, access_log=None)

        async def main() -> None:
            self._stopped = asyncio.Event()
            await runner.setup()
            await web.SockSite(runner, self.sock).start()
            self._ready.set()
            await self._stopped.wait()
            await runner.cleanup()

        try:
            self._loop.run_until_complete(main())
        except BaseException as err:
            self._error = err
            self._ready.set()
        finally:
            self._loop.close()

    def close(self) -> None:
        if self._stopped is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stopped.set)
            self._thread.join(timeout=10)
        self.follower.close()
        self.sock.close()

    def __enter__(self) -> Dashboard:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


def default_renderer() -> Renderer:
    from demewalk.master.dashboard.animation import render_walk_gif

    return render_walk_gif


def check_runs(follower: Follower, run_id: str | None, where: str) -> None:
    """After a first poll: DashboardError for an unknown run or a master of another protocol version."""
    runs = follower.runs()
    foreign = [r for r in runs if not r["compatible"]]

    def foreign_text(rs: Sequence[dict[str, object]]) -> str:
        return ", ".join(f"{r['run_id']!r} (protocol {r['protocol']})" for r in rs)

    if run_id is not None:
        mine = [r for r in runs if r["run_id"] == run_id]
        if not mine:
            seen = ", ".join(repr(r["run_id"]) for r in runs) or "none"
            raise DashboardError(f"no master at {where} serves run {run_id!r} (runs found: {seen})")
        if not mine[0]["compatible"]:
            raise DashboardError(f"run {run_id!r} is served by a master of protocol version {mine[0]['protocol']}; "
                                 f"this demewalk speaks version {PROTOCOL_VERSION}: use the same demewalk "
                                 "version on both sides")
        return
    if foreign and len(foreign) == len(runs):
        raise DashboardError(f"every master at {where} speaks another protocol version: {foreign_text(foreign)}; "
                             f"this demewalk speaks version {PROTOCOL_VERSION}")


def dashboard_main(connect: Sequence[str], run_id: str | None = None, port: int = DEFAULT_PORT,
                   host: str = DEFAULT_HOST, config_file: str | Path | None = None) -> int:
    """`demewalk dashboard`: serve the page until Ctrl-C (DashboardError for bad input)."""
    from demewalk.common.zconf import DEFAULT_CONNECT, make_config

    sock = bind(port, host)
    endpoints = list(connect) or ([] if config_file else list(DEFAULT_CONNECT))
    where = ", ".join(endpoints) or str(config_file)
    # A peer keeps trying its endpoints, so the page outlives a master that goes away and comes back.
    with zenoh.open(make_config("peer", connect=endpoints, config_file=config_file)) as session, \
            Dashboard(session, sock, default_run=run_id, renderer=default_renderer()) as dash:
        for _ in range(STARTUP_POLLS):  # the peer's link may take a poll or two to come up
            dash.follower.wait_polls(1)
            seen = {r["run_id"] for r in dash.follower.runs()}
            if (run_id in seen) if run_id is not None else bool(seen):
                break
        check_runs(dash.follower, run_id, where)
        if not dash.follower.runs():
            print(f"no run found at {where} yet; the page shows runs as their masters appear", flush=True)
        print(f"dashboard: {dash.url}{'?run=' + run_id if run_id else ''}  (Ctrl-C to stop)", flush=True)
        with contextlib.suppress(KeyboardInterrupt):
            threading.Event().wait()
    return 0
