"""deploy/compose/compose.yaml, for real: a router, a master with its database on a volume and two
workers run a short run to the end while a worker container is killed and the master container is
stopped mid-generation; the stored history equals a single-process run's, and it outlives `down`.

The cluster scenario runs once with Compose v1 and once with Compose v2: v1 is `docker-compose`
(Debian 12's 1.29), v2 is `docker compose`, installed or fetched into build/compose-v2 by
deploy/get-compose-v2.sh. A check fails when either is missing. Needs the image
(deploy/build-image.sh) and a Docker daemon (deploy/start-dockerd.sh).
"""

from __future__ import annotations

import dataclasses
import os
import shlex
import shutil
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import yaml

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

COMPOSE_DIR = ROOT / "deploy" / "compose"
CHECKS = ROOT / "deploy" / "checks"
IMAGE = "demewalk:latest"
OTHER_IMAGE = "demewalk:other-version"


#: Where deploy/get-compose-v2.sh puts Compose v2: a Docker client config whose cli-plugins/ has it.
COMPOSE_V2_CONFIG = ROOT / "build" / "compose-v2" / "docker"


@dataclass(frozen=True)
class Compose:
    """One Compose command line and the environment it needs."""

    argv: tuple[str, ...]
    env: dict[str, str] = field(default_factory=dict)
    major: str = ""

    def version(self) -> str | None:
        out = subprocess.run([*self.argv, "version", "--short"], capture_output=True, text=True,
                             env={**os.environ, **self.env})
        return out.stdout.strip() if out.returncode == 0 else None


def composes() -> dict[str, Compose]:
    """The installed Compose of each major version ("v1", "v2"), first found first: `docker-compose`,
    `docker compose`, then deploy/get-compose-v2.sh's plugin."""
    found: dict[str, Compose] = {}
    candidates = [Compose(("docker-compose",)), Compose(("docker", "compose")),
                  Compose(("docker", "compose"), {"DOCKER_CONFIG": str(COMPOSE_V2_CONFIG)})]
    for c in candidates:
        if shutil.which(c.argv[0]) and (v := c.version()):
            major = f"v{v.split('.')[0]}"
            found.setdefault(major, dataclasses.replace(c, major=major))
    return found


@pytest.fixture(scope="module", params=["v1", "v2"])
def compose(request: pytest.FixtureRequest) -> Compose:
    got = composes().get(request.param)
    if got is None:
        hint = "apt-get install docker-compose" if request.param == "v1" else "deploy/get-compose-v2.sh"
        pytest.fail(f"no Compose {request.param} installed ({hint})")
    where = "".join(f"{k}={v} " for k, v in got.env.items())
    log(f"compose {request.param}: {where}{shlex.join(got.argv)} {got.version()}")
    return got


class Cluster:
    """One compose project (its own name, port and volume), driven with the compose command."""

    def __init__(self, compose: Compose, project: str, port: int, *overrides: Path) -> None:
        self.project, self.port = project, port
        files = [COMPOSE_DIR / "compose.yaml", *overrides]
        self.base = [*compose.argv, "-p", project, *[a for f in files for a in ("-f", str(f))]]
        self.env = {**compose.env, "DEMEWALK_PORT": str(port), "DW_CHECK_GENERATIONS": str(GENERATIONS)}
        self.volume = f"{project}_demewalk-data"

    def __call__(self, *args: str, timeout: float = 300, check: bool = True) -> subprocess.CompletedProcess[str]:
        return sh([*self.base, *args], timeout=timeout, check=check, env=self.env)

    def ids(self, service: str) -> list[str]:
        return self("ps", "-q", service).stdout.split()

    def state(self, cid: str) -> tuple[str, int]:
        st, code = sh(["docker", "inspect", "-f", "{{.State.Status}} {{.State.ExitCode}}", cid]).stdout.split()
        return st, int(code)


@pytest.fixture
def image() -> str:
    if sh(["docker", "image", "inspect", IMAGE], check=False).returncode != 0:
        pytest.fail(f"no image {IMAGE}: run deploy/build-image.sh first (make deploy-check does)")
    return IMAGE


@pytest.fixture
def other_image(image: str) -> str:
    sh(["docker", "build", "-q", "-t", OTHER_IMAGE, "-f", str(CHECKS / "other-version.Dockerfile"), str(CHECKS)],
       env={"DOCKER_BUILDKIT": "0"})
    return OTHER_IMAGE


@pytest.fixture
def cluster(image: str, compose: Compose) -> Iterator[Cluster]:
    c = Cluster(compose, f"dwcheck{os.getpid()}{compose.major}", free_port(), CHECKS / "compose.check.yaml")
    try:
        yield c
    finally:
        for cid in sh(["docker", "ps", "-aq", "--filter", f"label=dwcheck={c.project}"]).stdout.split():
            sh(["docker", "rm", "-f", cid], check=False)
        c("down", "-v", "--remove-orphans", check=False, timeout=120)


def test_compose_files_agree_with_the_check_config() -> None:
    (doc,) = yaml.safe_load_all((CHECKS / "compose.check.yaml").read_text())
    argv = doc["services"]["master"]["command"]
    assert tuple(argv[i + 1] for i, a in enumerate(argv) if a == "--set") == CHECK_SETS


def test_compose_config_parses_with_both_compose_versions(compose: Compose) -> None:
    for files in (["compose.yaml"], ["compose.yaml", "../checks/compose.check.yaml"],
                  ["compose.yaml", "../checks/compose.readonly.yaml"]):
        argv = [*compose.argv, *[a for f in files for a in ("-f", str(COMPOSE_DIR / f))], "config", "-q"]
        out = sh(argv, check=False, env=compose.env)
        assert out.returncode == 0 and out.stderr.strip() == "", f"{shlex.join(argv)}: {out.stderr}"


