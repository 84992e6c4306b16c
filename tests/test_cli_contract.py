"""The bad-input contract through the real `demewalk` entry point: one clear line on stderr, exit code 2.

Every case the README lists, and a bad argument of each command. A representative case of each
command family (IN_A_PROCESS) runs in a subprocess of the installed console script (the module's
entry point where the script is not installed): the real process path, its imports, exit code and
stderr. The others run through the same entry, demewalk.master.cli.main(argv), in this process
(a subprocess each cost a second of imports): its stdout and stderr captured at the file
descriptors (what C code writes too), every log record and warning it emits counted as a line of
stderr (in a process of its own they would print there), and any exception escaping main() a
failure with its traceback, as the process would have printed it. Cases that name a file to
write also check that nothing was created.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import traceback
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest

from demewalk.common.config import RunConfig, apply_overrides
from demewalk.common.genome import GenomeLayout
from demewalk.master.cli import main
from demewalk.master.engine import start_run
from demewalk.master.store import Store

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = Path(sys.executable).parent / "demewalk"
ENTRY = [str(SCRIPT)] if SCRIPT.is_file() else [sys.executable, "-m", "demewalk.master.cli"]


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("bad")
    (d / "text.db").write_text("not a database\n")
    con = sqlite3.connect(d / "newer.db")
    con.execute("create table demewalk_meta (key text primary key, value text)")
    con.execute("insert into demewalk_meta values ('schema_version', '99')")
    con.commit()
    con.close()
    con = sqlite3.connect(d / "birds.db")
    con.execute("create table birds (name text)")
    con.commit()
    con.close()
    cfg = RunConfig()
    with Store(d / "fresh.db") as store:
        start_run(store, cfg, GenomeLayout.from_config(cfg.trajectory, cfg.network), "main")
    with Store(d / "two.db") as store:
        for name in ("main", "other"):
            start_run(store, cfg, GenomeLayout.from_config(cfg.trajectory, cfg.network), name)
    np.zeros(7, dtype="<f4").tofile(d / "short.f32")
    (d / "cfg.json").write_text('{"pneumatics": {"hip_pitch": {"bore_m": -0.01}}}')
    (d / "notes.dwa").write_text("an archive? no\n")
    (d / "bad.json5").write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7447"] \n')
    # Robot files: runs stored with a copy of the robot that is then altered or removed, and a
    # config that names the shipped robot's digest for an altered copy.
    for name in ("altered", "gone"):
        shutil.copy(cfg.world.urdf, d / f"{name}.urdf")
        robot_cfg = apply_overrides(cfg, [f"world.urdf_path={d / name}.urdf"])
        with Store(d / f"{name}-robot.db") as store:
            start_run(store, robot_cfg, GenomeLayout.from_config(cfg.trajectory, cfg.network), "main")
    altered = d / "altered.urdf"
    altered.write_text(altered.read_text().replace('value="21.0000"', 'value="22.0000"'))
    (d / "gone.urdf").unlink()
    (d / "robot.json").write_text(json.dumps({"world": {"urdf_path": "altered.urdf", "urdf_sha256": SHIPPED}}))
    return d


#: The digest of the shipped robot, named by the default config.
SHIPPED = RunConfig().world.urdf_sha256
NOT_THE_ONE = "'altered.urdf' (world.urdf_path) is not the one this config was made with"

# (argv, a fragment the one line must hold, a file that must not exist afterwards or None)
CASES: list[tuple[tuple[str, ...], str, str | None]] = [
    # The README's list.
    (("config", "--set", "world.nonsense=1"), "unknown config key 'world.nonsense'", None),
    (("config", "--config", "cfg.json"), "bore_m", None),
    (("config", "--set", "world.control_dt_s=0.0037"), "not a whole multiple of the physics step", None),
    (("config", "--set", "evolution.thresholds=[1,2]"), "thresholds has 2 values", None),
    (("evaluate", "--genome", "short.f32", "--deme", "0"), "expected", None),
    (("plot", "newer.db"), "newer than this demewalk", None),
    (("plot", "text.db"), "is not a SQLite database", None),
    (("plot", "birds.db"), "not a demewalk store", None),
    (("run", "--db", "text.db", "--generations", "1", "--single-process"), "is not a SQLite database", None),
    # A robot file that is missing, or altered (not of the config's world.urdf_sha256), for every
    # command that loads the robot; the worker's own robot is the shipped one (tests/test_wheel.py).
    (("config", "--set", "world.urdf_path=missing.urdf"), "URDF file 'missing.urdf' does not exist", None),
    (("config", "--config", "robot.json"), NOT_THE_ONE, None),
    (("config", "--set", "world.urdf_path=altered.urdf", "--set", f"world.urdf_sha256={SHIPPED}"), NOT_THE_ONE, None),
    (("evaluate", "--genome", "zero", "--deme", "0", "--set", "world.urdf_path=missing.urdf"), "missing.urdf", None),
    (("evaluate", "--genome", "zero", "--deme", "0", "--config", "robot.json"), NOT_THE_ONE, None),
    (("run", "--db", "new.db", "--single-process", "--set", "world.urdf_path=missing.urdf"), "missing.urdf",
     "new.db"),
    (("run", "--db", "new.db", "--single-process", "--config", "robot.json"), NOT_THE_ONE, "new.db"),
    (("run", "--db", "altered-robot.db", "--generations", "1", "--single-process"), "altered.urdf' (world", None),
    (("run", "--db", "altered-robot.db", "--generations", "1", "--processes", "1"), "altered.urdf' (world", None),
    (("run", "--db", "gone-robot.db", "--generations", "1"), "gone.urdf' does not exist", None),
    # A bad argument of each command.
    (("nonsense",), "invalid choice", None),
    (("bench", "sim", "--seconds", "-1"), "not above zero", None),
    (("run", "--db", "new.db", "--processes", "-1"), "is negative", "new.db"),
    (("run", "--db", "new.db", "--from-archive", "notes.dwa"), "not a demewalk run archive", "new.db"),
    (("master", "--db", "m.db", "--listen", "bogus"), "bad Zenoh setting listen/endpoints", None),
    (("master", "--db", "m.db", "--spot-check", "1.5"), "not a fraction in [0, 1]", "m.db"),
    (("run", "--db", "new.db", "--spot-check", "-0.1"), "not a fraction in [0, 1]", "new.db"),
    (("run", "--db", "new.db", "--on-mismatch", "ignore"), "invalid choice", "new.db"),
    (("worker", "--connect", "bogus"), "bad Zenoh setting connect/endpoints", None),
    (("router", "--listen", "bogus"), "bad Zenoh setting listen/endpoints", None),
    # A Zenoh config file with a JSON5 syntax error, or none, for every command that takes one.
    (("worker", "--zenoh-config", "bad.json5"), "'bad.json5' is not valid: line 1, column", None),
    (("router", "--zenoh-config", "bad.json5"), "'bad.json5' is not valid: line 1, column", None),
    (("master", "--db", "m.db", "--zenoh-config", "bad.json5"), "'bad.json5' is not valid: line 1", "m.db"),
    (("status", "--zenoh-config", "bad.json5"), "'bad.json5' is not valid: line 1, column", None),
    (("best", "--deme", "0", "--out", "b.json", "--zenoh-config", "bad.json5"), "is not valid", "b.json"),
    (("worker", "--zenoh-config", "none.json5"), "'none.json5' does not exist", None),
    (("status", "--watch", "0"), "not above zero", None),
    (("best", "--deme", "0"), "required: --out", None),
    (("balance", "check", "--trials", "0"), "not at least 1", None),
    (("evaluate", "--genome", "zero", "--deme", "99"), "outside the ladder", None),
    (("ladder-check", "--demes", "a-b"), "not a deme list", None),
    (("plot", "missing.db"), "does not exist", "missing.db"),
    (("filmstrip", "fresh.db", "--deme", "99", "--out", "s.png"), "outside the ladder", "s.png"),
    (("animate", "fresh.db", "--deme", "0", "--out", "walk.txt"), "walk.txt", "walk.txt"),
    (("replay", "fresh.db"), "", None),  # no display here, or no --deme: either way one line
    (("export", "fresh.db", "--deme", "0", "--out", "best.json"), "no stored best", "best.json"),
    (("export", "two.db", "--deme", "0", "--out", "best.json"), "holds 2 runs ('main', 'other')", "best.json"),
    (("export", "fresh.db", "--deme", "0", "--select", "5", "--generation", "3", "--out", "best.json"),
     "cannot be combined with --generation", "best.json"),
    (("report", "fresh.db", "--out", "rep"), "no completed generation", "rep"),
    (("progress", "fresh.db", "--every", "0"), "not at least 1", None),
    (("verify", "fresh.db"), "no completed generation", None),
    (("archive", "text.db", "--out", "a.dwa"), "is not a SQLite database", "a.dwa"),
    (("restore", "notes.dwa", "--db", "r.db"), "not a demewalk run archive", "r.db"),
    (("config-history", "text.db"), "is not a SQLite database", None),
    (("config-history", "fresh.db", "--supply", "cfg.json"), "bore_m", None),
    (("config-history", "fresh.db", "--supply", "robot.json"), "has no config change", None),
    (("config-history", "fresh.db", "--run", "other"), "no run named 'other'", None),
]


#: The cases that also run as real processes, one of each command family: config, a genome's
#: evaluation, a picture of a run, a run with local worker processes, a usage error, master, worker,
#: a Zenoh client, archives, export, config-history.
IN_A_PROCESS = frozenset({
    ("config", "--set", "world.nonsense=1"),
    ("evaluate", "--genome", "short.f32", "--deme", "0"),
    ("plot", "text.db"),
    ("run", "--db", "altered-robot.db", "--generations", "1", "--processes", "1"),
    ("nonsense",),
    ("master", "--db", "m.db", "--zenoh-config", "bad.json5"),
    ("worker", "--connect", "bogus"),
    ("best", "--deme", "0", "--out", "b.json", "--zenoh-config", "bad.json5"),
    ("restore", "notes.dwa", "--db", "r.db"),
    ("export", "two.db", "--deme", "0", "--out", "best.json"),
    ("config-history", "text.db"),
})


class Outcome(NamedTuple):
    returncode: int
    stderr: str


def _run(files: Path, argv: tuple[str, ...]) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*ENTRY, *argv], cwd=files, capture_output=True, text=True, timeout=120,
                          env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT), "HOME": str(files)})


class _Records(logging.Handler):
    """Every log record emitted, formatted: what a process's last-resort handler prints on stderr."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(f"log {record.levelname}: {self.format(record)}")


