"""Run archives: one compact, versioned file holding what a run needs to go on and to be looked at.

A long run cannot count on the machine it started on. `write_archive` reads one run out of a store
in a single read transaction (a consistent snapshot, even while the run is being written) and
`restore_archive` puts it into another store, under a new run id, from which `demewalk run`
continues it with the identical history.

What an archive holds, per run:

- the run row: name, config (and its digest), root seed, creation time, generation, next id;
- every config change (the configs before and after it), generation row (size and times), deme
  statistic, migration and invasion;
- every individual's ids, birth generation, deme, position and parents (no genome);
- the genomes of the living population (the current generation), of every first invasion's founder,
  of each deme's best every `keep_every`-th generation and in the last completed generation;
- the evaluations of those kept individuals, and every committed evaluation of the current generation.

That is all the engine reads to go on (the current population, the founders' demes, the invasions,
the generation sizes that count evaluations) and all that plot, filmstrip, animate, progress,
report, export and verify read. What it leaves out is what retention would prune anyway: the genomes
and evaluations of the non-best individuals of past generations, and deme bests in between.

File layout, little-endian:

    magic     8 bytes   b"DWARCHV\\n"
    version   u32       FORMAT_VERSION of the payload
    length    u64       bytes of the compressed payload that follow
    sha256    32 bytes  of the compressed payload
    payload             xz-compressed msgpack map (columns as raw little-endian arrays)

Reading checks all of it, and that the config fits this code (its robot file and genome layout),
before anything is written; a bad archive creates nothing.

Format versions: a reader reads its own version and every older one, and refuses a newer one with
an error that says so (a new field makes the version new: an older reader would not know it).
Version 2 adds each config change's old config ("old_config_json", None where the store had
lost it); a version 1 archive has none, read as None, except where the run's previous change
gives it (that change's new config, when its digest is this change's old digest).

One module, though near 500 lines: it holds one concept, the format, whose writer (`_snapshot`)
and reader (`_insert`, `_summary`) must agree table by table and column by column; side by side,
a change to one shows what the other needs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import lzma
import math
import os
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, Final

import msgpack
import numpy as np
import numpy.typing as npt
from sqlalchemy import select
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session

from demewalk.common.config import ConfigError, RunConfig
from demewalk.common.config.world import DEFAULT_URDF, urdf_sha256
from demewalk.common.errors import CliError
from demewalk.common.genome import GenomeLayout
from demewalk.master.store import (
    ConfigChangeRow,
    DemeStatRow,
    EvaluationRow,
    GenerationRow,
    GenomeRow,
    IndividualRow,
    InvasionRow,
    MigrationRow,
    RunRow,
    Store,
    StoreError,
)

MAGIC: Final = b"DWARCHV\n"
FORMAT_VERSION: Final = 2
_HEADER: Final = struct.Struct("<8sIQ32s")
#: Keep each deme's best genome every this many generations (and in the last completed one).
DEFAULT_KEEP_EVERY: Final = 25
_NONE_ID: Final = -1  # an absent id (no parent, no best) in an integer column


class ArchiveError(CliError, RuntimeError):
    """An archive cannot be written or read as asked: damaged, newer, foreign, or unfit for this code."""


@dataclass(frozen=True, slots=True)
class ArchiveSummary:
    """What an archive holds (sizes in bytes)."""

    path: Path
    run_name: str
    config_digest: str
    generation: int
    evaluations: int
    n_individuals: int
    n_genomes: int
    n_evaluations: int
    highest_invaded: int
    size_bytes: int
    sha256: str = ""  # of the whole file, where it was read from one


# --------------------------------------------------------------------------------------------
# Columns: a table as arrays of one dtype each, stored as raw little-endian bytes


def _col(values: list[Any] | npt.NDArray[Any], dtype: str) -> dict[str, Any]:
    arr = np.asarray(values, dtype=dtype)
    return {"dtype": dtype, "n": int(arr.size), "data": arr.tobytes()}


def _uncol(col: Any, name: str) -> npt.NDArray[Any]:
    try:
        dtype, n, data = str(col["dtype"]), int(col["n"]), bytes(col["data"])
        if dtype not in ("<i8", "<i4", "<f8", "<f4", "|b1"):
            raise ValueError(f"dtype {dtype!r}")
        arr = np.frombuffer(data, dtype=dtype)
    except (KeyError, TypeError, ValueError) as err:
        raise ArchiveError(f"column {name!r} is malformed ({err})") from None
    if arr.size != n:
        raise ArchiveError(f"column {name!r} holds {arr.size} values, its header says {n}")
    return arr


def _opt_float(x: float | None) -> float:
    return math.nan if x is None else float(x)  # SQLite holds no NaN, so NaN can stand for NULL


def _float_or_none(x: float) -> float | None:
    return None if math.isnan(x) else float(x)


def _opt_id(x: int | None) -> int:
    return _NONE_ID if x is None else int(x)


def _id_or_none(x: int) -> int | None:
    return None if x == _NONE_ID else int(x)


# --------------------------------------------------------------------------------------------
# Writing


def _version() -> str:
    try:
        return metadata.version("demewalk")
    except metadata.PackageNotFoundError:
        return "unknown"


def _snapshot(s: Session, run: RunRow, keep_every: int) -> dict[str, Any]:
    """The run's tables as one payload map, read inside the caller's transaction."""
    rid = run.id
    gens = list(s.scalars(select(GenerationRow).where(GenerationRow.run_id == rid)
                          .order_by(GenerationRow.generation)))
    inds = list(s.scalars(select(IndividualRow).where(IndividualRow.run_id == rid).order_by(IndividualRow.id)))
    stats = list(s.scalars(select(DemeStatRow).where(DemeStatRow.run_id == rid)
                           .order_by(DemeStatRow.generation, DemeStatRow.deme)))
    migs = list(s.scalars(select(MigrationRow).where(MigrationRow.run_id == rid).order_by(MigrationRow.id)))
    invs = list(s.scalars(select(InvasionRow).where(InvasionRow.run_id == rid).order_by(InvasionRow.deme)))
    changes = list(s.scalars(select(ConfigChangeRow).where(ConfigChangeRow.run_id == rid)
                             .order_by(ConfigChangeRow.id)))

    completed = [g.generation for g in gens if g.completed_at is not None]
    last_done = completed[-1] if completed else None
    keep: set[int] = {i.id for i in inds if i.birth_generation == run.generation}
    keep |= {v.individual_id for v in invs}
    keep |= {st.best_individual for st in stats if st.best_individual is not None
             and (st.generation % keep_every == 0 or st.generation == last_done)}
    # Ids first: a run that keeps every genome must not be read whole to archive a few hundred.
    have = set(s.scalars(select(GenomeRow.individual_id).where(GenomeRow.run_id == rid)))
    kept_ids = sorted(keep & have)
    stored = dict(s.execute(select(GenomeRow.individual_id, GenomeRow.genome)
                            .where(GenomeRow.run_id == rid, GenomeRow.individual_id.in_(kept_ids))).all())
    kept_set = set(kept_ids)
    evals = [e for e in s.scalars(select(EvaluationRow).where(EvaluationRow.run_id == rid)
                                  .order_by(EvaluationRow.individual_id, EvaluationRow.deme))
             if e.individual_id in kept_set or e.generation == run.generation]
    cfg = RunConfig.from_stored(run.config_json)
    n_weights = GenomeLayout.from_config(cfg.trajectory, cfg.network).n_weights
    blob = b"".join(stored[i] for i in kept_ids)
    if len(blob) != 4 * n_weights * len(kept_ids):
        raise ArchiveError(f"run {run.name!r} stores genomes that are not {n_weights} float32 weights long")
    return {
        "format": FORMAT_VERSION,
        "written_at": time.time(),
        "demewalk": _version(),
        "keep_every": keep_every,
        "n_weights": n_weights,
        "robot_sha256": cfg.world.urdf_sha256,
        "run": {
            "name": run.name, "config_json": run.config_json, "config_digest": run.config_digest,
            "root_seed": run.root_seed, "created_at": run.created_at, "schema_version": run.schema_version,
            "generation": run.generation, "next_individual_id": run.next_individual_id,
        },
        "config_changes": [
            {"generation": c.generation, "changed_at": c.changed_at, "old_digest": c.old_digest,
             "new_digest": c.new_digest, "config_json": c.config_json, "note": c.note,
             "old_config_json": c.old_config_json}
            for c in changes
        ],
        "generations": {
            "generation": _col([g.generation for g in gens], "<i8"),
            "n_individuals": _col([g.n_individuals for g in gens], "<i8"),
            "created_at": _col([g.created_at for g in gens], "<f8"),
            "completed_at": _col([_opt_float(g.completed_at) for g in gens], "<f8"),
        },
        "individuals": {
            "id": _col([i.id for i in inds], "<i8"),
            "birth_generation": _col([i.birth_generation for i in inds], "<i8"),
            "deme": _col([i.deme for i in inds], "<i8"),
            "position": _col([i.position for i in inds], "<f8"),
            "parent_a": _col([_opt_id(i.parent_a) for i in inds], "<i8"),
            "parent_b": _col([_opt_id(i.parent_b) for i in inds], "<i8"),
        },
        "genomes": {"individual_id": _col(kept_ids, "<i8"), "weights": blob},
        "evaluations": [
            {"individual_id": e.individual_id, "deme": e.deme, "generation": e.generation, "job_id": e.job_id,
             "score": e.score, "trials": e.trials, "worker": e.worker, "wall_time_s": e.wall_time_s,
             "created_at": e.created_at}
            for e in evals
        ],
        "deme_stats": {
            "generation": _col([st.generation for st in stats], "<i8"),
            "deme": _col([st.deme for st in stats], "<i8"),
            "occupancy": _col([st.occupancy for st in stats], "<i8"),
            "n_eligible": _col([st.n_eligible for st in stats], "<i8"),
            "n_offspring": _col([st.n_offspring for st in stats], "<i8"),
            "mean": _col([_opt_float(st.mean) for st in stats], "<f8"),
            "max": _col([_opt_float(st.max) for st in stats], "<f8"),
            "min": _col([_opt_float(st.min) for st in stats], "<f8"),
            "threshold": _col([_opt_float(st.threshold) for st in stats], "<f8"),
            "best_individual": _col([_opt_id(st.best_individual) for st in stats], "<i8"),
        },
        "migrations": {
            "generation": _col([m.generation for m in migs], "<i8"),
            "individual_id": _col([m.individual_id for m in migs], "<i8"),
            "from_deme": _col([m.from_deme for m in migs], "<i8"),
            "to_deme": _col([m.to_deme for m in migs], "<i8"),
            "from_position": _col([m.from_position for m in migs], "<f8"),
            "to_position": _col([m.to_position for m in migs], "<f8"),
        },
        "invasions": [
            {"deme": v.deme, "generation": v.generation, "evaluations_so_far": v.evaluations_so_far,
             "individual_id": v.individual_id, "score": v.score}
            for v in invs
        ],
    }


def write_archive(store: Store, run_name: str | None, out: str | Path, *,
                  keep_every: int = DEFAULT_KEEP_EVERY) -> ArchiveSummary:
    """Write one run of `store` to `out` (replaced atomically; the old file stays until the new is whole).

    run_name None: the file's only run. keep_every: each deme's best genome is kept every this many
    generations (besides the living population, the invasions' founders and the last bests).
    """
    if keep_every < 1:
        raise ArchiveError(f"--keep-every must be at least 1, got {keep_every}")
    out = Path(out)
    with store.transaction() as s:
        rows = list(s.scalars(select(RunRow).order_by(RunRow.id)))
        if run_name is None:
            if len(rows) != 1:
                names = ", ".join(r.name for r in rows) or "none"
                raise ArchiveError(f"{str(store.path)!r} holds {len(rows)} runs ({names}); pick one with --run")
            run = rows[0]
        else:
            found = [r for r in rows if r.name == run_name]
            if not found:
                raise ArchiveError(f"no run named {run_name!r} in {str(store.path)!r}")
            run = found[0]
        payload = _snapshot(s, run, keep_every)
    packed = msgpack.packb(payload, use_bin_type=True)
    body = lzma.compress(packed, preset=9 | lzma.PRESET_EXTREME)
    head = _HEADER.pack(MAGIC, FORMAT_VERSION, len(body), hashlib.sha256(body).digest())
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        with tmp.open("wb") as fh:
            fh.write(head)
            fh.write(body)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, out)
    except OSError as err:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise ArchiveError(f"cannot write archive {str(out)!r}: {err}") from None
    return _summary(out, payload, len(head) + len(body))


# --------------------------------------------------------------------------------------------
# Reading


def read_archive(path: str | Path) -> dict[str, Any]:
    """The checked payload of an archive file; ArchiveError says what is wrong with a bad one."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise ArchiveError(f"cannot read archive {str(path)!r}: {err.strerror or err}") from None
    where = f"archive {str(path)!r}"
    if len(data) < _HEADER.size or not data.startswith(MAGIC):
        raise ArchiveError(f"{where} is not a demewalk run archive (no archive header)")
    _magic, version, length, digest = _HEADER.unpack_from(data)
    if version > FORMAT_VERSION:
        raise ArchiveError(f"{where} has format version {version}, newer than this demewalk's {FORMAT_VERSION}; "
                           "read it with a newer demewalk")
    if version < 1:
        raise ArchiveError(f"{where} has an invalid format version {version}")
    body = data[_HEADER.size:]
    if len(body) != length:
        raise ArchiveError(f"{where} is truncated or padded: {len(body)} payload bytes, its header says {length}")
    if hashlib.sha256(body).digest() != digest:
        raise ArchiveError(f"{where} is damaged: its payload does not match its SHA-256")
    try:
        payload = msgpack.unpackb(lzma.decompress(body), raw=False, strict_map_key=False)
    except (lzma.LZMAError, ValueError, msgpack.UnpackException) as err:
        raise ArchiveError(f"{where} cannot be decoded: {err}") from None
    if not isinstance(payload, dict) or payload.get("format") != version:
        raise ArchiveError(f"{where} has a payload that does not match its format version {version}")
    return payload


def _check_fits(payload: dict[str, Any], where: str) -> tuple[RunConfig, int]:
    """The archived config, validated against this code: its robot file and its genome layout."""
    try:
        run = payload["run"]
        cfg = RunConfig.from_stored(run["config_json"], f"{where} run config")
    except (KeyError, TypeError) as err:
        raise ArchiveError(f"{where} has no run config ({err})") from None
    except ConfigError as err:
        raise ArchiveError(f"{where} holds a config this demewalk does not accept: {err}") from None
    if cfg.digest() != run.get("config_digest"):
        raise ArchiveError(f"{where} holds config {str(run.get('config_digest'))[:12]}, which this demewalk reads as "
                           f"{cfg.digest()[:12]} (a config field changed meaning); continue it with the demewalk "
                           "that wrote it")
    robot = Path(cfg.world.urdf_path or DEFAULT_URDF)
    have = urdf_sha256(robot) if robot.is_file() else "(missing)"
    if have != cfg.world.urdf_sha256:
        raise ArchiveError(f"{where} was made with robot {cfg.world.urdf_sha256[:12]}, but {str(robot)!r} here is "
                           f"{have[:12]}; continue it with the checkout that made it")
    n_weights = GenomeLayout.from_config(cfg.trajectory, cfg.network).n_weights
    if payload.get("n_weights") != n_weights:
        raise ArchiveError(f"{where} holds genomes of {payload.get('n_weights')} weights; this demewalk's genome "
                           f"layout for its config has {n_weights}")
    return cfg, n_weights


def _summary(path: Path, payload: dict[str, Any], size: int) -> ArchiveSummary:
    run = payload["run"]
    gens = payload["generations"]
    done = _uncol(gens["completed_at"], "completed_at")
    sizes = _uncol(gens["n_individuals"], "n_individuals")
    current = run["generation"]
    n_evals = int(sizes[~np.isnan(done)].sum()) + sum(1 for e in payload["evaluations"] if e["generation"] == current)
    invaded = [int(v["deme"]) for v in payload["invasions"]]
    # A single-deme run lives in its home deme, the last, from generation 0 without an invasion.
    evo = RunConfig.from_stored(run["config_json"]).evolution
    home = evo.n_demes - 1 if evo.single_deme else 0
    return ArchiveSummary(
        path=path, run_name=str(run["name"]), config_digest=str(run["config_digest"]), generation=int(current),
        evaluations=n_evals, n_individuals=int(payload["individuals"]["id"]["n"]),
        n_genomes=int(payload["genomes"]["individual_id"]["n"]), n_evaluations=len(payload["evaluations"]),
        highest_invaded=max(invaded, default=home), size_bytes=size,
    )


def describe_archive(path: str | Path) -> ArchiveSummary:
    """What a (checked) archive holds."""
    path = Path(path)
    payload = read_archive(path)
    _check_fits(payload, f"archive {str(path)!r}")
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    return dataclasses.replace(_summary(path, payload, path.stat().st_size), sha256=digest)


def _rows(payload: dict[str, Any], table: str, run_id: int) -> Iterator[dict[str, Any]]:
    cols = {k: _uncol(v, f"{table}.{k}") for k, v in payload[table].items()}
    lengths = {a.size for a in cols.values()}
    if len(lengths) > 1:
        raise ArchiveError(f"the columns of {table!r} differ in length")
    names = list(cols)
    for values in zip(*(cols[k].tolist() for k in names), strict=True):
        yield {"run_id": run_id, **dict(zip(names, values, strict=True))}


def _config_changes(changes: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The archived config changes as rows; one of version 1 takes its old config from the change before it."""
    out: list[dict[str, Any]] = []
    for c in changes:
        row = {"old_config_json": None, **c}
        if row["old_config_json"] is None and out and out[-1]["new_digest"] == row["old_digest"]:
            row["old_config_json"] = out[-1]["config_json"]
        out.append(row)
    return out


def _insert(s: Session, payload: dict[str, Any], name: str, n_weights: int) -> int:
    run = payload["run"]
    row = RunRow(
        name=name, config_json=run["config_json"], config_digest=run["config_digest"],
        root_seed=int(run["root_seed"]), created_at=float(run["created_at"]),
        schema_version=int(run["schema_version"]), generation=int(run["generation"]),
        next_individual_id=int(run["next_individual_id"]),
    )
    s.add(row)
    s.flush()
    rid = row.id
    for c in _config_changes(payload["config_changes"]):
        s.add(ConfigChangeRow(run_id=rid, **c))
    gens = [{**r, "completed_at": _float_or_none(r["completed_at"])} for r in _rows(payload, "generations", rid)]
    inds = [{**r, "parent_a": _id_or_none(r["parent_a"]), "parent_b": _id_or_none(r["parent_b"])}
            for r in _rows(payload, "individuals", rid)]
    ids = _uncol(payload["genomes"]["individual_id"], "genomes.individual_id").tolist()
    blob = bytes(payload["genomes"]["weights"])
    step = 4 * n_weights
    if len(blob) != step * len(ids):
        raise ArchiveError(f"the archive's genomes are {len(blob)} bytes, not {len(ids)} x {n_weights} float32")
    genomes = [{"run_id": rid, "individual_id": i, "genome": blob[k * step:(k + 1) * step]}
               for k, i in enumerate(ids)]
    stats = [{**r, **{k: _float_or_none(r[k]) for k in ("mean", "max", "min", "threshold")},
              "best_individual": _id_or_none(r["best_individual"])} for r in _rows(payload, "deme_stats", rid)]
    migs = list(_rows(payload, "migrations", rid))
    evals = [{"run_id": rid, **e} for e in payload["evaluations"]]
    invs = [{"run_id": rid, **v} for v in payload["invasions"]]
    for table, rows in ((GenerationRow, gens), (IndividualRow, inds), (GenomeRow, genomes),
                        (EvaluationRow, evals), (DemeStatRow, stats), (MigrationRow, migs), (InvasionRow, invs)):
        if rows:
            s.execute(sqlite_insert(table), rows)
    return rid


@dataclass(frozen=True, slots=True)
class Restored:
    """Where an archive was restored to."""

    db: Path
    run_name: str
    run_id: int
    summary: ArchiveSummary


def restore_archive(archive: str | Path, db: str | Path, *, run_name: str | None = None) -> Restored:
    """Put an archived run into `db` (a new file, or an existing store without a run of that name).

    Everything is checked first, and the rows go in in one transaction; a new file is built beside
    the target and renamed into place, so a failure leaves no file and no partial run behind.
    """
    archive, db = Path(archive), Path(db)
    return _restore(archive, read_archive(archive), db, run_name)


def _restore(archive: Path, payload: dict[str, Any], db: Path, run_name: str | None) -> Restored:
    where = f"archive {str(archive)!r}"
    _cfg, n_weights = _check_fits(payload, where)
    summary = _summary(archive, payload, archive.stat().st_size)
    name = run_name or summary.run_name
    try:
        if db.exists():
            with Store(db, create=False) as store:
                if any(r.name == name for r in store.runs()):
                    raise ArchiveError(f"{str(db)!r} already holds a run named {name!r}; restore into another "
                                       "file or pick another name with --run")
                with store.transaction() as s:
                    rid = _insert(s, payload, name, n_weights)
            return Restored(db, name, rid, summary)
        db.parent.mkdir(parents=True, exist_ok=True)
        tmp = db.with_name(f".{db.name}.{os.getpid()}.restoring")
        try:
            with Store(tmp) as store, store.transaction() as s:
                rid = _insert(s, payload, name, n_weights)
            os.replace(tmp, db)
        finally:
            for p in (tmp, tmp.with_name(tmp.name + "-wal"), tmp.with_name(tmp.name + "-shm")):
                with contextlib.suppress(OSError):
                    p.unlink()
        return Restored(db, name, rid, summary)
    except (KeyError, TypeError, ValueError) as err:
        raise ArchiveError(f"{where} is malformed: {type(err).__name__}: {err}") from None
    except StoreError as err:
        raise ArchiveError(f"cannot restore {where} into {str(db)!r}: {err}") from None


def restore_for_run(archive: str | Path, db: str | Path, run_name: str | None) -> tuple[str, bool]:
    """For `demewalk run --from-archive`: restore unless db already holds that run; (name, restored).

    The same command then both starts the continuation and resumes it after a stop. A run of that
    name that is not the archived one (another creation time or seed) is an error, not a resume.
    """
    payload = read_archive(archive)
    run = payload["run"]
    name = run_name or str(run["name"])
    db = Path(db)
    if db.exists():
        with Store(db, create=False) as store:
            have = [r for r in store.runs() if r.name == name]
        if have:
            rec = have[0]
            if rec.created_at != float(run["created_at"]) or rec.root_seed != int(run["root_seed"]):
                raise ArchiveError(f"{str(db)!r} holds a run named {name!r} that is not the one archived in "
                                   f"{str(archive)!r}; restore into another file or pick another name with --run")
            return name, False
    _restore(Path(archive), payload, db, name)
    return name, True
