"""The store's tables: SQLAlchemy 2.0 typed models of one SQLite file, its schema version and its error.

Every row is keyed by run id, so several runs share a file. A failed evaluation's score is NULL
(SQLite cannot hold NaN). Genomes are raw little-endian float32, the wire format, in their own
table so that pruning one deletes its row and frees whole pages for the next ones (a NULLed blob
in the individuals row left ~1.6 KB of every individual ever born in the file).

A change here is a change of SCHEMA_VERSION, with its upgrade in migrations.py.
"""

from __future__ import annotations

from typing import Any, Final

import numpy as np
import numpy.typing as npt
from sqlalchemy import JSON, Float, ForeignKey, ForeignKeyConstraint, Index, Integer, LargeBinary, String, Text
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

from demewalk.common.errors import CliError

SCHEMA_VERSION: Final = 3


class StoreError(CliError, RuntimeError):
    """The store cannot do what was asked: wrong file, newer schema, unknown run, stale write."""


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
    """A run's config replaced from some generation on: the config before (NULL where lost) and after.

    Stores of schema 2 and before kept only the old config's digest; their old config can be
    supplied later, proved by that digest (Store.supply_old_config).
    """

    __tablename__ = "config_changes"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), index=True)
    generation: Mapped[int] = mapped_column(Integer)
    changed_at: Mapped[float] = mapped_column(Float)
    old_digest: Mapped[str] = mapped_column(String(64))
    new_digest: Mapped[str] = mapped_column(String(64))
    config_json: Mapped[str] = mapped_column(Text)  # the new config
    note: Mapped[str] = mapped_column(Text, default="")
    old_config_json: Mapped[str | None] = mapped_column(Text, nullable=True)  # NULL: not known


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


def genome_bytes(genome: npt.ArrayLike) -> bytes:
    """A genome as stored and sent: raw little-endian float32."""
    return np.ascontiguousarray(genome, dtype="<f4").tobytes()

