"""A headless Chromium driven over the DevTools protocol, for the dashboard's browser tests.

Chromium is started as the report test starts it (no sandbox, no GPU, no network of its own, a fresh
profile) plus --remote-debugging-port=0; the port it picked is read from DevToolsActivePort in the
profile, one page is opened, and commands go over its WebSocket (aiohttp's client) on an event loop
in a thread of its own. Console errors, uncaught exceptions and failed loads are collected.
"""

from __future__ import annotations

import asyncio
import base64
import itertools
import json
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import aiohttp

CHROMIUM = Path("/usr/bin/chromium")
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run", "--remote-debugging-port=0")


class BrowserError(RuntimeError):
    """Chromium did not start or a DevTools command failed."""


class Browser:
    """One headless Chromium with one page; `with Browser(profile_dir) as b: b.goto(url)`."""

    def __init__(self, profile: Path, width_px: int = 1400, height_px: int = 1000, timeout_s: float = 60.0) -> None:
        self.profile = profile
        self.timeout_s = timeout_s
        self.size = (width_px, height_px)
        #: Console errors, exceptions and failed network loads, as text, in the order they came.
        self.errors: list[str] = []
        self._ids = itertools.count(1)
        self._pending: dict[int, asyncio.Future[dict[str, Any]]] = {}
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="cdp", daemon=True)
        self._proc: subprocess.Popen[bytes] | None = None
        self._http: aiohttp.ClientSession | None = None
        self._ws: aiohttp.ClientWebSocketResponse | None = None

    # -- life cycle ------------------------------------------------------------------------------
    def __enter__(self) -> Browser:
        self._proc = subprocess.Popen([str(CHROMIUM), *FLAGS, f"--user-data-dir={self.profile}", "about:blank"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = self.profile / "DevToolsActivePort"
        deadline = time.monotonic() + self.timeout_s
        while not (port_file.exists() and port_file.read_text().strip()):
            if self._proc.poll() is not None or time.monotonic() > deadline:
                self.__exit__()
                raise BrowserError(f"chromium did not open its DevTools port (exit code {self._proc.returncode})")
            time.sleep(0.05)  # waiting for a file another process writes: there is no event to wait on
        port = int(port_file.read_text().split()[0])
        self._thread.start()
        self._run(self._connect(port))
        self.call("Runtime.enable")
        self.call("Log.enable")
        self.call("Page.enable")
        self.call("Emulation.setDeviceMetricsOverride", width=self.size[0], height=self.size[1],
                  deviceScaleFactor=1, mobile=False)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._thread.is_alive():
            self._run(self._disconnect())
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=10)
        if self._proc is not None and self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()

    # -- commands --------------------------------------------------------------------------------
    def call(self, method: str, **params: Any) -> dict[str, Any]:
        """Send one DevTools command to the page and return its result."""
        return self._run(self._call(method, params))

    def goto(self, url: str, timeout_s: float = 30.0) -> None:
        """Open url and return once its document has loaded."""
        self.call("Page.navigate", url=url)
        deadline = time.monotonic() + timeout_s
        while True:
            res = self.call("Runtime.evaluate", expression="[location.href, document.readyState]", returnByValue=True)
            if res.get("result", {}).get("value") == [url, "complete"]:
                return
            if time.monotonic() > deadline:
                raise BrowserError(f"{url} did not load within {timeout_s} s")
            time.sleep(0.05)  # the load is the browser's: its state is all there is to wait on

    def evaluate(self, expression: str) -> Any:
        """The JSON value of a JavaScript expression in the page (promises awaited)."""
        res = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in res:
            raise BrowserError(f"{expression!r} threw: {res['exceptionDetails'].get('text')}")
        return res["result"].get("value")

    def wait_for(self, expression: str, timeout_s: float = 30.0, what: str = "") -> Any:
        """Evaluate expression until it is truthy; its value, or BrowserError after timeout_s."""
        deadline = time.monotonic() + timeout_s
        while True:
            value = self.evaluate(expression)
            if value:
                return value
            if time.monotonic() > deadline:
                raise BrowserError(f"timed out waiting for {what or expression}")
            time.sleep(0.1)  # the page changes on its own poll: nothing to wait on but its state

    def screenshot(self, path: Path) -> Path:
        data = self.call("Page.captureScreenshot", format="png")["data"]
        path.write_bytes(base64.b64decode(data))
        return path

    # -- the event loop's side -------------------------------------------------------------------
    def _run(self, coro: Any) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(self.timeout_s)

    async def _connect(self, port: int) -> None:
        self._http = aiohttp.ClientSession()
        async with self._http.get(f"http://127.0.0.1:{port}/json/list") as r:
            pages = [t for t in await r.json() if t.get("type") == "page"]
        if not pages:
            raise BrowserError("chromium has no page open")
        self._ws = await self._http.ws_connect(pages[0]["webSocketDebuggerUrl"], max_msg_size=0)
        self._loop.create_task(self._read())

    async def _disconnect(self) -> None:
        if self._ws is not None:
            await self._ws.close()
        if self._http is not None:
            await self._http.close()

    async def _call(self, method: str, params: dict[str, Any]) -> dict[str, Any]:
        assert self._ws is not None
        n = next(self._ids)
        fut: asyncio.Future[dict[str, Any]] = self._loop.create_future()
        self._pending[n] = fut
        await self._ws.send_str(json.dumps({"id": n, "method": method, "params": params}))
        msg = await fut
        if "error" in msg:
            raise BrowserError(f"{method}: {msg['error'].get('message')}")
        return dict(msg.get("result", {}))

    async def _read(self) -> None:
        assert self._ws is not None
        async for raw in self._ws:
            if raw.type != aiohttp.WSMsgType.TEXT:
                continue
            msg = json.loads(raw.data)
            if "id" in msg:
                fut = self._pending.pop(msg["id"], None)
                if fut is not None and not fut.done():
                    fut.set_result(msg)
            else:
                self._event(msg.get("method", ""), msg.get("params", {}))

    def _event(self, method: str, p: dict[str, Any]) -> None:
        text: Callable[[], str]
        if method == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
            def text() -> str:
                return "console: " + " ".join(str(a.get("value", a.get("description", ""))) for a in p["args"])
        elif method == "Runtime.exceptionThrown":
            def text() -> str:
                d = p["exceptionDetails"]
                return f"exception: {d.get('text')} {d.get('exception', {}).get('description', '')}"
        elif method == "Log.entryAdded" and p["entry"].get("level") == "error":
            def text() -> str:
                return f"log: {p['entry'].get('text')} {p['entry'].get('url', '')}"
        else:
            return
        self.errors.append(text())
