"""The master's SQLite store: everything a run is, behind one class that returns frozen records.

SQLAlchemy 2.0 typed models over one SQLite file in WAL mode. Every row is keyed by run id, so
several runs can share a file. Reads return plain frozen dataclasses, never ORM rows; each write
is one transaction (`with Session.begin()`), and a generation's life cycle is written in one.

Tables: demewalk_meta (schema version), runs, config_changes, generations, individuals, genomes,
evaluations, deme_stats, migrations, invasions. A failed evaluation's score is stored as NULL (and
read as None); SQLite cannot hold NaN. Genomes are raw little-endian float32, the wire format, in
their own table so that pruning one deletes its row and frees whole pages for the next ones (a
NULLed blob in the individuals row left ~1.6 KB of every individual ever born in the file).

Schema versions: 1 kept the genome in the individuals row; 2 keeps it in genomes. Opening a
version-1 file upgrades it in one transaction (a failure leaves it as it was), then VACUUMs it.

Durability: synchronous=NORMAL in WAL mode survives a killed process (the case that matters);
after a power cut the file is still consistent but may have lost the last few evaluations, which
a resumed run recomputes identically.
"""

from __future__ import annotations

import collections
import contextlib
import json
import math
import os
import sqlite3
import struct
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt
from sqlalchemy import (
    JSON,
    Float,
    ForeignKey,
    ForeignKeyConstraint,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    create_engine,
    delete,
    event,
    func,
    inspect,
    select,
    update,
)
from sqlalchemy import exc as sa_exc
from sqlalchemy.dialects import sqlite as sqlite_dialect
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.engine import Engine as SAEngine
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, sessionmaker
from sqlalchemy.schema import CreateTable
from sqlalchemy.sql import Select

from common.config import RunConfig
from common.messages import EvalResult
from master.lifecycle import Advance, Population

SCHEMA_VERSION: Final = 2
_SQLITE_MAGIC: Final = b"SQLite format 3\x00"
RETENTIONS: Final = ("population_and_best", "all")


#: How many Stores of this process have each file (real path) open; guarded by _OPEN_LOCK.
_OPEN_HERE: collections.Counter[str] = collections.Counter()
_OPEN_LOCK = threading.Lock()


class StoreError(RuntimeError):
    """The store cannot do what was asked: wrong file, newer schema, unknown run, stale write."""


# --------------------------------------------------------------------------------------------
# Models


class Base(DeclarativeBase):
    """The store's tables."""


class MetaRow(Base):
    """File-level facts: the schema version."""

    __tablename__ = "demewalk_meta"
    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(Text)


class RunRow(Base):
    """One run: its config, root seed and counters."""

    __tablename__ = "runs"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    config_json: Mapped[str] = mapped_column(Text)
    config_digest: Mapped[str] = mapped_column(String(64))
    root_seed: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[float] = mapped_column(Float)  # unix time, s
    schema_version: Mapped[int] = mapped_column(Integer)
    generation: Mapped[int] = mapped_column(Integer)  # the generation being evaluated
    next_individual_id: Mapped[int] = mapped_column(Integer)


class ConfigChangeRow(Base):
    """A run's config replaced from some generation on."""

    __tablename__ = "config_changes"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), index=True)
    generation: Mapped[int] = mapped_column(Integer)
    changed_at: Mapped[float] = mapped_column(Float)
    old_digest: Mapped[str] = mapped_column(String(64))
    new_digest: Mapped[str] = mapped_column(String(64))
    config_json: Mapped[str] = mapped_column(Text)
    note: Mapped[str] = mapped_column(Text, default="")


class GenerationRow(Base):
    """One generation: created with its population, completed with its life cycle."""

    __tablename__ = "generations"
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), primary_key=True)
    generation: Mapped[int] = mapped_column(Integer, primary_key=True)
    n_individuals: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[float] = mapped_column(Float)
    completed_at: Mapped[float | None] = mapped_column(Float, nullable=True)


class IndividualRow(Base):
    """One individual; its genome, while retention keeps it, is a GenomeRow."""

    __tablename__ = "individuals"
    __table_args__ = (Index("ix_individuals_run_generation", "run_id", "birth_generation"),)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), primary_key=True)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False)
    birth_generation: Mapped[int] = mapped_column(Integer)
    deme: Mapped[int] = mapped_column(Integer)
    position: Mapped[float] = mapped_column(Float)
    parent_a: Mapped[int | None] = mapped_column(Integer, nullable=True)
    parent_b: Mapped[int | None] = mapped_column(Integer, nullable=True)


