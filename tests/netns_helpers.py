"""Separate hosts on one machine: Linux network namespaces joined by a bridge, and the faults of real links.

`Hosts(["router", "master", "w1", "w2"])` makes one namespace per host and one more that holds only
a bridge; each host has one veth link to the bridge and one address in 10.77.0.0/24 (the bridge's
namespace has no route anywhere else, so nothing can leave these namespaces). On a link:
`cut`/`mend` take the bridge's end down and up (a pulled cable: neither host is told, packets
vanish), `lose` drops a share of the packets both ways (nftables' numgen), `shape` limits its rate
both ways (tc tbf). `spawn` runs a command inside a host; `close` kills every process it started
and deletes the namespaces (their links go with them), whatever state the test left them in.

Run as a module it is two small programs that tests start inside hosts:

    python -m tests.netns_helpers master EVENTS -- <demewalk master args>
        the real `demewalk master`, its dispatcher's events appended to EVENTS as JSON lines
    python -m tests.netns_helpers relay --listen HOST:PORT --to HOST:PORT --delay-ms D --max-s T
        a TCP relay that holds every chunk D ms in each direction (tc netem is missing here); on
        SIGTERM it prints what it moved and how long it held each chunk
    python -m tests.netns_helpers tokens --connect EP --count N [--timeout-s T]
        waits until N workers' liveliness tokens are seen through EP (exit 1 if not in T s)
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import functools
import itertools
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

ROOT = Path(__file__).resolve().parents[1]
SUBNET = "10.77.0"  # /24, inside the test's own namespaces only
_counter = itertools.count()


def unavailable() -> str | None:
    """Why namespaces cannot be made here (None when they can): root, ip, nft and a trial namespace."""
    if sys.platform != "linux":
        return "network namespaces are Linux only"
    if os.geteuid() != 0:
        return "network namespaces need root"
    for tool in ("ip", "nft", "tc"):
        if shutil.which(tool) is None:
            return f"`{tool}` is not installed (.ci/run installs iproute2 and nftables)"
    name = f"dwprobe{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if made.returncode != 0:
        return f"`ip netns add` failed: {made.stderr.strip()}"
    try:
        probe = subprocess.run(["ip", "netns", "exec", name, "nft", "list", "ruleset"], capture_output=True,
                               text=True)
        if probe.returncode != 0:
            return f"nftables does not work inside a namespace: {probe.stderr.strip()}"
    finally:
        subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return None


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


@dataclass(frozen=True, slots=True)
class Host:
    """One host: its namespace, address, its end of the link and the bridge's end."""

    name: str
    netns: str
    address: str
    dev: str = "eth0"
    port: str = ""  # the link's end on the bridge


@dataclass(frozen=True, slots=True)
class Shaped:
    """One end's tbf as tc reports it: its rate (tc's spelling: "1Mbit"), what it sent, what it
    dropped, and its overlimits (the times a packet found too few tokens and was held back)."""

    rate: str
    bytes: int
    packets: int
    dropped: int
    overlimits: int


