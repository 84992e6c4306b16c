"""The master's disk: a filesystem that fills during a run, and a file damaged on disk.

The run is the real `demewalk master` (a process) with one fake-evaluating worker process over
loopback; the reference is an undisturbed single-process run of the same config and seed.
"""

from __future__ import annotations

import os
import random
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from demewalk.common.zconf import free_port, loopback_endpoint
from demewalk.master.store import Store, StoreError
from tests.cluster_helpers import cheap_config, fake_reference, tables
from tests.fake_eval import WorkerProcs
from tests.helpers import require

ROOT = Path(__file__).resolve().parents[1]
GENERATIONS = 6
MB = 1024 * 1024


def _master(db: Path, cfg_file: Path, port: int, generations: int = GENERATIONS) -> list[str]:
    return [sys.executable, "-m", "demewalk.master.cli", "master", "--db", str(db), "--config", str(cfg_file),
            "--listen", loopback_endpoint(port), "--generations", str(generations)]


def _mount_reason() -> str | None:
    if sys.platform != "linux" or os.geteuid() != 0 or shutil.which("mount") is None:
        return "a size-limited tmpfs needs Linux, root and mount"
    return None


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 16 MB tmpfs mounted for this test, unmounted afterwards whatever happens."""
    # Skipped only off CI (tests/helpers.py require): CI runs as root on Linux, so there a tmpfs
    # that cannot be mounted is a failure, not a silent skip.
    why = _mount_reason()
    require(why is None, f"a size-limited tmpfs ({why})")
    mnt = tmp_path / "disk"
    mnt.mkdir()
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m", "demewalk-test", str(mnt)], capture_output=True,
                          text=True)
    require(made.returncode == 0, f"a tmpfs mount (mount said: {made.stderr.strip()})")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_a_full_disk_stops_the_master_with_one_line_and_the_same_command_resumes(small_disk: Path,
                                                                                   tmp_path: Path) -> None:
    ref = tmp_path / "reference.db"
    fake_reference(ref, cheap_config(), GENERATIONS)
    reference = tables(ref)
    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(cheap_config().canonical_json())
    # Ballast leaves about 1.5 MB: the run's file and its write-ahead log outgrow that in a few
    # generations (the whole run's file is about 2.4 MB; results are committed in groups, so its
    # write-ahead log stays small).
    ballast = small_disk / "ballast"
    ballast.write_bytes(b"\0" * (16 * MB - 3 * MB // 2))
    db = small_disk / "run.db"
    port = free_port()
    cmd = _master(db, cfg_file, port)
    with WorkerProcs() as workers:
        workers.start(loopback_endpoint(port), 0.0)
        full = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert full.returncode == 2, full.stderr[-3000:]
        assert "Traceback" not in full.stderr
        lines = [ln for ln in full.stderr.splitlines() if ln.startswith("demewalk master:")]
        assert len(lines) == 1, full.stderr[-3000:]
        assert str(db) in lines[0] and "disk is full" in lines[0], lines[0]

        # What was committed before the disk filled is there, and is what the undisturbed run has.
        stopped = tables(db)
        with Store(db, create=False) as s:
            assert 0 < s.run_by_name("main").generation < GENERATIONS, "the disk filled mid-run"
        assert stopped["evaluations"], "results were committed before the disk filled"
        for name in ("evaluations", "individuals", "genomes", "deme_stats", "migrations", "invasions"):
            assert set(stopped[name]) <= set(reference[name]), f"{name}: a committed row differs from the reference"

        ballast.unlink()  # space freed: the same command finishes the run
        resumed = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert resumed.returncode == 0, resumed.stderr[-3000:]
    got = tables(db)
    for name in reference:
        assert got[name] == reference[name], f"table {name} differs from the uninterrupted run"


def _damage(db: Path, offset: int, n: int, seed: int) -> None:
    """Overwrite n bytes of the file at offset with seeded random bytes."""
    with db.open("r+b") as fh:
        fh.seek(offset)
        fh.write(random.Random(seed).randbytes(n))


@pytest.fixture(scope="module")
def stored_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished 3-generation run, its write-ahead log checkpointed into the file."""
    db = tmp_path_factory.mktemp("damage") / "run.db"
    fake_reference(db, cheap_config(), 3)
    assert not db.with_name(db.name + "-wal").exists() or db.with_name(db.name + "-wal").stat().st_size == 0
    return db


def test_a_file_damaged_in_its_middle_is_refused_on_resume(stored_run: Path, tmp_path: Path) -> None:
    db = tmp_path / "damaged.db"
    shutil.copy(stored_run, db)
    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(cheap_config().canonical_json())
    size = db.stat().st_size
    _damage(db, size // 2 // 4096 * 4096, 4 * 4096, seed=1)
    # The target is the stored generation: resumed without a check, it would end at once with exit 0.
    out = subprocess.run(_master(db, cfg_file, free_port(), generations=3), cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 2, out.stdout[-2000:] + out.stderr[-2000:]
    assert "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and str(db) in lines[0] and "damaged" in lines[0], out.stderr


@pytest.mark.parametrize("where", [0.3, 0.5, 0.7, 0.9])
def test_damaged_pages_anywhere_fail_the_integrity_check(stored_run: Path, tmp_path: Path, where: float) -> None:
    db = tmp_path / "damaged.db"
    shutil.copy(stored_run, db)
    with Store(db, create=False) as s:
        s.check_integrity()  # the undamaged copy passes
    _damage(db, int(db.stat().st_size * where) // 4096 * 4096, 2 * 4096, seed=int(where * 10))
    with pytest.raises(StoreError, match="damaged"), Store(db, create=False) as s:
        s.check_integrity()


def test_a_second_store_on_an_open_file_leaves_its_commits_visible_to_other_processes(tmp_path: Path) -> None:
    """Opening and closing a Store on a file this process already writes must not drop SQLite's locks.

    (Its header was read and closed by Python: POSIX then released every lock of the process on the
    file, and another process read the file without the writer's log, as if nothing had been committed.)
    """
    from demewalk.common.genome import GenomeLayout
    from demewalk.master.engine import start_run

    db = tmp_path / "two.db"
    cfg = cheap_config()
    layout = GenomeLayout.from_config(cfg.trajectory, cfg.network)
    count = [sys.executable, "-c", f"import sqlite3; print(sqlite3.connect({str(db)!r}).execute("
             "'SELECT count(*) FROM runs').fetchone()[0])"]
    def seen() -> str:
        return subprocess.run(count, capture_output=True, text=True, check=True).stdout.strip()

    with Store(db) as writer:
        start_run(writer, cfg, layout, "a")
        with Store(db, create=False) as reader:  # as a live master's best-genome queryable opens one
            start_run(writer, cfg, layout, "b")
            assert seen() == "2", "another process sees the commit made while the second Store is open"
            assert len(reader.runs()) == 2
        start_run(writer, cfg, layout, "c")
        assert seen() == "3", "another process sees the commit made after the second Store closed"