class GenomeRow(Base):
    """An individual's genome, until retention prunes it (deletes the row)."""

    __tablename__ = "genomes"
    __table_args__ = (
        ForeignKeyConstraint(["run_id", "individual_id"], ["individuals.run_id", "individuals.id"]),
    )
    run_id: Mapped[int] = mapped_column(Integer, primary_key=True)
    individual_id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False)
    genome: Mapped[bytes] = mapped_column(LargeBinary)


class EvaluationRow(Base):
    """One individual's evaluation on one deme's test."""

    __tablename__ = "evaluations"
    __table_args__ = (Index("ix_evaluations_run_generation", "run_id", "generation"),)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), primary_key=True)
    individual_id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False)
    deme: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False)
    generation: Mapped[int] = mapped_column(Integer)
    job_id: Mapped[str] = mapped_column(String(200))
    score: Mapped[float | None] = mapped_column(Float, nullable=True)  # NULL: failed (non-finite)
    trials: Mapped[list[dict[str, Any]]] = mapped_column(JSON)
    worker: Mapped[str] = mapped_column(String(200), default="")
    wall_time_s: Mapped[float] = mapped_column(Float, default=0.0)
    created_at: Mapped[float] = mapped_column(Float)


class DemeStatRow(Base):
    """One occupied deme in one generation."""

    __tablename__ = "deme_stats"
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), primary_key=True)
    generation: Mapped[int] = mapped_column(Integer, primary_key=True)
    deme: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False)
    occupancy: Mapped[int] = mapped_column(Integer)
    n_eligible: Mapped[int] = mapped_column(Integer)
    n_offspring: Mapped[int] = mapped_column(Integer)
    mean: Mapped[float | None] = mapped_column(Float, nullable=True)
    max: Mapped[float | None] = mapped_column(Float, nullable=True)
    min: Mapped[float | None] = mapped_column(Float, nullable=True)
    threshold: Mapped[float | None] = mapped_column(Float, nullable=True)  # NULL: none
    best_individual: Mapped[int | None] = mapped_column(Integer, nullable=True)


class MigrationRow(Base):
    """A newborn whose step crossed a deme boundary."""

    __tablename__ = "migrations"
    __table_args__ = (Index("ix_migrations_run_generation", "run_id", "generation"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"))
    generation: Mapped[int] = mapped_column(Integer)  # the life cycle in which it moved
    individual_id: Mapped[int] = mapped_column(Integer)
    from_deme: Mapped[int] = mapped_column(Integer)
    to_deme: Mapped[int] = mapped_column(Integer)
    from_position: Mapped[float] = mapped_column(Float)
    to_position: Mapped[float] = mapped_column(Float)


class InvasionRow(Base):
    """The first time a deme reproduced."""

    __tablename__ = "invasions"
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), primary_key=True)
    deme: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False)
    generation: Mapped[int] = mapped_column(Integer)
    evaluations_so_far: Mapped[int] = mapped_column(Integer)
    individual_id: Mapped[int] = mapped_column(Integer)
    score: Mapped[float] = mapped_column(Float)


# --------------------------------------------------------------------------------------------
# Records: what reads return


@dataclass(frozen=True, slots=True)
class RunRecord:
    """A run as stored."""

    id: int
    name: str
    config_json: str
    config_digest: str
    root_seed: int
    created_at: float
    schema_version: int
    generation: int  # the generation whose population is current (being evaluated)
    next_individual_id: int

    def config(self) -> RunConfig:
        """The stored config, validated."""
        return RunConfig.from_stored(self.config_json)


@dataclass(frozen=True, slots=True)
class ConfigChangeRecord:
    """A config change as stored."""

    run_id: int
    generation: int
    changed_at: float
    old_digest: str
    new_digest: str
    config_json: str
    note: str


@dataclass(frozen=True, slots=True)
class GenerationRecord:
    """A generation's times (unix s) and size."""

    run_id: int
    generation: int
    n_individuals: int
    created_at: float
    completed_at: float | None


@dataclass(frozen=True, slots=True)
class IndividualRecord:
    """An individual as stored."""

    run_id: int
    id: int
    birth_generation: int
    deme: int
    position: float
    parents: tuple[int, int] | None
    genome: bytes | None  # little-endian float32; None once pruned by retention


@dataclass(frozen=True, slots=True)
class TrialRecord:
    """One trial of an evaluation (s, score units)."""

    seed: int
    time_survived_s: float
    test_length_s: float
    fell: bool
    diverged: bool
    terms: dict[str, float]
    total: float
    condition: int = 0  # which of the seed's trial conditions was used