class Hosts:
    """Namespaced hosts on one bridge; a context manager that always cleans up."""

    def __init__(self, names: Sequence[str]) -> None:
        tag = f"dw{os.getpid() % 100000}x{next(_counter)}"
        self.bridge_ns = f"{tag}-br"
        self.hosts: dict[str, Host] = {}
        self.procs: list[subprocess.Popen[bytes]] = []
        self._namespaces: list[str] = []
        self._made = False
        try:
            self._add_ns(self.bridge_ns)
            _ip("-n", self.bridge_ns, "link", "add", "br0", "type", "bridge")
            _ip("-n", self.bridge_ns, "link", "set", "br0", "up")
            for k, name in enumerate(names, start=1):
                ns = f"{tag}-{name}"
                self._add_ns(ns)
                port = f"p{k}"
                # Made inside the bridge's namespace, then one end moved: no link ever touches the root one.
                _ip("-n", self.bridge_ns, "link", "add", port, "type", "veth", "peer", "name", "eth0", "netns", ns)
                _ip("-n", self.bridge_ns, "link", "set", port, "master", "br0", "up")
                addr = f"{SUBNET}.{k}"
                _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", "eth0")
                _ip("-n", ns, "link", "set", "eth0", "up")
                _ip("-n", ns, "link", "set", "lo", "up")
                self.hosts[name] = Host(name, ns, addr, "eth0", port)
            self._made = True
        except BaseException:
            self.close()
            raise

    def _add_ns(self, ns: str) -> None:
        _ip("netns", "add", ns)
        self._namespaces.append(ns)

    def __getitem__(self, name: str) -> Host:
        return self.hosts[name]

    # -- faults ---------------------------------------------------------------------------------
    def cut(self, name: str) -> None:
        """Take the host's link down at the bridge: a pulled cable."""
        _ip("-n", self.bridge_ns, "link", "set", self.hosts[name].port, "down")

    def mend(self, name: str) -> None:
        """Bring the host's link back up."""
        _ip("-n", self.bridge_ns, "link", "set", self.hosts[name].port, "up")

    def lose(self, name: str, percent: int) -> None:
        """Drop `percent` % of the packets on the host's link, each way, at random."""
        h = self.hosts[name]
        rules = (f"table inet dwloss {{\n"
                 f" chain in {{ type filter hook input priority 0; policy accept; "
                 f"iifname \"{h.dev}\" numgen random mod 100 < {percent} counter drop; }}\n"
                 f" chain out {{ type filter hook output priority 0; policy accept; "
                 f"oifname \"{h.dev}\" numgen random mod 100 < {percent} counter drop; }}\n}}\n")
        subprocess.run(["ip", "netns", "exec", h.netns, "nft", "-f", "-"], input=rules, check=True,
                       capture_output=True, text=True)

    def lost(self, name: str) -> int:
        """Packets dropped so far by `lose` on the host's link, both ways."""
        out = subprocess.run(["ip", "netns", "exec", self.hosts[name].netns, "nft", "list", "table", "inet", "dwloss"],
                             check=True, capture_output=True, text=True).stdout
        return sum(int(n) for n in re.findall(r"counter packets (\d+)", out))

    def shape(self, name: str, rate_kbit: int, burst_bytes: int = 4096) -> None:
        """Limit the host's link to rate_kbit both ways (tbf on the host's end and the bridge's).

        The bucket holds burst_bytes: a few packets, well under a job's genome (about 10 kB), so
        that every job waits on the rate, not only a run's busiest moments."""
        h = self.hosts[name]
        tbf = ["root", "tbf", "rate", f"{rate_kbit}kbit", "burst", str(burst_bytes), "latency", "400ms"]
        _ip("netns", "exec", h.netns, "tc", "qdisc", "add", "dev", h.dev, *tbf)
        _ip("netns", "exec", self.bridge_ns, "tc", "qdisc", "add", "dev", h.port, *tbf)

    def shaper_counts(self, name: str) -> dict[str, Shaped]:
        """The tbf of `shape` on each end of the host's link, as tc reports it: "host" (the end that
        sends from it) and "bridge" (the end that sends to it)."""
        h = self.hosts[name]
        out = {}
        for end, ns, dev in (("host", h.netns, h.dev), ("bridge", self.bridge_ns, h.port)):
            text = subprocess.run(["ip", "netns", "exec", ns, "tc", "-s", "qdisc", "show", "dev", dev], check=True,
                                  capture_output=True, text=True).stdout
            found = re.search(r"qdisc tbf .*? rate (\S+) .*?Sent (\d+) bytes (\d+) pkt \(dropped (\d+), "
                              r"overlimits (\d+)", text, re.DOTALL)
            assert found, f"no tbf on {dev} of {ns}: {text}"
            rate, *counts = found.groups()
            out[end] = Shaped(rate, *map(int, counts))
        return out

    # -- processes ----------------------------------------------------------------------------
    def spawn(self, name: str, args: Sequence[str], log: Path, env: dict[str, str] | None = None,
              stdout: int | IO[bytes] | None = None) -> subprocess.Popen[bytes]:
        """Start args inside the host (stderr, and stdout unless given, to log)."""
        fh = open(log, "ab")  # noqa: SIM115 - the child keeps it; closed below once handed over
        try:
            p = subprocess.Popen(["ip", "netns", "exec", self.hosts[name].netns, *args], cwd=ROOT,
                                 env={**(env or os.environ), "PYTHONUNBUFFERED": "1"},
                                 stdout=fh if stdout is None else stdout, stderr=fh)
        finally:
            fh.close()
        self.procs.append(p)  # `ip netns exec` execs the command: p.pid is the program's own
        return p

    def close(self) -> None:
        """Kill what was started here, then delete every namespace (and so every link)."""
        for p in self.procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p.pid, signal.SIGCONT)
                    p.kill()
        for p in self.procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=20)
        for ns in reversed(self._namespaces):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        self._namespaces.clear()

    def __enter__(self) -> Hosts:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def wait_for(pred: Callable[[], bool], timeout_s: float, what: str, logs: Path | None = None) -> None:
    """Poll pred until it holds; AssertionError naming `what` (with the logs' tails) after timeout_s."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            found = sorted(logs.glob("*.log")) if logs else []
            tails = "".join(f"\n== {p.name}\n{p.read_text(errors='replace')[-2000:]}" for p in found)
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}{tails}")
        time.sleep(0.05)  # polling files another process writes, not synchronising on elapsed time


# -- the master's events ------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Event:
    """A DispatchEvent of the master, with its unix time (s)."""

    t: float
    kind: str
    job_id: str
    worker: str
    detail: str


def read_events(path: Path) -> list[Event]:
    """The events written so far (a line being written is left for the next read)."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            d = json.loads(line)
        except json.JSONDecodeError:
            continue
        out.append(Event(d["t"], d["kind"], d["job_id"], d["worker"], d["detail"]))
    return out


