"""deploy/slurm/demewalk.sbatch, for real: slurmctld and slurmd on this machine (a generated
one-node slurm.conf, its own ports and directories), the batch script submitted and waited for, its
run equal to a single-process run's; a job cancelled mid-run (scancel: SIGTERM) and submitted
again resumes and ends identical; a database directory missing or read-only is refused.

Needs Slurm's daemons and clients (Debian: slurm-wlm) and root (slurmd starts the job's steps).
"""

from __future__ import annotations

import contextlib
import os
import re
import socket
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from deploy.checks.support import (
    CHECK_SETS,
    DEMEWALK,
    GENERATIONS,
    ROOT,
    Reference,
    assert_same_history,
    free_port,
    have,
    log,
    mid_run,
    sh,
    status,
    wait_until,
)

SBATCH = ROOT / "deploy" / "slurm" / "demewalk.sbatch"


@dataclass
class Slurm:
    """A one-node Slurm of our own: every client command is given its slurm.conf."""

    conf: Path
    dir: Path

    def env(self, **extra: str) -> dict[str, str]:
        return {"SLURM_CONF": str(self.conf), **extra}

    def __call__(self, *argv: str, check: bool = True, **env: str) -> subprocess.CompletedProcess[str]:
        return sh(list(argv), env=self.env(**env), check=check, timeout=60, cwd=ROOT)

    def submit(self, name: str, port: int, db: Path, generations: int = GENERATIONS) -> int:
        out = self("sbatch", "--parsable", "--nodes=1", f"--job-name={name}", f"--output={self.dir}/{name}-%j.out",
                   str(SBATCH), DEMEWALK=DEMEWALK, DEMEWALK_DB=str(db), DEMEWALK_PORT=str(port),
                   DEMEWALK_GENERATIONS=str(generations),
                   DEMEWALK_MASTER_ARGS=" ".join(f"--set {s}" for s in CHECK_SETS))
        return int(out.stdout.strip().split(";")[0])

    def job(self, job: int) -> dict[str, str]:
        text = self("scontrol", "show", "job", str(job)).stdout
        return dict(re.findall(r"(\w+)=(\S+)", text))

    def wait_ended(self, job: int, timeout_s: float) -> dict[str, str]:
        ended = ("COMPLETED", "FAILED", "CANCELLED", "TIMEOUT", "NODE_FAIL", "OUT_OF_MEMORY")
        return wait_until(f"job {job} to end",
                          lambda: (j if (j := self.job(job))["JobState"] in ended else None), timeout_s, 2)

    def output(self, name: str, job: int) -> str:
        return (self.dir / f"{name}-{job}.out").read_text()


def _conf(d: Path) -> str:
    host = socket.gethostname().split(".")[0]
    cpus = os.cpu_count() or 1
    return "\n".join([
        "ClusterName=dwcheck", f"SlurmctldHost={host}",
        f"SlurmctldPort={free_port()}", f"SlurmdPort={free_port()}",
        # One machine, one user (root): no munge to set up.
        "AuthType=auth/none", "CredType=cred/none", "SlurmUser=root", "SlurmdUser=root",
        "ProctrackType=proctrack/linuxproc", "TaskPlugin=task/none", "MpiDefault=none",
        "SwitchType=switch/none", "SelectType=select/cons_tres", "SelectTypeParameters=CR_CPU",
        "JobCompType=jobcomp/none", "AccountingStorageType=accounting_storage/none",
        "JobAcctGatherType=jobacct_gather/none", "ReturnToService=2", "MinJobAge=600",
        # scancel sends SIGTERM, then SIGKILL after KillWait: the master's clean stop needs a few s.
        "KillWait=30",
        f"StateSaveLocation={d}/state", f"SlurmdSpoolDir={d}/spool",
        f"SlurmctldPidFile={d}/slurmctld.pid", f"SlurmdPidFile={d}/slurmd.pid",
        f"SlurmctldLogFile={d}/slurmctld.log", f"SlurmdLogFile={d}/slurmd.log",
        f"NodeName={host} CPUs={cpus} State=UNKNOWN",
        f"PartitionName=check Nodes={host} Default=YES MaxTime=INFINITE State=UP",
        "",
    ])