@dataclass(frozen=True, slots=True)
class EvaluationRecord:
    """An evaluation as stored."""

    run_id: int
    individual_id: int
    deme: int
    generation: int
    job_id: str
    score: float | None  # None: failed evaluation
    trials: tuple[TrialRecord, ...]
    worker: str
    wall_time_s: float
    created_at: float


@dataclass(frozen=True, slots=True)
class DemeStatRecord:
    """Per-deme statistics of one generation (score units)."""

    run_id: int
    generation: int
    deme: int
    occupancy: int
    n_eligible: int
    n_offspring: int
    mean: float | None
    max: float | None
    min: float | None
    threshold: float | None  # None: no threshold
    best_individual: int | None


@dataclass(frozen=True, slots=True)
class MigrationRecord:
    """A migration event (positions in deme units)."""

    run_id: int
    generation: int
    individual_id: int
    from_deme: int
    to_deme: int
    from_position: float
    to_position: float


@dataclass(frozen=True, slots=True)
class InvasionRecord:
    """A deme's first invasion, with the evaluations spent up to it."""

    run_id: int
    deme: int
    generation: int
    evaluations_so_far: int
    individual_id: int
    score: float


def _run_rec(r: RunRow) -> RunRecord:
    return RunRecord(
        r.id, r.name, r.config_json, r.config_digest, r.root_seed, r.created_at, r.schema_version,
        r.generation, r.next_individual_id,
    )


def _ind_rec(r: IndividualRow, genome: bytes | None) -> IndividualRecord:
    parents = None if r.parent_a is None or r.parent_b is None else (r.parent_a, r.parent_b)
    return IndividualRecord(r.run_id, r.id, r.birth_generation, r.deme, r.position, parents, genome)


def _with_genome() -> Select[tuple[IndividualRow, bytes | None]]:
    """Individuals with their genome, None where pruned: select it, then filter and order."""
    return select(IndividualRow, GenomeRow.genome).outerjoin(
        GenomeRow, (GenomeRow.run_id == IndividualRow.run_id) & (GenomeRow.individual_id == IndividualRow.id)
    )


def _eval_rec(r: EvaluationRow) -> EvaluationRecord:
    trials = tuple(
        TrialRecord(
            seed=int(t["seed"]),
            time_survived_s=float(t["time_survived_s"]),
            test_length_s=float(t["test_length_s"]),
            fell=bool(t["fell"]),
            diverged=bool(t["diverged"]),
            terms={str(k): float(v) for k, v in t["terms"].items()},
            total=float(t["total"]),
            condition=int(t.get("condition", 0)),
        )
        for t in r.trials
    )
    return EvaluationRecord(
        r.run_id, r.individual_id, r.deme, r.generation, r.job_id, r.score, trials, r.worker,
        r.wall_time_s, r.created_at,
    )


def _stat_rec(r: DemeStatRow) -> DemeStatRecord:
    return DemeStatRecord(
        r.run_id, r.generation, r.deme, r.occupancy, r.n_eligible, r.n_offspring, r.mean, r.max, r.min,
        r.threshold, r.best_individual,
    )


def genome_bytes(genome: npt.ArrayLike) -> bytes:
    """A genome as stored and sent: raw little-endian float32."""
    return np.ascontiguousarray(genome, dtype="<f4").tobytes()


def _finite_or_none(x: float | None) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


# --------------------------------------------------------------------------------------------
# The store