class _EventLog:
    """The dispatcher's observer: one JSON line per event, flushed at once (thread-safe)."""

    def __init__(self, path: Path) -> None:
        self._fh = open(path, "a", buffering=1)  # noqa: SIM115 - open for the life of the process
        self._lock = threading.Lock()

    def __call__(self, ev: Any) -> None:
        line = json.dumps({"t": time.time(), "kind": ev.kind, "job_id": ev.job_id, "worker": ev.worker,
                           "detail": ev.detail})
        with self._lock:
            self._fh.write(line + "\n")


def _master_main(events: Path, argv: Sequence[str]) -> int:
    import demewalk.master.run_cmd as run_cmd
    from demewalk.master.cli import main

    # The real command; only its dispatcher gets an observer.
    run_cmd.Dispatcher = functools.partial(run_cmd.Dispatcher, observer=_EventLog(events))  # type: ignore[misc]
    return main(["master", *argv])


# -- a cluster on the hosts ------------------------------------------------------------------------
PORT = 7447  # the router's, on its own address
LEASE_S = 3.0  # the master's job lease (s)
DELAY_S = 0.1  # the fake evaluation's time per job (s)


class Cluster:
    """A router, a `demewalk master` and fake-evaluating workers on Hosts, with the master's events."""

    def __init__(self, hosts: Hosts, tmp: Path, generations: int, lease_s: float = LEASE_S) -> None:
        self.hosts, self.tmp, self.generations, self.lease_s = hosts, tmp, generations, lease_s
        self.router_ep = f"tcp/{hosts['router'].address}:{PORT}"
        self.events = tmp / "events.jsonl"
        self.db = tmp / "cluster.db"
        self.cfg_file = tmp / "cfg.json"
        from tests.cluster_helpers import cheap_config  # here: the relay, started from this module, needs neither

        self.cfg_file.write_text(cheap_config().canonical_json())
        # The hosts share this machine's /dev/shm, and Zenoh hands a payload of 3 kB or more (a
        # job's genome) between same-host sessions through shared memory: only a descriptor would
        # cross the links under test. Off, everything goes over the links, as between real hosts.
        self.zenoh_file = tmp / "zenoh.json5"
        self.zenoh_file.write_text('{ transport: { shared_memory: { enabled: false } } }\n')
        self.router: subprocess.Popen[bytes] | None = None
        self.master: subprocess.Popen[bytes] | None = None
        self.workers: dict[str, subprocess.Popen[bytes]] = {}

    def start_router(self) -> None:
        log = self.tmp / "router.log"
        start = log.stat().st_size if log.exists() else 0
        self.router = self.hosts.spawn(
            "router", [sys.executable, "-m", "demewalk.master.router", "--listen", self.router_ep,
                       "--zenoh-config", str(self.zenoh_file)], log)
        wait_for(lambda: b'"ready"' in log.read_bytes()[start:], 60, "the router", self.tmp)

    def start_master(self) -> None:
        self.master = self.hosts.spawn("master", [
            sys.executable, "-m", "tests.netns_helpers", "master", str(self.events), "--", "--db", str(self.db),
            "--config", str(self.cfg_file), "--connect", self.router_ep, "--generations", str(self.generations),
            "--lease", str(self.lease_s), "--zenoh-config", str(self.zenoh_file)], self.tmp / "master.log")

    def start_worker(self, name: str, connect: str | None = None, delay_s: float = DELAY_S) -> None:
        from tests.fake_eval import FACTORY, worker_env

        self.workers[name] = self.hosts.spawn(name, [
            sys.executable, "-m", "demewalk.worker.service", "--connect", connect or self.router_ep, "--processes", "1",
            "--factory", FACTORY, "--zenoh-config", str(self.zenoh_file), "-v"], self.tmp / f"{name}.log",
            env=worker_env(delay_s))

    def tag(self, name: str) -> str:
        """The part of a worker id that names that host's worker process."""
        return f"-{self.workers[name].pid}-"

    def ev(self) -> list[Event]:
        return read_events(self.events)

    def count(self, kind: str, worker: str = "", after: float = 0.0) -> int:
        return sum(1 for e in self.ev() if e.kind == kind and worker in e.worker and e.t >= after)

    def master_alive(self) -> bool:
        assert self.master is not None
        rc = self.master.poll()
        assert rc is None, f"master exited ({rc}): {(self.tmp / 'master.log').read_text()[-3000:]}"
        return True

    def hold(self, seconds: float) -> None:
        """Let `seconds` pass (a fault's duration), checking that the master stays up."""
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            self.master_alive()
            time.sleep(min(0.5, left))

    def finish(self, timeout_s: float) -> None:
        assert self.master is not None
        try:
            rc = self.master.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"the run did not finish in {timeout_s:g} s:\n"
                                 f"{(self.tmp / 'master.log').read_text()[-3000:]}") from None
        assert rc == 0, (self.tmp / "master.log").read_text()[-3000:]



