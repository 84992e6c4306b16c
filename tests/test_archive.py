"""Run archives: a run archived at generation g, restored elsewhere and run on, is the uninterrupted run.

The engine tests use the fake evaluator of test_engine over real SQLite files; the command tests run
the real `demewalk` entry point with real physics on the cheap config.
"""

from __future__ import annotations

import hashlib
import io
import json
import lzma
import os
import struct
import subprocess
import sys
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import msgpack
import pytest

from demewalk.common.config import RunConfig
from demewalk.common.genome import GenomeLayout
from demewalk.common.messages import EvalJob, EvalResult
from demewalk.master import viz_cli
from demewalk.master.archive import (
    FORMAT_VERSION,
    MAGIC,
    ArchiveError,
    describe_archive,
    restore_archive,
    write_archive,
)
from demewalk.master.engine import Engine, start_run
from demewalk.master.run_cmd import run_local
from demewalk.master.store import Store
from tests.cluster_helpers import cheap_config, history
from tests.helpers import small_ladder
from tests.test_engine import dump, fake_result

ROOT = Path(__file__).resolve().parents[1]
EVO = {"n_demes": 6, "deme_size": 8, "max_alive": 24, "thresholds": [None, 0.3, 0.6, 0.9, 1.2, 1.5]}
CFG = RunConfig.model_validate({"evolution": EVO, "trial": small_ladder(6)})  # a real run's retention
LAYOUT = GenomeLayout.from_config(CFG.trajectory, CFG.network)
END, CUT = 9, 4
# Tables an archive carries whole; genomes and evaluations it carries as the docstring of master/archive says.
WHOLE = ("runs", "config_changes", "generations", "individuals", "deme_stats", "migrations", "invasions",
         "demewalk_meta")


def _run(path: Path, generations: int, *, stop_after: int | None = None) -> None:
    with Store(path) as store:
        if not store.runs():
            start_run(store, CFG, LAYOUT, "r")
        rid = store.run_by_name("r").id
        engine = Engine(store, rid, CFG, LAYOUT, lambda jobs: _results(jobs, engine, stop_after))
        engine.run(generations)


def _results(jobs: list[EvalJob], engine: Engine, stop_after: int | None) -> Iterator[EvalResult]:
    for k, job in enumerate(jobs):
        if stop_after is not None and k == stop_after:
            engine.request_stop()  # a run stopped in the middle of a generation
        yield fake_result(job)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("ref") / "ref.sqlite"
    _run(path, END)
    return path