class Store:
    """One SQLite file holding any number of runs. Use as a context manager, or call close()."""

    def __init__(self, path: str | Path, *, create: bool = True) -> None:
        self.path = Path(path)
        self._key = os.path.realpath(self.path)
        with _OPEN_LOCK:
            # A file this process already has open through SQLite is never opened by other means:
            # closing that descriptor would drop every POSIX lock SQLite holds on it, and other
            # processes would stop seeing this one's commits (a second Store in a live master did).
            checked = _OPEN_HERE[self._key] > 0
            _OPEN_HERE[self._key] += 1
        try:
            if self.path.exists():
                if not checked:
                    self._check_header()
            elif not create:
                raise StoreError(f"store {str(self.path)!r} does not exist")
            self._engine: SAEngine = create_engine(f"sqlite:///{self.path}")
            event.listen(self._engine, "connect", _on_connect)
            self._session = sessionmaker(self._engine, expire_on_commit=False)
            try:
                with self._guard():
                    self._open_schema(create)
            except BaseException:
                self._engine.dispose()
                raise
        except BaseException:
            self._forget()
            raise
        self._closed = False

    def _forget(self) -> None:
        with _OPEN_LOCK:
            _OPEN_HERE[self._key] -= 1
            if _OPEN_HERE[self._key] <= 0:
                del _OPEN_HERE[self._key]

    def _check_header(self) -> None:
        try:
            with self.path.open("rb") as fh:
                head = fh.read(len(_SQLITE_MAGIC))
        except OSError as err:
            raise StoreError(f"cannot read store {str(self.path)!r}: {err}") from None
        if head and head != _SQLITE_MAGIC:
            raise StoreError(f"{str(self.path)!r} is not a SQLite database (a demewalk store is one)")

    def _open_schema(self, create: bool) -> None:
        tables = set(inspect(self._engine).get_table_names())
        if MetaRow.__tablename__ not in tables:
            if tables:
                raise StoreError(
                    f"{str(self.path)!r} is a SQLite database but not a demewalk store "
                    f"(it has tables {', '.join(sorted(tables))} and no {MetaRow.__tablename__})"
                )
            if not create:
                # Empty: either not a store, or one another process is creating right now; a
                # reader must not race it to create the schema.
                raise StoreError(f"store {str(self.path)!r} has no tables yet (being created, or not a store)")
            if self._create_schema():
                return
        version = self._schema_version()
        if version > SCHEMA_VERSION:
            raise StoreError(
                f"{str(self.path)!r} has store schema version {version}, newer than this demewalk's "
                f"{SCHEMA_VERSION}; open it with a newer demewalk"
            )
        if version < SCHEMA_VERSION:
            self._engine.dispose()  # the upgrade and VACUUM run on their own connection
            self._upgrade(version)
        Base.metadata.create_all(self._engine)  # tables added within this version, if any

    def _create_schema(self) -> bool:
        """Create the tables and the version row; False if another process created them first."""
        try:
            Base.metadata.create_all(self._engine)
            with self._session.begin() as s:
                s.add(MetaRow(key="schema_version", value=str(SCHEMA_VERSION)))
        except (sa_exc.OperationalError, sa_exc.IntegrityError) as err:
            # Two processes creating one new file: the loser finds a table or the version row there.
            if "already exists" not in str(err) and "UNIQUE" not in str(err):
                raise
            return False
        return True

    def _schema_version(self) -> int:
        """The file's schema version, waiting briefly for a store another process is creating."""
        deadline = time.monotonic() + 5.0
        while True:
            with self._session() as s:
                row = s.get(MetaRow, "schema_version")
            if row is not None and row.value.isdigit():
                return int(row.value)
            if time.monotonic() > deadline:
                raise StoreError(f"{str(self.path)!r} has no readable schema version")
            time.sleep(0.05)

    def _upgrade(self, version: int) -> None:
        """Bring an older file to SCHEMA_VERSION in one transaction, then VACUUM away its dead space."""
        con = sqlite3.connect(self.path, isolation_level=None)  # explicit BEGIN: DDL is transactional
        try:
            con.execute("PRAGMA busy_timeout = 30000")
            con.execute("BEGIN IMMEDIATE")
            try:
                row = con.execute("SELECT value FROM demewalk_meta WHERE key = 'schema_version'").fetchone()
                if row is not None and row[0] == str(SCHEMA_VERSION):  # another process just did it
                    con.execute("ROLLBACK")
                    return
                other = _other_process_on(self.path)
                if other is not None:
                    # An older demewalk still writing this file would fail on the new schema.
                    raise StoreError(
                        f"{str(self.path)!r} has store schema version {version} and must be upgraded to "
                        f"{SCHEMA_VERSION}, but process {other} has it open (a run of an older demewalk?); "
                        f"open it again once that process has finished"
                    )
                _UPGRADES[version](con)
                con.execute("UPDATE demewalk_meta SET value = ? WHERE key = 'schema_version'", (str(SCHEMA_VERSION),))
                con.execute("COMMIT")
            except BaseException:
                if con.in_transaction:  # some errors (disk full) have rolled it back already
                    con.execute("ROLLBACK")
                raise
            try:
                con.execute("VACUUM")
                con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            except sqlite3.Error as err:  # the file is upgraded and sound, only larger than it need be
                warnings.warn(f"store {str(self.path)!r} upgraded but not vacuumed: {err}", stacklevel=4)
        finally:
            con.close()

    @contextlib.contextmanager
    def _guard(self) -> Iterator[None]:
        # Turn the driver's errors (corrupt file, locked database, disk full) into one clear error.
        try:
            yield
        except (sa_exc.DBAPIError, sqlite3.Error) as err:
            orig = getattr(err, "orig", err)
            code = getattr(orig, "sqlite_errorcode", None)
            code = code & 0xFF if isinstance(code, int) else None  # the primary code of an extended one
            if code == sqlite3.SQLITE_FULL:
                # The failed transaction is rolled back whole; everything before it is in the file.
                raise StoreError(
                    f"store {str(self.path)!r}: the disk is full ({_free_space(self.path)} left on its "
                    "filesystem); what was committed is kept: free space and run the same command to resume"
                ) from None
            if code in (sqlite3.SQLITE_CORRUPT, sqlite3.SQLITE_NOTADB):
                raise StoreError(f"store {str(self.path)!r} is damaged ({orig}); restore it from a copy") from None
            raise StoreError(f"store {str(self.path)!r}: {type(orig).__name__}: {orig}") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as err:  # a stored text damaged in place
            raise StoreError(f"store {str(self.path)!r} is damaged (a stored value: {err}); restore it from a "
                             "copy") from None

    def check_integrity(self) -> None:
        """Read every page of the file (SQLite's quick_check); StoreError naming the damage if any.

        It finds damaged page structure (headers, cell pointers, overflow chains, the free list),
        which is what bytes overwritten on disk almost always break; bytes changed inside one row's
        value, with the structure intact, would need checksums the file does not keep.
        """
        with self._guard(), self._engine.connect() as con:
            rows = [str(r[0]) for r in con.exec_driver_sql("PRAGMA quick_check(3)")]
        if rows != ["ok"]:
            # One line: SQLite's report has a line per problem under a "*** in database" heading.
            found = [p.strip() for r in rows for p in r.splitlines() if p.strip() and not p.startswith("***")]
            raise StoreError(
                f"store {str(self.path)!r} is damaged ({'; '.join(found[:3])}); a run in it cannot be resumed "
                "safely: restore the file from a copy"
            )

    @contextlib.contextmanager
    def _tx(self) -> Iterator[Session]:
        with self._guard(), self._session.begin() as s:
            yield s

    @contextlib.contextmanager
    def transaction(self) -> Iterator[Session]:
        """One transaction over the file's tables: a consistent snapshot to read, all or nothing to write.

        For whole-run reads and writes (archives); the driver's errors come out as StoreError.
        """
        with self._tx() as s:
            yield s

    def close(self) -> None:
        """Release the file."""
        self._engine.dispose()
        if not self._closed:
            self._closed = True
            self._forget()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- runs ---------------------------------------------------------------------------------

    def create_run(self, name: str, cfg: RunConfig, founders: Population) -> int:
        """A new run with its config, root seed and founding population; returns its id."""
        now = time.time()
        with self._tx() as s:
            if s.scalar(select(RunRow.id).where(RunRow.name == name)) is not None:
                raise StoreError(f"a run named {name!r} already exists in {str(self.path)!r}")
            row = RunRow(
                name=name,
                config_json=cfg.canonical_json(),
                config_digest=cfg.digest(),
                root_seed=cfg.seed,
                created_at=now,
                schema_version=SCHEMA_VERSION,
                generation=founders.generation,
                next_individual_id=founders.next_id,
            )
            s.add(row)
            s.flush()
            self._insert_population(s, row.id, founders, now)
            return row.id

    def run(self, run_id: int) -> RunRecord:
        """The run with this id."""
        with self._tx() as s:
            return _run_rec(self._run_row(s, run_id))

    def run_by_name(self, name: str) -> RunRecord:
        """The run with this name."""
        with self._tx() as s:
            row = s.scalar(select(RunRow).where(RunRow.name == name))
            if row is None:
                raise StoreError(f"no run named {name!r} in {str(self.path)!r}")
            return _run_rec(row)

    def runs(self) -> tuple[RunRecord, ...]:
        """Every run in the file, by id."""
        with self._tx() as s:
            return tuple(_run_rec(r) for r in s.scalars(select(RunRow).order_by(RunRow.id)))

    def change_config(self, run_id: int, cfg: RunConfig, note: str = "") -> ConfigChangeRecord:
        """Replace a run's config from its current generation on, and record the change."""
        now = time.time()
        with self._tx() as s:
            run = self._run_row(s, run_id)
            rec = ConfigChangeRecord(
                run_id, run.generation, now, run.config_digest, cfg.digest(), cfg.canonical_json(), note
            )
            s.add(ConfigChangeRow(
                run_id=run_id, generation=rec.generation, changed_at=now, old_digest=rec.old_digest,
                new_digest=rec.new_digest, config_json=rec.config_json, note=note,
            ))
            run.config_json, run.config_digest = rec.config_json, rec.new_digest
            return rec

    def config_changes(self, run_id: int) -> tuple[ConfigChangeRecord, ...]:
        """A run's config changes, oldest first."""
        with self._tx() as s:
            rows = s.scalars(
                select(ConfigChangeRow).where(ConfigChangeRow.run_id == run_id).order_by(ConfigChangeRow.id)
            )
            return tuple(
                ConfigChangeRecord(
                    r.run_id, r.generation, r.changed_at, r.old_digest, r.new_digest, r.config_json, r.note
                )
                for r in rows
            )

    @staticmethod
    def _run_row(s: Session, run_id: int) -> RunRow:
        row = s.get(RunRow, run_id)
        if row is None:
            raise StoreError(f"no run with id {run_id}")
        return row

    # --- population and evaluations -----------------------------------------------------------

    def population(self, run_id: int, generation: int | None = None) -> tuple[IndividualRecord, ...]:
        """The individuals of a generation (default: the current one), by id."""
        with self._tx() as s:
            g = self._run_row(s, run_id).generation if generation is None else generation
            rows = s.execute(
                _with_genome()
                .where(IndividualRow.run_id == run_id, IndividualRow.birth_generation == g)
                .order_by(IndividualRow.id)
            )
            return tuple(_ind_rec(r, genome) for r, genome in rows)

    def individual(self, run_id: int, individual_id: int) -> IndividualRecord:
        """One individual by id."""
        with self._tx() as s:
            found = s.execute(
                _with_genome().where(IndividualRow.run_id == run_id, IndividualRow.id == individual_id)
            ).one_or_none()
            if found is None:
                raise StoreError(f"run {run_id} has no individual {individual_id}")
            return _ind_rec(found[0], found[1])

    def add_evaluation(
        self, run_id: int, individual_id: int, deme: int, generation: int, result: EvalResult
    ) -> bool:
        """Commit one result; False (and nothing written) if that evaluation is already stored."""
        stmt = (
            sqlite_insert(EvaluationRow)
            .values(
                run_id=run_id,
                individual_id=individual_id,
                deme=deme,
                generation=generation,
                job_id=result.job_id,
                score=_finite_or_none(result.score),
                trials=[t.model_dump(exclude={"protocol"}) for t in result.trials],
                worker=result.worker,
                wall_time_s=float(result.wall_time_s),
                created_at=time.time(),
            )
            .on_conflict_do_nothing()
        )
        with self._tx() as s:
            return bool(s.execute(stmt).rowcount)  # type: ignore[attr-defined]

    def evaluations(self, run_id: int, generation: int | None = None) -> tuple[EvaluationRecord, ...]:
        """Evaluations of a generation (default: every generation), by individual id."""
        with self._tx() as s:
            q = select(EvaluationRow).where(EvaluationRow.run_id == run_id)
            if generation is not None:
                q = q.where(EvaluationRow.generation == generation)
            rows = s.scalars(q.order_by(EvaluationRow.individual_id, EvaluationRow.deme))
            return tuple(_eval_rec(r) for r in rows)

    def count_evaluations(self, run_id: int) -> int:
        """Evaluations committed so far in a run."""
        with self._tx() as s:
            return self._count_evaluations(s, run_id)

    @classmethod
    def _count_evaluations(cls, s: Session, run_id: int) -> int:
        # Every individual of a completed generation was evaluated once, so completed generations
        # count by their size: retention may have dropped most of their evaluation rows.
        done = s.scalar(
            select(func.coalesce(func.sum(GenerationRow.n_individuals), 0))
            .where(GenerationRow.run_id == run_id, GenerationRow.completed_at.is_not(None))
        )
        current = s.scalar(
            select(func.count()).select_from(EvaluationRow)
            .where(EvaluationRow.run_id == run_id, EvaluationRow.generation == cls._run_row(s, run_id).generation)
        )
        return int(done or 0) + int(current or 0)

    def best(self, run_id: int, deme: int) -> tuple[IndividualRecord, EvaluationRecord] | None:
        """The best-scoring individual of a deme whose genome is still stored, from its latest generation."""
        stored = (GenomeRow.run_id == EvaluationRow.run_id) & (GenomeRow.individual_id == EvaluationRow.individual_id)
        with self._tx() as s:
            latest = s.scalar(
                select(func.max(EvaluationRow.generation))
                .join(GenomeRow, stored)
                .where(EvaluationRow.run_id == run_id, EvaluationRow.deme == deme, EvaluationRow.score.is_not(None))
            )
            if latest is None:
                return None
            ind, ev, genome = s.execute(
                select(IndividualRow, EvaluationRow, GenomeRow.genome)
                .join(EvaluationRow, (IndividualRow.run_id == EvaluationRow.run_id)
                      & (IndividualRow.id == EvaluationRow.individual_id))
                .join(GenomeRow, stored)
                .where(EvaluationRow.run_id == run_id, EvaluationRow.deme == deme,
                       EvaluationRow.generation == latest, EvaluationRow.score.is_not(None))
                .order_by(EvaluationRow.score.desc(), IndividualRow.id)
                .limit(1)
            ).one()
            return _ind_rec(ind, genome), _eval_rec(ev)

    # --- a generation's life cycle ----------------------------------------------------------------

    def commit_generation(self, run_id: int, adv: Advance, *, retention: str = "population_and_best") -> None:
        """Write one life cycle in one transaction: statistics, events, the next population.

        With retention "population_and_best" the genomes of the generation just scored are
        dropped, except its best per deme.
        """
        if retention not in RETENTIONS:
            raise ValueError(f"retention must be one of {RETENTIONS}, got {retention!r}")
        now = time.time()
        g = adv.generation
        with self._tx() as s:
            run = self._run_row(s, run_id)
            if run.generation != g:
                raise StoreError(
                    f"run {run_id} is at generation {run.generation}; refusing to commit the life cycle "
                    f"of generation {g} (stale or repeated)"
                )
            n_evals = self._count_evaluations(s, run_id)
            if adv.stats:
                s.execute(sqlite_insert(DemeStatRow), [
                    {
                        "run_id": run_id, "generation": g, "deme": st.deme, "occupancy": st.occupancy,
                        "n_eligible": st.n_eligible, "n_offspring": st.n_offspring, "mean": st.mean,
                        "max": st.max, "min": st.min, "threshold": _finite_or_none(st.threshold),
                        "best_individual": st.best_id,
                    }
                    for st in adv.stats
                ])
            if adv.migrations:
                s.execute(sqlite_insert(MigrationRow), [
                    {
                        "run_id": run_id, "generation": g, "individual_id": m.individual_id,
                        "from_deme": m.from_deme, "to_deme": m.to_deme,
                        "from_position": m.from_position, "to_position": m.to_position,
                    }
                    for m in adv.migrations
                ])
            for inv in adv.invasions:
                s.execute(
                    sqlite_insert(InvasionRow).values(
                        run_id=run_id, deme=inv.deme, generation=g, evaluations_so_far=n_evals,
                        individual_id=inv.individual_id, score=inv.score,
                    ).on_conflict_do_nothing()  # only the first invasion of a deme is kept
                )
            s.execute(
                update(GenerationRow)
                .where(GenerationRow.run_id == run_id, GenerationRow.generation == g)
                .values(completed_at=now)
            )
            if retention == "population_and_best":
                keep = [st.best_id for st in adv.stats if st.best_id is not None]
                scored = select(IndividualRow.id).where(IndividualRow.run_id == run_id,
                                                        IndividualRow.birth_generation == g)
                s.execute(
                    delete(GenomeRow)
                    .where(GenomeRow.run_id == run_id, GenomeRow.individual_id.in_(scored),
                           GenomeRow.individual_id.not_in(keep))
                )
                # The scored generation's evaluations go too, but for each deme's best: statistics,
                # events and the evaluation count (generation sizes) keep what the plots need.
                s.execute(
                    delete(EvaluationRow)
                    .where(EvaluationRow.run_id == run_id, EvaluationRow.generation == g,
                           EvaluationRow.individual_id.not_in(keep))
                )
            self._insert_population(s, run_id, adv.population, now)
            run.generation = adv.population.generation
            run.next_individual_id = adv.population.next_id

    @staticmethod
    def _insert_population(s: Session, run_id: int, pop: Population, now: float) -> None:
        s.add(GenerationRow(
            run_id=run_id, generation=pop.generation, n_individuals=len(pop.individuals), created_at=now
        ))
        if not pop.individuals:
            return
        s.execute(sqlite_insert(IndividualRow), [
            {
                "run_id": run_id, "id": i.id, "birth_generation": i.birth_generation, "deme": i.deme,
                "position": i.position,
                "parent_a": i.parents[0] if i.parents else None,
                "parent_b": i.parents[1] if i.parents else None,
            }
            for i in pop.individuals
        ])
        s.execute(sqlite_insert(GenomeRow), [
            {"run_id": run_id, "individual_id": i.id, "genome": genome_bytes(i.genome)} for i in pop.individuals
        ])

    # --- statistics and events ------------------------------------------------------------------

    def generations(self, run_id: int) -> tuple[GenerationRecord, ...]:
        """Every generation of a run, oldest first."""
        with self._tx() as s:
            rows = s.scalars(
                select(GenerationRow).where(GenerationRow.run_id == run_id).order_by(GenerationRow.generation)
            )
            return tuple(
                GenerationRecord(r.run_id, r.generation, r.n_individuals, r.created_at, r.completed_at)
                for r in rows
            )

    def deme_stats(self, run_id: int, generation: int | None = None) -> tuple[DemeStatRecord, ...]:
        """Per-deme statistics of one generation (default: all), by generation then deme."""
        with self._tx() as s:
            q = select(DemeStatRow).where(DemeStatRow.run_id == run_id)
            if generation is not None:
                q = q.where(DemeStatRow.generation == generation)
            rows = s.scalars(q.order_by(DemeStatRow.generation, DemeStatRow.deme))
            return tuple(_stat_rec(r) for r in rows)

    def migrations(self, run_id: int, generation: int | None = None) -> tuple[MigrationRecord, ...]:
        """Migration events, in the order they happened."""
        with self._tx() as s:
            q = select(MigrationRow).where(MigrationRow.run_id == run_id)
            if generation is not None:
                q = q.where(MigrationRow.generation == generation)
            rows = s.scalars(q.order_by(MigrationRow.id))
            return tuple(
                MigrationRecord(r.run_id, r.generation, r.individual_id, r.from_deme, r.to_deme,
                                r.from_position, r.to_position)
                for r in rows
            )

    def invasions(self, run_id: int) -> tuple[InvasionRecord, ...]:
        """The first invasion of each deme, by deme."""
        with self._tx() as s:
            q = select(InvasionRow).where(InvasionRow.run_id == run_id).order_by(InvasionRow.deme)
            rows = s.scalars(q)
            return tuple(
                InvasionRecord(r.run_id, r.deme, r.generation, r.evaluations_so_far, r.individual_id, r.score)
                for r in rows
            )


