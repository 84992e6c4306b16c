"""deploy/systemd/*.service: `systemd-analyze verify` accepts them, in a root of their own that has
the host's system units and the ExecStart path (/opt/demewalk/.venv/bin/demewalk) in place; and the
router, master and worker units run for real under systemd as PID 1 of a container (this machine's
PID 1 is not systemd, so `systemd-run` cannot start units on it): a short run to the end, with a
worker killed and restarted by its unit and the master stopped mid-generation and started again,
whose stored history equals a single-process run's.

The container needs a Docker daemon, the demewalk image (deploy/build-image.sh) and root: systemd
as PID 1 needs CAP_SYS_ADMIN and the host's cgroup tree (SYSTEMD_RUN_OPTS says why).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from deploy.checks.support import (
    CHECK_SETS,
    GENERATIONS,
    ROOT,
    Reference,
    assert_same_history,
    free_port,
    log,
    mid_run,
    sh,
    status,
    wait_until,
)

UNITS = ROOT / "deploy" / "systemd"
SYSTEM_UNITS = Path("/usr/lib/systemd/system")


def _root(tmp: Path, units: list[Path]) -> Path:
    root = tmp / "root"
    exe = root / "opt/demewalk/.venv/bin/demewalk"
    exe.parent.mkdir(parents=True)
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    (root / "usr/lib/systemd").mkdir(parents=True)
    shutil.copytree(SYSTEM_UNITS, root / "usr/lib/systemd/system", symlinks=True)
    etc = root / "etc/systemd/system"
    etc.mkdir(parents=True)
    for u in units:
        shutil.copy(u, etc / u.name)
    return root


def _verify(root: Path, names: list[str]) -> tuple[int, str]:
    out = sh(["systemd-analyze", "verify", f"--root={root}", *[f"/etc/systemd/system/{n}" for n in names]],
             check=False, timeout=60)
    return out.returncode, out.stdout + out.stderr


def test_units_pass_systemd_analyze_verify(tmp_path: Path) -> None:
    if shutil.which("systemd-analyze") is None or not SYSTEM_UNITS.is_dir():
        pytest.fail("systemd-analyze is not installed (Debian: systemd)")
    units = sorted(UNITS.glob("*.service"))
    names = [u.name.replace("@.", "@router.example.org.") for u in units]
    code, text = _verify(_root(tmp_path, units), names)
    assert code == 0 and text.strip() == "", text
    log(f"systemd: systemd-analyze verify passes for {', '.join(names)}")

    # The same verify does catch a broken unit (a misspelt key leaves no ExecStart).
    bad = tmp_path / "bad" / "demewalk-bad.service"
    bad.parent.mkdir()
    bad.write_text((UNITS / "demewalk-router.service").read_text().replace("ExecStart=", "ExecStrat="))
    code, text = _verify(_root(tmp_path / "bad", [bad]), [bad.name])
    assert code != 0 and "ExecStrat" in text, text


SYSTEMD_IMAGE = "demewalk-systemd:check"
WORKER = "demewalk-worker@127.0.0.1.service"
MASTER = "demewalk-master.service"
ROUTER = "demewalk-router.service"
DROP_IN = ROOT / "deploy" / "checks" / "systemd-check.conf"


def _exec_start(text: str) -> list[str]:
    """The command of a unit or drop-in: the last ExecStart= that is not empty, split."""
    return [ln.split("=", 1)[1] for ln in text.splitlines() if ln.startswith("ExecStart=")][-1].split()


def test_the_check_drop_in_is_the_master_unit_with_the_check_run() -> None:
    unit, check = _exec_start((UNITS / MASTER).read_text()), _exec_start(DROP_IN.read_text())
    i = unit.index("--generations")
    assert check[:i] == unit[:i] and check[i:i + 2] == ["--generations", str(GENERATIONS)], (unit, check)
    rest = check[i + 2:]
    assert rest[0::2] == ["--set"] * len(CHECK_SETS) and tuple(rest[1::2]) == CHECK_SETS, rest


class Machine:
    """A container whose PID 1 is systemd; commands run in it with `docker exec`."""

    def __init__(self, cid: str) -> None:
        self.cid = cid

    def __call__(self, *argv: str, check: bool = True, timeout: float = 60) -> subprocess.CompletedProcess[str]:
        return sh(["docker", "exec", self.cid, *argv], check=check, timeout=timeout)

    def unit(self, name: str) -> dict[str, str]:
        props = "ActiveState,SubState,Result,ExecMainCode,ExecMainStatus,NRestarts,MainPID"
        return dict(ln.split("=", 1) for ln in self("systemctl", "show", "-p", props, name).stdout.splitlines())

    def journal(self, name: str) -> str:
        return self("journalctl", "--no-pager", "-o", "cat", "-u", name).stdout


@pytest.fixture(scope="module")
def systemd_image() -> str:
    if sh(["docker", "image", "inspect", "demewalk:latest"], check=False).returncode != 0:
        pytest.fail("no image demewalk:latest: run deploy/build-image.sh first (make deploy-check does)")
    t0 = time.monotonic()
    sh([str(ROOT / "deploy" / "checks" / "systemd-image.sh")], timeout=1200)
    log(f"systemd: image {SYSTEMD_IMAGE} ready in {time.monotonic() - t0:.0f} s")
    return SYSTEMD_IMAGE


#: What systemd as a container's PID 1 needs here. --privileged cannot start any container on this
#: machine (it asks for every capability, and this machine's root lacks CAP_SYS_RESOURCE: runc says
#: "unable to apply caps: operation not permitted"). Without the host's cgroup tree mounted read-write
#: (cgroups v1 here), systemd stops at start: "Failed to allocate manager object".
SYSTEMD_RUN_OPTS = ("--cap-add", "SYS_ADMIN", "--security-opt", "seccomp=unconfined", "--cgroupns", "host",
                    "-v", "/sys/fs/cgroup:/sys/fs/cgroup:rw", "--tmpfs", "/run", "--tmpfs", "/run/lock")


@pytest.fixture
def machine(systemd_image: str) -> Iterator[tuple[Machine, int]]:
    if os.geteuid() != 0:
        pytest.fail("a container with systemd as PID 1 needs root")
    port, label = free_port(), f"dwcheck=systemd{os.getpid()}"
    try:
        cid = sh(["docker", "run", "-d", *SYSTEMD_RUN_OPTS, "-p", f"127.0.0.1:{port}:7447", "--label", label,
                  systemd_image]).stdout.strip()
        yield Machine(cid), port
    finally:
        for cid in sh(["docker", "ps", "-aq", "--filter", f"label={label}"]).stdout.split():
            sh(["docker", "rm", "-f", cid], check=False)


def test_units_run_a_run_under_systemd_and_it_equals_a_single_process_run(
        machine: tuple[Machine, int], reference: Reference, tmp_path: Path) -> None:
    m, port = machine
    try:
        _run_under_systemd(m, port, reference, tmp_path)
    except AssertionError as e:
        tails = "\n".join(f"--- journal of {u}:\n" + "\n".join(m.journal(u).splitlines()[-15:])
                          for u in (ROUTER, MASTER, WORKER))
        raise AssertionError(f"{e}\n{tails}") from e


def _run_under_systemd(m: Machine, port: int, reference: Reference, tmp_path: Path) -> None:
    t0 = time.monotonic()

    def booted() -> str | None:
        state = m("systemctl", "is-system-running", check=False).stdout.strip()
        return state if state in ("running", "degraded") else None

    state = wait_until("systemd in the container to finish booting", booted, 120, 0.5)
    assert m("cat", "/proc/1/comm").stdout.strip() == "systemd"
    failed = m("systemctl", "list-units", "--failed", "--plain", "--no-legend").stdout.strip()
    assert state == "running", f"systemd is {state}; failed units:\n{failed}"
    log(f"systemd: booted in the container ({time.monotonic() - t0:.1f} s), {ROUTER}, {MASTER}, {WORKER} started")

    first = wait_until("a status answer with the worker",
                       lambda: (s if (s := status(port)) and int(s["workers_alive"]) >= 1 else None), 240)
    log(f"systemd: status from the host: generation {first['generation']}, workers {first['workers_alive']}")
    master = m.unit(MASTER)
    owner = m("ps", "-o", "user=", "-p", master["MainPID"]).stdout.strip()
    assert owner == "demewalk", f"the master runs as {owner!r}, not the unit's User=demewalk"

    log(f"systemd: kill -9 {WORKER}; its Restart=always starts it again")
    m("systemctl", "kill", "--signal=KILL", WORKER)
    wait_until("the worker unit restarted", lambda: (
        True if (u := m.unit(WORKER))["ActiveState"] == "active" and int(u["NRestarts"]) >= 1 else None), 60, 0.5)

    def mid_generation() -> dict[str, object] | None:
        u = m.unit(MASTER)
        assert u["ActiveState"] == "active", (u, m.journal(MASTER)[-2000:])
        return mid_run(status(port))

    mid = wait_until("the master mid-run (generation 1 or later, jobs in flight)", mid_generation, 600, 0.5)
    log(f"systemd: systemctl stop the master mid-generation ({mid['generation']}, {mid['jobs_in_flight']} in flight)")
    m("systemctl", "stop", MASTER, timeout=120)
    stopped = m.unit(MASTER)
    # SIGTERM is the master's clean stop (143), which the unit counts as success (SuccessExitStatus=143).
    assert (stopped["ActiveState"], stopped["Result"], stopped["ExecMainStatus"]) == ("inactive", "success", "143"), \
        stopped
    m("systemctl", "start", MASTER)

    def ended() -> dict[str, str] | None:
        u = m.unit(MASTER)
        assert u["ActiveState"] != "failed", (u, m.journal(MASTER)[-2000:])
        return u if u["ActiveState"] == "inactive" else None

    end = wait_until("the master unit to end the run", ended, 900, 2)
    assert (end["Result"], end["ExecMainStatus"]) == ("success", "0"), end
    journal = m.journal(MASTER)
    assert "run the same command again to resume" in journal, journal[-2000:]
    assert re.search(rf"generation [1-9]\d*, target {GENERATIONS}", journal), f"it did not resume:\n{journal[-2000:]}"
    assert m.unit(ROUTER)["ActiveState"] == "active" and m.unit(WORKER)["ActiveState"] == "active"
    log(f"systemd: the master unit ended the run ({time.monotonic() - t0:.0f} s since boot)")

    # StateDirectory=demewalk: the database is the unit user's, in /var/lib/demewalk.
    assert m("stat", "-c", "%U", "/var/lib/demewalk/demewalk.db").stdout.strip() == "demewalk"
    out = tmp_path / "state"
    out.mkdir()
    sh(["docker", "cp", f"{m.cid}:/var/lib/demewalk/.", str(out)])
    assert_same_history(out / "demewalk.db", reference.wait())
    log(f"systemd: the unit's run equals the single-process run ({time.monotonic() - t0:.0f} s in all)")
