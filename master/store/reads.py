"""The store's reads: runs, populations, evaluations, statistics and events, each as frozen records.

Each read is one transaction; a missing run or individual is a StoreError naming it.
"""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session
from sqlalchemy.sql import Select

from demewalk.master.store.file import StoreFile
from demewalk.master.store.records import (
    ConfigChangeRecord,
    DemeStatRecord,
    EvaluationRecord,
    GenerationRecord,
    IndividualRecord,
    InvasionRecord,
    MigrationRecord,
    RunRecord,
    config_change_record,
    evaluation_record,
    individual_record,
    run_record,
    stat_record,
)
from demewalk.master.store.schema import (
    ConfigChangeRow,
    DemeStatRow,
    EvaluationRow,
    GenerationRow,
    GenomeRow,
    IndividualRow,
    InvasionRow,
    MigrationRow,
    RunRow,
    StoreError,
)


def with_genome() -> Select[tuple[IndividualRow, bytes | None]]:
    """Individuals with their genome, None where pruned: select it, then filter and order."""
    return select(IndividualRow, GenomeRow.genome).outerjoin(
        GenomeRow, (GenomeRow.run_id == IndividualRow.run_id) & (GenomeRow.individual_id == IndividualRow.id)
    )


class StoreReads(StoreFile):
    """A store file's reads; Store adds the writes."""

    # --- runs ---------------------------------------------------------------------------------

    def run(self, run_id: int) -> RunRecord:
        """The run with this id."""
        with self._tx() as s:
            return run_record(self._run_row(s, run_id))

    def run_by_name(self, name: str) -> RunRecord:
        """The run with this name."""
        with self._tx() as s:
            row = s.scalar(select(RunRow).where(RunRow.name == name))
            if row is None:
                raise StoreError(f"no run named {name!r} in {str(self.path)!r}")
            return run_record(row)

    def runs(self) -> tuple[RunRecord, ...]:
        """Every run in the file, by id."""
        with self._tx() as s:
            return tuple(run_record(r) for r in s.scalars(select(RunRow).order_by(RunRow.id)))

    def only_run(self, hint: str) -> RunRecord | None:
        """The file's only run, None in a file of none: what a command given no run name works on.
        For a file of several, a StoreError naming them all and then `hint` (what the user is to
        do): every command refuses the same way, for shown one run of several, a user could take its
        figures for those of the run meant, or start a new run beside them."""
        runs = self.runs()
        if len(runs) > 1:
            raise StoreError(f"{str(self.path)!r} holds {len(runs)} runs "
                             f"({', '.join(repr(r.name) for r in runs)}); {hint}")
        return runs[0] if runs else None

    def config_changes(self, run_id: int) -> tuple[ConfigChangeRecord, ...]:
        """A run's config changes, oldest first."""
        with self._tx() as s:
            rows = s.scalars(
                select(ConfigChangeRow).where(ConfigChangeRow.run_id == run_id).order_by(ConfigChangeRow.id)
            )
            return tuple(config_change_record(r) for r in rows)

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
                with_genome()
                .where(IndividualRow.run_id == run_id, IndividualRow.birth_generation == g)
                .order_by(IndividualRow.id)
            )
            return tuple(individual_record(r, genome) for r, genome in rows)

    def individual(self, run_id: int, individual_id: int) -> IndividualRecord:
        """One individual by id."""
        with self._tx() as s:
            found = s.execute(
                with_genome().where(IndividualRow.run_id == run_id, IndividualRow.id == individual_id)
            ).one_or_none()
            if found is None:
                raise StoreError(f"run {run_id} has no individual {individual_id}")
            return individual_record(found[0], found[1])

    def evaluations(self, run_id: int, generation: int | None = None) -> tuple[EvaluationRecord, ...]:
        """Evaluations of a generation (default: every generation), by individual id."""
        with self._tx() as s:
            q = select(EvaluationRow).where(EvaluationRow.run_id == run_id)
            if generation is not None:
                q = q.where(EvaluationRow.generation == generation)
            rows = s.scalars(q.order_by(EvaluationRow.individual_id, EvaluationRow.deme))
            return tuple(evaluation_record(r) for r in rows)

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
            return individual_record(ind, genome), evaluation_record(ev)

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
            return tuple(stat_record(r) for r in rows)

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

