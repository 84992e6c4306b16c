"""What the store's reads return: frozen records, never ORM rows, and the conversions from rows.

A record outlives its session and cannot write back; a caller holding one holds plain values.
"""

from __future__ import annotations

from dataclasses import dataclass

from demewalk.common.config import RunConfig
from demewalk.master.store.schema import ConfigChangeRow, DemeStatRow, EvaluationRow, IndividualRow, RunRow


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
    """A config change as stored: from `generation` on the run's config was config_json, before it old_config_json."""

    run_id: int
    generation: int  # the first generation evaluated under the new config
    changed_at: float  # unix time, s
    old_digest: str
    new_digest: str
    config_json: str  # the new config
    note: str
    old_config_json: str | None = None  # the old config; None where a store of schema 2 or before lost it

    def config(self) -> RunConfig:
        """The new config, validated."""
        return RunConfig.from_stored(self.config_json)

    def old_config(self) -> RunConfig | None:
        """The old config, validated; None where it is not known."""
        return None if self.old_config_json is None else RunConfig.from_stored(self.old_config_json)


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


def run_record(r: RunRow) -> RunRecord:
    """A run row as a record."""
    return RunRecord(
        r.id, r.name, r.config_json, r.config_digest, r.root_seed, r.created_at, r.schema_version,
        r.generation, r.next_individual_id,
    )


def config_change_record(r: ConfigChangeRow) -> ConfigChangeRecord:
    """A config change row as a record."""
    return ConfigChangeRecord(
        r.run_id, r.generation, r.changed_at, r.old_digest, r.new_digest, r.config_json, r.note, r.old_config_json
    )


def individual_record(r: IndividualRow, genome: bytes | None) -> IndividualRecord:
    """An individual row, with its genome (None: pruned), as a record."""
    parents = None if r.parent_a is None or r.parent_b is None else (r.parent_a, r.parent_b)
    return IndividualRecord(r.run_id, r.id, r.birth_generation, r.deme, r.position, parents, genome)


def evaluation_record(r: EvaluationRow) -> EvaluationRecord:
    """An evaluation row as a record, its trials parsed from their stored JSON."""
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


def stat_record(r: DemeStatRow) -> DemeStatRecord:
    """A deme statistics row as a record."""
    return DemeStatRecord(
        r.run_id, r.generation, r.deme, r.occupancy, r.n_eligible, r.n_offspring, r.mean, r.max, r.min,
        r.threshold, r.best_individual,
    )