@pytest.fixture(scope="module")
def archived(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same run archived in the middle of generation CUT (some of its results committed)."""
    d = tmp_path_factory.mktemp("cut")
    _run(d / "cut.sqlite", CUT)
    _run(d / "cut.sqlite", CUT + 1, stop_after=5)
    with Store(d / "cut.sqlite", create=False) as store:
        n_done, n_alive = len(store.evaluations(1, CUT)), len(store.population(1, CUT))
        assert store.run_by_name("r").generation == CUT and 0 < n_done < n_alive
        write_archive(store, None, d / "cut.dwa", keep_every=3)
    return d / "cut.dwa"


def test_restored_run_continues_as_if_never_moved(tmp_path: Path, uninterrupted: Path, archived: Path) -> None:
    restored = restore_archive(archived, tmp_path / "moved.sqlite")
    assert (restored.run_name, restored.summary.generation) == ("r", CUT)
    _run(tmp_path / "moved.sqlite", END)
    ref, got = dump(uninterrupted), dump(tmp_path / "moved.sqlite")
    for table in WHOLE:
        assert got[table] == ref[table], table
    assert len(ref["invasions"]) >= 3 and ref["migrations"], "a run that climbed and moved"
    born = {row[1]: row[2] for row in ref["individuals"]}  # id -> birth generation (columns run_id, id, birth...)
    late_genomes = [g for g in ref["genomes"] if born[g[1]] >= CUT]
    assert late_genomes and [g for g in got["genomes"] if born[g[1]] >= CUT] == late_genomes
    assert set(got["genomes"]) <= set(ref["genomes"])
    late_evals = [e for e in ref["evaluations"] if e[3] >= CUT]  # columns run_id, individual_id, deme, generation
    assert late_evals and [e for e in got["evaluations"] if e[3] >= CUT] == late_evals
    assert set(map(repr, got["evaluations"])) <= set(map(repr, ref["evaluations"]))


def test_archive_keeps_bests_founders_and_the_living(archived: Path, uninterrupted: Path) -> None:
    payload = msgpack.unpackb(lzma.decompress(archived.read_bytes()[52:]), raw=False, strict_map_key=False)
    kept = set(struct.unpack(f"<{payload['genomes']['individual_id']['n']}q",
                             payload["genomes"]["individual_id"]["data"]))
    with Store(uninterrupted, create=False) as store:
        living = {r.id for r in store.population(1, CUT)}
        founders = {v.individual_id for v in store.invasions(1) if v.generation < CUT}
        bests = {s.best_individual for s in store.deme_stats(1) if s.generation in (0, 3) and s.best_individual}
    assert living <= kept and founders <= kept and bests <= kept
    s = describe_archive(archived)
    assert s.generation == CUT and s.n_genomes == len(kept)
    with Store(archived.with_suffix(".sqlite"), create=False) as store:
        assert s.evaluations == store.count_evaluations(1) > 0


def _forge(archived: Path, out: Path, change) -> Path:  # type: ignore[no-untyped-def]
    """A well-formed archive (valid checksum) whose payload `change` altered."""
    payload = msgpack.unpackb(lzma.decompress(archived.read_bytes()[52:]), raw=False, strict_map_key=False)
    change(payload)
    body = lzma.compress(msgpack.packb(payload, use_bin_type=True))
    out.write_bytes(struct.pack("<8sIQ32s", MAGIC, payload.get("format", FORMAT_VERSION), len(body),
                                hashlib.sha256(body).digest()) + body)
    return out


def _other_robot(p: dict) -> None:
    cfg = json.loads(p["run"]["config_json"])
    cfg["world"]["urdf_sha256"] = "0" * 64
    p["run"]["config_json"] = json.dumps(cfg)
    p["run"]["config_digest"] = RunConfig.model_validate(cfg).digest()


def _other_layout(p: dict) -> None:
    p["n_weights"] = p["n_weights"] + 6


def _newer(p: dict) -> None:
    p["format"] = FORMAT_VERSION + 1


BAD = {
    "truncated": (lambda data, tmp: data[: len(data) // 2], "truncated"),
    "altered": (lambda data, tmp: data[:200] + bytes([data[200] ^ 0xFF]) + data[201:], "damaged"),
    "not an archive": (lambda data, tmp: b"SQLite format 3\x00" + data[16:], "not a demewalk run archive"),
    "empty": (lambda data, tmp: b"", "not a demewalk run archive"),
}


@pytest.mark.parametrize("kind", list(BAD))
def test_a_damaged_archive_is_refused_and_creates_nothing(tmp_path: Path, archived: Path, kind: str) -> None:
    damage, words = BAD[kind]
    bad = tmp_path / "bad.dwa"
    bad.write_bytes(damage(archived.read_bytes(), tmp_path))
    with pytest.raises(ArchiveError, match=words):
        restore_archive(bad, tmp_path / "new.sqlite")
    assert list(tmp_path.iterdir()) == [bad]


@pytest.mark.parametrize(("change", "words"), [
    (_newer, "newer than this demewalk"), (_other_robot, "robot"), (_other_layout, "genome layout"),
])
def test_an_archive_that_does_not_fit_this_code_is_refused(tmp_path: Path, archived: Path, change, words) -> None:
    bad = _forge(archived, tmp_path / "bad.dwa", change)
    with pytest.raises(ArchiveError, match=words):
        restore_archive(bad, tmp_path / "new.sqlite")
    assert list(tmp_path.iterdir()) == [bad]


def test_restore_into_a_store_that_has_the_name_changes_nothing(tmp_path: Path, archived: Path) -> None:
    first = restore_archive(archived, tmp_path / "s.sqlite")
    before = dump(tmp_path / "s.sqlite")
    with pytest.raises(ArchiveError, match="already holds a run named 'r'"):
        restore_archive(archived, tmp_path / "s.sqlite")
    assert dump(tmp_path / "s.sqlite") == before
    second = restore_archive(archived, tmp_path / "s.sqlite", run_name="r2")  # beside it, under another name
    assert second.run_id != first.run_id
    with Store(tmp_path / "s.sqlite", create=False) as store:
        a, b = store.run_by_name("r"), store.run_by_name("r2")

        def living(run_id: int) -> list[tuple[object, ...]]:
            return [(r.id, r.birth_generation, r.deme, r.position, r.parents, r.genome)
                    for r in store.population(run_id)]

        assert living(a.id) == living(b.id) and len(living(a.id)) > 0


# -- the commands, with real physics ------------------------------------------------------------------

def _demewalk(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "demewalk.master.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=600, env={**os.environ, "PYTHONPATH": str(ROOT)})


@pytest.mark.slow
def test_commands_move_a_real_run_and_every_viewer_reads_it(tmp_path: Path, cheap_run) -> None:
    ref = cheap_run("population_and_best", 3)
    here = tmp_path / "here.db"
    run_local(here, cheap_config("population_and_best"), name="main", generations=2, processes=1,
              single_process=True, out=io.StringIO())
    done = _demewalk("archive", str(here), "--out", "main.dwa", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "generation 2" in done.stdout and (tmp_path / "main.dwa").stat().st_size < 200_000
    there = tmp_path / "elsewhere"
    there.mkdir()
    (tmp_path / "main.dwa").rename(there / "main.dwa")
    cmd = ("run", "--db", "moved.db", "--from-archive", "main.dwa", "--single-process", "--generations", "3")
    done = _demewalk(*cmd, cwd=there)
    assert done.returncode == 0, done.stderr
    assert "restored from main.dwa" in done.stdout
    assert history(there / "moved.db") == history(ref)
    again = _demewalk(*cmd, cwd=there)  # the same command resumes what it restored (here: nothing left to do)
    assert again.returncode == 0 and "resuming it, --from-archive is not used" in again.stdout, again.stderr
    assert history(there / "moved.db") == history(ref)

    moved = str(there / "moved.db")
    out = tmp_path / "views"
    for argv in (["plot", moved, "--out", str(out / "fig6.png")],
                 ["export", moved, "--deme", "0", "--out", str(out / "best.json"), "--archive",
                  str(there / "main.dwa")],
                 ["filmstrip", moved, "--deme", "0", "--frames", "2", "--width", "64", "--height", "48",
                  "--out", str(out / "strip.png")],
                 ["animate", moved, "--deme", "0", "--frame-ms", "400", "--width", "64", "--height", "48",
                  "--out", str(out / "walk.gif")],
                 ["verify", moved, "--every", "1", "--limit", "2"],
                 ["report", moved, "--rows", "1", "--frames", "2", "--out", str(out / "report")],
                 ["progress", moved, "--every", "2", "--trials", "1"]):
        assert viz_cli.main(argv) == 0, argv
    for f in ("fig6.png", "strip.png", "walk.gif", "best.json", "report/index.html"):
        assert (out / f).stat().st_size > 100, f
    prov = json.loads((out / "best.json").read_text())["provenance"]
    assert prov["run"] == "main" and prov["archive"] == "main.dwa" and prov["archive_generation"] == 2
    assert prov["archive_sha256"] == hashlib.sha256((there / "main.dwa").read_bytes()).hexdigest()


def test_bad_archives_get_one_line_and_exit_2(tmp_path: Path, archived: Path) -> None:
    bad = tmp_path / "bad.dwa"
    bad.write_bytes(archived.read_bytes()[:-10])
    argvs = (["restore", str(bad), "--db", "x.db"], ["run", "--db", "x.db", "--from-archive", str(bad)],
             ["restore", "--check", str(bad)], ["archive", str(archived), "--out", "y.dwa"])
    # Two processes at a time: each is mostly its interpreter's start and imports. Each must create
    # nothing, so that they share a folder changes nothing (the listing below would show it).
    with ThreadPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(lambda argv: _demewalk(*argv, cwd=tmp_path), argvs))
    for argv, done in zip(argvs, results, strict=True):
        assert done.returncode == 2, (argv, done.stdout, done.stderr)
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("demewalk"), (argv, done.stderr)
        assert "Traceback" not in done.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.dwa"]


def test_a_single_deme_archive_names_its_home_deme_as_the_highest() -> None:
    # The committed control run: one deme, the last, founded at generation 0 without an invasion.
    runs = Path(__file__).resolve().parents[1] / "runs"
    control = describe_archive(runs / "control-r4.dwa")
    assert control.highest_invaded == 18
    assert describe_archive(runs / "ladder-r4.dwa").highest_invaded >= 15
