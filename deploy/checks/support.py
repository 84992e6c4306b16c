"""What the deployment checks share: timed commands, waiting on a condition, free ports, and the
single-process reference run that a cluster's stored history must equal."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeVar

from tests.cluster_helpers import history

ROOT = Path(__file__).resolve().parents[2]
DEMEWALK = str(Path(sys.executable).with_name("demewalk"))
#: The check runs' config: one deme of 20 (of at most 20), two trials each, every genome kept (for the comparison).
CHECK_SETS = ("evolution.deme_size=20", "evolution.max_alive=20", "trial.n_trials=2", "seed=4242",
              "evolution.genome_retention=all")
#: Generations of every check run (and of the reference): eight, so that a stop mid-run (mid_run)
#: finds the run with a whole generation after it. With the kernels compiled into the image a
#: generation takes a few seconds, and one `demewalk status` from the host takes about as long: with
#: three the run could end before the stop reached it, and with four, on a quiet machine, a worker
#: container's kill and restart took the run to generation 3 before a status showed it mid-run.
GENERATIONS = 8
T = TypeVar("T")


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def sh(argv: Sequence[str], timeout: float = 300, check: bool = True, env: dict[str, str] | None = None,
       cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    """Run argv, output captured; on failure (check) an AssertionError carrying its output."""
    out = subprocess.run(list(argv), capture_output=True, text=True, timeout=timeout, cwd=cwd,
                         env=None if env is None else {**os.environ, **env})
    if check and out.returncode != 0:
        raise AssertionError(f"`{' '.join(argv)}` exited {out.returncode}:\n{out.stdout}\n{out.stderr}")
    return out


def wait_until(what: str, probe: Callable[[], T | None], timeout_s: float, every_s: float = 1.0) -> T:
    """probe() until it returns something not None; an AssertionError naming `what` after timeout_s."""
    end = time.monotonic() + timeout_s
    while True:
        got = probe()
        if got is not None:
            return got
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(every_s)


def free_port() -> int:
    """A TCP port nobody listens on now (the long runs and other tests keep theirs)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def status(port: int, host: str = "127.0.0.1") -> dict[str, object] | None:
    """The live master's status as `demewalk status --json` gives it from this host; None if no answer."""
    out = subprocess.run([DEMEWALK, "status", "--connect", f"tcp/{host}:{port}", "--json"],
                         capture_output=True, text=True, timeout=60)
    if out.returncode != 0 or not out.stdout.strip():
        return None
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


def mid_run(s: dict[str, object] | None) -> dict[str, object] | None:
    """s (a status) if it shows the run mid-generation with at least one generation to go after the
    one in flight, so that a stop sent now cannot find the run already ended; None if not yet. An
    AssertionError once the run is past that window."""
    if s is None:
        return None
    gen = int(str(s["generation"]))
    assert gen <= GENERATIONS - 2, f"the run was at generation {gen} of {GENERATIONS} before a status showed it mid-run"
    return s if gen >= 1 and int(str(s["jobs_in_flight"])) > 0 else None


class Reference:
    """The single-process run of the check config, the run every cluster must reproduce: started
    once (beside the first cluster), waited for by whoever compares with it."""

    def __init__(self, db: Path) -> None:
        self.db = db
        argv = [DEMEWALK, "run", "--single-process", "--db", str(db), "--generations", str(GENERATIONS)]
        for s in CHECK_SETS:
            argv += ["--set", s]
        self.proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

    def wait(self, timeout_s: float = 900) -> Path:
        _, err = self.proc.communicate(timeout=timeout_s)
        assert self.proc.returncode == 0, f"the reference run exited {self.proc.returncode}: {err}"
        return self.db

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def assert_same_history(db: Path, ref: Path) -> None:
    """Every table of the two files equal, times and worker names aside (tests/cluster_helpers.py)."""
    got, want = history(db), history(ref)
    assert got["generation"] == want["generation"] == GENERATIONS, (got["generation"], want["generation"])
    for key in want:
        assert got[key] == want[key], f"{db} differs from the single-process run in {key}"


def have(*tools: str) -> list[str]:
    return [t for t in tools if shutil.which(t) is None]