@pytest.fixture(scope="module")
def slurm(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Slurm]:
    missing = have("slurmctld", "slurmd", "sbatch", "scontrol", "scancel")
    if missing:
        pytest.fail(f"Slurm is not installed ({', '.join(missing)}): apt-get install slurm-wlm")
    if os.geteuid() != 0:
        pytest.fail("slurmd must run as root to start the job's steps")
    d = tmp_path_factory.mktemp("slurm")
    (d / "state").mkdir()
    (d / "spool").mkdir()
    conf = d / "slurm.conf"
    conf.write_text(_conf(d))
    s = Slurm(conf, d)
    t0 = time.monotonic()
    try:
        s("slurmctld", "-f", str(conf))  # each daemonizes; the pid files name them
        s("slurmd", "-f", str(conf))
        wait_until("the node to be idle",
                   lambda: True if "idle" in s("sinfo", "-h", "-o", "%t", check=False).stdout else None, 60, 0.5)
        log(f"slurm: slurmctld and slurmd up in {time.monotonic() - t0:.1f} s ({conf})")
        yield s
    finally:
        for name in ("slurmd", "slurmctld"):
            pid_file = d / f"{name}.pid"
            if pid_file.is_file():
                with contextlib.suppress(ProcessLookupError, ValueError):
                    os.kill(int(pid_file.read_text().split()[0]), 15)


def test_batch_job_runs_to_the_end_and_a_cancelled_one_resumes_identical(slurm: Slurm, reference: Reference,
                                                                         tmp_path: Path) -> None:
    t0 = time.monotonic()
    # 1. A whole run in one job.
    port = free_port()
    data = tmp_path / "data"
    data.mkdir()
    job = slurm.submit("whole", port, data / "whole.db")
    log(f"slurm: job {job} submitted (router port {port})")
    seen = wait_until("a status answer from the job's master", lambda: status(port), 300)
    log(f"slurm: status from the host: generation {seen['generation']}, workers {seen['workers_alive']}")
    info = slurm.wait_ended(job, 900)
    assert (info["JobState"], info["ExitCode"]) == ("COMPLETED", "0:0"), (info, slurm.output("whole", job))
    log(f"slurm: job {job} completed ({time.monotonic() - t0:.0f} s)")

    # 2. A job cancelled mid-generation, then the same submission again.
    port = free_port()
    job = slurm.submit("resumed", port, data / "resumed.db")
    wait_until("job's master mid-run (generation 1 or later, jobs in flight)", lambda: mid_run(status(port)), 600, 0.5)
    slurm("scancel", str(job))
    info = slurm.wait_ended(job, 120)
    assert info["JobState"] == "CANCELLED", info
    text = slurm.output("resumed", job)
    # The master's step took the SIGTERM as a clean stop (exit code 143), its results committed.
    assert "run the same command again to resume" in text and "Exited with exit code 143" in text, text
    log(f"slurm: job {job} cancelled mid-run; resubmitted")
    job = slurm.submit("resumed", port, data / "resumed.db")
    info = slurm.wait_ended(job, 900)
    assert (info["JobState"], info["ExitCode"]) == ("COMPLETED", "0:0"), (info, slurm.output("resumed", job))
    text = slurm.output("resumed", job)
    assert re.search(rf"generation [1-9]\d*, target {GENERATIONS}", text), f"it did not resume:\n{text}"

    ref_db = reference.wait()
    assert_same_history(data / "whole.db", ref_db)
    assert_same_history(data / "resumed.db", ref_db)
    log(f"slurm: both jobs' runs equal the single-process run ({time.monotonic() - t0:.0f} s in all)")


def test_a_missing_or_read_only_database_directory_is_refused(slurm: Slurm, tmp_path: Path) -> None:
    missing = tmp_path / "not-mounted" / "run.db"
    job = slurm.submit("missing", free_port(), missing)
    info = slurm.wait_ended(job, 120)
    assert info["JobState"] == "FAILED" and info["ExitCode"] == "2:0", info
    assert slurm.output("missing", job).strip().splitlines() == [
        f"demewalk.sbatch: {missing.parent} does not exist (is its filesystem mounted on "
        f"{socket.gethostname().split('.')[0]}?); nothing started"]
    assert not missing.parent.exists()

    ro = tmp_path / "ro"
    ro.mkdir()
    subprocess.run(["mount", "--bind", str(ro), str(ro)], check=True)
    try:
        subprocess.run(["mount", "-o", "remount,bind,ro", str(ro)], check=True)
        job = slurm.submit("readonly", free_port(), ro / "run.db")
        info = slurm.wait_ended(job, 120)
        assert info["JobState"] == "FAILED" and info["ExitCode"] == "2:0", info
        (line,) = slurm.output("readonly", job).strip().splitlines()
        assert line == f"demewalk.sbatch: {ro} is not writable (read-only?); nothing started", line
    finally:
        subprocess.run(["umount", str(ro)], check=False)
    assert list(ro.iterdir()) == []
