"""`make clean` removes what the build made and keeps every run: archives and databases."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(shutil.which("make") is None, reason="needs make")
def test_clean_keeps_run_archives_and_databases(tmp_path: Path) -> None:
    # The real Makefile, run in a copy of the checkout's layout: the checkout itself is left alone.
    shutil.copy(ROOT / "Makefile", tmp_path / "Makefile")
    runs = tmp_path / "runs"
    kept = [runs / n for n in ("ladder-r6.dwa", "README.md", "ladder-d1.db", "ladder-d1.db-wal", "demo.db",
                               "control.sqlite")]
    gone = [tmp_path / ".venv" / "bin" / "python", tmp_path / "build" / "wheelhouse" / "x.whl",
            tmp_path / ".pytest_cache" / "v", runs / "demo-fig6.png", runs / "demo-report" / "index.html"]
    for f in kept + gone:
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_bytes(b"x")
    out = subprocess.run(["make", "-s", "clean"], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert [f for f in kept if not f.is_file()] == []
    assert [f for f in gone if f.exists()] == []