def test_compose_run_survives_kills_and_equals_a_single_process_run(cluster: Cluster, reference: Reference,
                                                                    tmp_path: Path) -> None:
    t0 = time.monotonic()
    log(f"compose: up, project {cluster.project}, router on host port {cluster.port}")
    cluster("up", "-d", "--scale", "worker=2", timeout=180)
    (master,) = cluster.ids("master")
    workers = cluster.ids("worker")
    assert len(workers) == 2, workers

    # The host asks the master through the published router port.
    first = wait_until("a status answer with the workers",
                       lambda: (s if (s := status(cluster.port)) and int(s["workers_alive"]) >= 2 else None), 240)
    log(f"compose: status from the host: generation {first['generation']}, workers {first['workers_alive']}")

    log("compose: kill -9 a worker container, start it again")
    sh(["docker", "kill", workers[0]])
    sh(["docker", "start", workers[0]], check=False)  # the restart policy may have done it already
    assert cluster.state(workers[0])[0] == "running"

    def mid_generation() -> dict[str, object] | None:
        st, code = cluster.state(master)
        assert st in ("running", "restarting") or code == 0, sh(["docker", "logs", master]).stderr[-2000:]
        return mid_run(status(cluster.port))

    mid = wait_until("the master mid-run (generation 1 or later, jobs in flight)", mid_generation, 600, 0.5)
    log(f"compose: stop the master mid-generation ({mid['generation']}, {mid['jobs_in_flight']} in flight)")
    cluster("stop", "master", timeout=120)
    stopped = cluster.state(master)
    assert stopped == ("exited", 143), f"SIGTERM is a clean stop: exit code 143, not {stopped}"
    cluster("start", "master")

    def done() -> bool | None:
        st, code = cluster.state(master)
        assert st != "exited" or code == 0, f"the master exited {code}:\n{sh(['docker', 'logs', master]).stderr}"
        return True if st == "exited" else None

    wait_until("the master to end the run", done, 900, 2)
    log(f"compose: the run ended ({time.monotonic() - t0:.0f} s since up); down, the volume kept")
    cluster("down", timeout=120)
    assert sh(["docker", "volume", "inspect", cluster.volume], check=False).returncode == 0, "volume gone"

    # The run, read back from the volume alone, after the cluster is gone.
    out = tmp_path / "volume"
    out.mkdir()
    sh(["docker", "run", "--rm", "-v", f"{cluster.volume}:/data:ro", "-v", f"{out}:/out", "--entrypoint",
        "cp", IMAGE, "-a", "/data/.", "/out/"])
    ref_db = reference.wait()
    assert_same_history(out / "demewalk.db", ref_db)
    log(f"compose: the volume's run equals the single-process run ({time.monotonic() - t0:.0f} s in all)")


def test_master_refuses_a_missing_or_read_only_volume(image: str, compose: Compose) -> None:
    # Without the volume: the run would vanish with the container.
    out = sh(["docker", "run", "--rm", image, "master", "--db", "/data/demewalk.db",
              "--connect", "tcp/router:7447"], check=False, timeout=60)
    assert out.returncode == 2 and out.stdout == "", (out.returncode, out.stdout)
    (line,) = out.stderr.splitlines()
    assert "/data is not a mounted volume" in line, line

    # compose.yaml with the volume read-only: one line, and nothing written to the volume.
    c = Cluster(compose, f"dwcheckro{os.getpid()}{compose.major}", free_port(), CHECKS / "compose.readonly.yaml")
    try:
        got = c("run", "--rm", "--no-deps", "master", check=False, timeout=120)
        assert got.returncode == 2, (got.returncode, got.stdout, got.stderr)
        lines = [ln for ln in got.stderr.splitlines() if ln.startswith("demewalk:")]
        assert lines and "/data is read-only" in lines[0], got.stderr
        ls = sh(["docker", "run", "--rm", "-v", f"{c.volume}:/data:ro", "--entrypoint", "ls", image, "-A", "/data"])
        assert ls.stdout.strip() == "", f"the read-only start left {ls.stdout!r}"
    finally:
        c("down", "-v", check=False, timeout=120)


@pytest.mark.skipif(os.environ.get("DW_CHECK_OTHER_VERSION") != "1",
                    reason="opt-in (DW_CHECK_OTHER_VERSION=1): it builds a second image")
def test_a_worker_of_another_version_is_refused_and_the_run_goes_on(cluster: Cluster, other_image: str,
                                                                    reference: Reference, tmp_path: Path) -> None:
    """A worker whose robot file differs (another version's image) reports the run's jobs as ones
    it cannot evaluate: the master says so in one line, leases it no more jobs, and the run ends
    with the history of a run without it."""
    cluster("up", "-d", "--scale", "worker=2", timeout=180)
    (master,) = cluster.ids("master")
    sh(["docker", "run", "-d", "--network", f"{cluster.project}_default", "--label", f"dwcheck={cluster.project}",
        other_image, "worker", "--connect", "tcp/router:7447", "--processes", "1"])

    def done() -> bool | None:
        st, code = cluster.state(master)
        assert st != "exited" or code == 0, f"the master exited {code}"
        return True if st == "exited" else None

    wait_until("the master to end the run", done, 900, 2)
    said = [ln for ln in sh(["docker", "logs", master]).stderr.splitlines() if "robot" in ln or "refus" in ln]
    assert len(said) == 1 and "cannot evaluate run main and gets none of its jobs" in said[0], said
    out = tmp_path / "volume"
    out.mkdir()
    sh(["docker", "cp", f"{master}:/data/.", str(out)])
    assert_same_history(out / "demewalk.db", reference.wait())