_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def _in_this_process(argv: tuple[str, ...], capfd: pytest.CaptureFixture[str]) -> Outcome:
    """main(argv) here, as its process would end: its exit code, and all it put on stderr (the
    captured descriptor, then the log records and warnings, then the traceback of an escaping error)."""
    records = _Records()
    handlers = {sig: signal.getsignal(sig) for sig in _SIGNALS}
    root = logging.getLogger()
    root.addHandler(records)
    old_level = root.level
    root.setLevel(logging.WARNING)  # a process's default: warnings and worse reach its stderr
    tb = ""
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.resetwarnings()
            warnings.simplefilter("default")  # Python's default filters: shown once per place
            for quiet in (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning):
                warnings.simplefilter("ignore", quiet)
            try:
                code = main(list(argv))
            except SystemExit as stop:  # the parser's usage error, or a sys.exit
                code = stop.code if isinstance(stop.code, int) else (0 if stop.code is None else 1)
            except BaseException:  # the process would have died of this, printing its traceback
                code, tb = 1, traceback.format_exc()
    finally:
        root.removeHandler(records)
        root.setLevel(old_level)
        left = [signal.Signals(sig).name for sig, h in handlers.items() if signal.getsignal(sig) is not h]
        for sig, h in handlers.items():  # its process would take them along when it ends
            signal.signal(sig, h)
    err = capfd.readouterr().err
    if left:
        tb += f"signal handlers left changed: {', '.join(left)}\n"
    extra = [*records.lines, *(f"warning: {w.category.__name__}: {w.message}" for w in caught)]
    return Outcome(code, err + "".join(f"{ln}\n" for ln in extra) + tb)