def _v1_to_v2(con: sqlite3.Connection) -> None:
    """Move version 1's genome column into the genomes table (inside the caller's transaction)."""
    table = Base.metadata.tables[GenomeRow.__tablename__]  # the DDL create_all emits, so both agree
    con.execute(str(CreateTable(table).compile(dialect=sqlite_dialect.dialect())))
    con.execute(
        "INSERT INTO genomes (run_id, individual_id, genome) "
        "SELECT run_id, id, genome FROM individuals WHERE genome IS NOT NULL"
    )
    con.execute("ALTER TABLE individuals DROP COLUMN genome")


# The step from each older schema version to the current one.
_UPGRADES: Final[dict[int, Callable[[sqlite3.Connection], None]]] = {1: _v1_to_v2}

_SHM_DMS_BYTE: Final = 128  # SQLite's unix VFS: each connection in WAL mode read-locks this byte of -shm


def _other_process_on(path: Path) -> int | None:
    """The pid of another process with this WAL-mode SQLite file open, if any (Linux; else None)."""
    shm = path.with_name(path.name + "-shm")
    if sys.platform != "linux" or not shm.exists():
        return None
    import fcntl  # POSIX only

    fd = os.open(shm, os.O_RDONLY)
    try:
        query = struct.pack("hhqqi4x", fcntl.F_WRLCK, os.SEEK_SET, _SHM_DMS_BYTE, 1, 0)
        kind, _whence, _start, _len, pid = struct.unpack("hhqqi4x", fcntl.fcntl(fd, fcntl.F_GETLK, query))
    except OSError:
        return None
    finally:
        os.close(fd)
    return None if kind == fcntl.F_UNLCK else pid  # this process's own locks never show


def _free_space(path: Path) -> str:
    """The space left on the filesystem that holds path, for a message."""
    try:
        st = os.statvfs(path.parent)
    except OSError:
        return "unknown space"
    return f"{st.f_bavail * st.f_frsize / 1e6:.1f} MB"


def _on_connect(dbapi_conn: Any, _record: Any) -> None:
    cur = dbapi_conn.cursor()
    try:
        cur.execute("PRAGMA busy_timeout = 30000")  # ms: readers (status, plots) may hold the file
        cur.execute("PRAGMA journal_mode = WAL")
        cur.execute("PRAGMA synchronous = NORMAL")
        cur.execute("PRAGMA foreign_keys = ON")
    finally:
        cur.close()