# -- a delaying relay ----------------------------------------------------------------------------
@dataclass
class _Flow:
    """What the relay moved one way: bytes and chunks, and the shortest and longest time a chunk was held (s)."""

    bytes: int = 0
    chunks: int = 0
    min_hold_s: float = math.inf
    max_hold_s: float = 0.0

    def sent(self, n: int, hold_s: float) -> None:
        self.bytes += n
        self.chunks += 1
        self.min_hold_s = min(self.min_hold_s, hold_s)
        self.max_hold_s = max(self.max_hold_s, hold_s)


async def _pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay_s: float, flow: _Flow) -> None:
    """Copy reader to writer, each chunk sent delay_s after it arrived, in order; counted in flow."""
    held: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()
    loop = asyncio.get_running_loop()

    async def send() -> None:
        while True:
            due, data = await held.get()
            if not data:
                break
            # Looped: a timer may fire a hair early, and the stats below claim at least delay_s.
            while (left := due - loop.time()) > 0:
                await asyncio.sleep(left)
            writer.write(data)
            await writer.drain()
            flow.sent(len(data), loop.time() - (due - delay_s))
        with contextlib.suppress(OSError):
            writer.write_eof()

    sender = asyncio.create_task(send())
    try:
        while data := await reader.read(65536):
            held.put_nowait((loop.time() + delay_s, data))
    except OSError:
        pass
    held.put_nowait((loop.time() + delay_s, b""))
    with contextlib.suppress(OSError):
        await sender