def _ok(argv: tuple[str, ...], words: str, created: str | None, res: Outcome, files: Path) -> bool:
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    return (res.returncode == 2 and len(lines) == 1 and words in lines[0] and "Traceback" not in res.stderr
            and lines[0].startswith("demewalk") and (created is None or not (files / created).exists()))


def test_every_bad_input_gets_one_line_and_exit_2(files: Path, capfd: pytest.CaptureFixture[str],
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    assert {argv for argv, _, _ in CASES} >= IN_A_PROCESS, "a process case that is no case"
    monkeypatch.chdir(files)
    monkeypatch.setenv("HOME", str(files))
    for name in [k for k in os.environ if k.startswith("ZENOH")]:
        monkeypatch.delenv(name)
    outcomes: dict[tuple[str, ...], Outcome] = {}
    with ThreadPoolExecutor(max_workers=2) as pool:  # the processes go on while the rest run here
        procs = {argv: pool.submit(_run, files, argv) for argv, _, _ in CASES if argv in IN_A_PROCESS}
        capfd.readouterr()
        for argv, _, _ in CASES:
            if argv not in IN_A_PROCESS:
                outcomes[argv] = _in_this_process(argv, capfd)
        for argv, fut in procs.items():
            res = fut.result()
            outcomes[argv] = Outcome(res.returncode, res.stderr)
    failures = []
    for argv, words, created in CASES:
        res = outcomes[argv]
        if not _ok(argv, words, created, res, files):
            where = "process" if argv in IN_A_PROCESS else "in-process"
            failures.append(f"{' '.join(argv)} ({where}) -> exit {res.returncode}, stderr {res.stderr[-400:]!r}")
    assert not failures, "\n".join(failures)


def test_the_in_process_harness_sees_what_a_process_would_print(files: Path, capfd: pytest.CaptureFixture[str],
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    # A positive control of _in_this_process: a traceback of an error escaping main, a log record,
    # a warning and a write to the stderr descriptor all reach the stderr it returns.
    monkeypatch.chdir(files)
    res = _in_this_process(("config", "--set", "trial.n_trials=3"), capfd)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 0 and len(lines) == 1 and lines[0].startswith("# digest "), res

    def noisy(argv: list[str]) -> int:
        logging.getLogger("demewalk.somewhere").warning("a warning logged")
        warnings.warn("a warning warned", UserWarning, stacklevel=1)
        os.write(2, b"written at the descriptor\n")
        raise RuntimeError("a bug")

    monkeypatch.setattr(sys.modules[__name__], "main", noisy)
    res = _in_this_process(("config",), capfd)
    assert res.returncode == 1 and "Traceback" in res.stderr and "RuntimeError: a bug" in res.stderr
    for words in ("a warning logged", "a warning warned", "written at the descriptor"):
        assert words in res.stderr, (words, res.stderr)
    assert not _ok(("config",), "", None, res, files)


def test_the_contract_test_would_see_a_traceback(files: Path) -> None:
    # A positive control: the same harness on a command that does work gives exit 0 and no error line.
    res = _run(files, ("config", "--set", "trial.n_trials=3"))
    assert res.returncode == 0 and '"n_trials": 3' in res.stdout
    assert [ln for ln in res.stderr.splitlines() if ln.strip()] == [ln for ln in res.stderr.splitlines()
                                                                   if ln.startswith("# digest ")]