async def _relay(listen: tuple[str, int], to: tuple[str, int], delay_s: float, max_s: float) -> None:
    """Serve until max_s passes or SIGTERM comes, then print one line "relay stats {JSON}": per way
    ("up" to `to`, "down" back), bytes, chunks and the shortest and longest hold (s) of a chunk."""
    up, down = _Flow(), _Flow()

    async def handle(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        try:
            ur, uw = await asyncio.open_connection(*to)
        except OSError:
            w.close()
            return
        await asyncio.gather(_pump(r, uw, delay_s, up), _pump(ur, w, delay_s, down), return_exceptions=True)
        for x in (w, uw):
            x.close()

    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    server = await asyncio.start_server(handle, *listen)
    print("relay ready", flush=True)
    async with server:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), timeout=max_s)  # never outlives its test
    print("relay stats " + json.dumps({"delay_s": delay_s, "up": vars(up), "down": vars(down)}), flush=True)


def relay_stats(log: Path) -> dict[str, Any]:
    """The stats line a relay printed to its log when it stopped."""
    for line in log.read_text().splitlines():
        if line.startswith("relay stats "):
            return dict(json.loads(line.removeprefix("relay stats ")))
    raise AssertionError(f"the relay printed no stats: {log.read_text()[-2000:]}")


# -- a probe of the workers' tokens ----------------------------------------------------------------
def _tokens_main(connect: str, count: int, timeout_s: float) -> int:
    """Wait (as a client of `connect`) until at least `count` worker tokens are seen; print them, one JSON line."""
    from demewalk.common import keys
    from demewalk.common.zconf import make_config, open_session

    deadline = time.monotonic() + timeout_s
    with open_session(make_config("client", connect=[connect]), retry_s=timeout_s) as s:
        while True:
            seen = sorted(str(r.ok.key_expr) for r in s.liveliness().get(keys.workers_all(), timeout=5)
                          if r.ok is not None)
            if len(seen) >= count or time.monotonic() > deadline:
                print(json.dumps({"tokens": seen}), flush=True)
                return 0 if len(seen) >= count else 1
            time.sleep(0.2)  # asking the router again, not synchronising on elapsed time


def _hostport(s: str) -> tuple[str, int]:
    host, _, port = s.rpartition(":")
    return host, int(port)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["master"]:
        rest = argv[2:]
        return _master_main(Path(argv[1]), rest[1:] if rest[:1] == ["--"] else rest)
    ap = argparse.ArgumentParser(prog="netns_helpers")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("relay")
    r.add_argument("--listen", type=_hostport, required=True)
    r.add_argument("--to", type=_hostport, required=True)
    r.add_argument("--delay-ms", type=float, required=True)
    r.add_argument("--max-s", type=float, default=300.0)
    t = sub.add_parser("tokens")
    t.add_argument("--connect", required=True)
    t.add_argument("--count", type=int, required=True)
    t.add_argument("--timeout-s", type=float, default=120.0)
    args = ap.parse_args(argv)
    if args.cmd == "tokens":
        return _tokens_main(args.connect, args.count, args.timeout_s)
    asyncio.run(_relay(args.listen, args.to, args.delay_ms / 1000.0, args.max_s))
    return 0


if __name__ == "__main__":
    sys.exit(main())
