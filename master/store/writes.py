"""The store's writes: runs and their config changes, evaluations, and a generation's life cycle.

Each write is one transaction (`with Session.begin()`); a generation's life cycle is written in
one, so a killed master leaves either all of it or none. An evaluation already stored is not
written again (the first result of a job wins), and a life cycle for a generation the run has
passed is refused.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Final

from sqlalchemy import delete, select, update
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session

from demewalk.common.config import RunConfig
from demewalk.common.messages import EvalResult
from demewalk.master.lifecycle import Advance, Population
from demewalk.master.store.reads import StoreReads
from demewalk.master.store.records import ConfigChangeRecord, config_change_record
from demewalk.master.store.schema import (
    SCHEMA_VERSION,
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
    genome_bytes,
)

#: Ids per IN (...) of a query: well under SQLite's limit on bound variables.
_IN_CHUNK: Final = 500

RETENTIONS: Final = ("population_and_best", "all")


def _finite_or_none(x: float | None) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


class Store(StoreReads):
    """One SQLite file holding any number of runs: its reads and writes. Use as a context manager, or call close()."""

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

    def change_config(self, run_id: int, cfg: RunConfig, note: str = "") -> ConfigChangeRecord:
        """Replace a run's config from its current generation on, and record the change with both configs."""
        now = time.time()
        with self._tx() as s:
            run = self._run_row(s, run_id)
            rec = ConfigChangeRecord(
                run_id, run.generation, now, run.config_digest, cfg.digest(), cfg.canonical_json(), note,
                run.config_json,
            )
            s.add(ConfigChangeRow(
                run_id=run_id, generation=rec.generation, changed_at=now, old_digest=rec.old_digest,
                new_digest=rec.new_digest, config_json=rec.config_json, note=note,
                old_config_json=rec.old_config_json,
            ))
            run.config_json, run.config_digest = rec.config_json, rec.new_digest
            return rec

    def supply_old_config(self, cfg: RunConfig, run_id: int | None = None) -> tuple[ConfigChangeRecord, ...]:
        """Fill in cfg as the old config of every change (of run_id, or of any run) that left it unrecorded.

        Stores of schema 2 and before kept of a change only the old config's digest; a config with
        exactly that digest is that config, so only such a change takes cfg. Returns the changes
        filled, oldest first (none if they all hold it already); a digest that no change left is a
        StoreError naming the digests that changes did leave.
        """
        digest = cfg.digest()
        with self._tx() as s:
            q = select(ConfigChangeRow).order_by(ConfigChangeRow.run_id, ConfigChangeRow.id)
            where = repr(str(self.path))
            if run_id is not None:
                where = f"run {self._run_row(s, run_id).name!r}"
                q = q.where(ConfigChangeRow.run_id == run_id)
            rows = list(s.scalars(q))
            mine = [r for r in rows if r.old_digest == digest]
            if not mine:
                left = sorted({r.old_digest[:12] for r in rows})
                raise StoreError(
                    f"no config change of {where} left config {digest[:12]}, so it cannot be supplied; "
                    + (f"the changes left {', '.join(left)}" if left else "it has no config change")
                )
            filled = [r for r in mine if r.old_config_json is None]
            text = cfg.canonical_json()
            for r in filled:
                r.old_config_json = text
            s.flush()
            return tuple(config_change_record(r) for r in filled)

    def add_evaluation(
        self, run_id: int, individual_id: int, deme: int, generation: int, result: EvalResult
    ) -> bool:
        """Commit one result; False (and nothing written) if that evaluation is already stored."""
        return self.add_evaluations(run_id, generation, [(individual_id, deme, result)])[0]

    def add_evaluations(
        self, run_id: int, generation: int, items: Sequence[tuple[int, int, EvalResult]]
    ) -> list[bool]:
        """Commit results (individual id, deme, result) of one generation in one transaction; for
        each, False (and nothing written for it) if that evaluation is already stored, or comes
        earlier in `items`. One commit for many results is what lets the master keep up with a
        large cluster; so is one statement for all of them (an executemany, not one compiled
        insert per result: ten times the results per second)."""
        now = time.time()
        out: list[bool] = []
        with self._tx() as s:
            ids = sorted({individual_id for individual_id, _, _ in items})
            seen: set[tuple[int, int]] = set()
            for k in range(0, len(ids), _IN_CHUNK):
                seen.update((int(i), int(d)) for i, d in s.execute(
                    select(EvaluationRow.individual_id, EvaluationRow.deme).where(
                        EvaluationRow.run_id == run_id, EvaluationRow.individual_id.in_(ids[k:k + _IN_CHUNK]))))
            rows: list[dict[str, object]] = []
            for individual_id, deme, result in items:
                key = (individual_id, deme)
                out.append(key not in seen)
                if key in seen:
                    continue
                seen.add(key)
                rows.append({
                    "run_id": run_id, "individual_id": individual_id, "deme": deme, "generation": generation,
                    "job_id": result.job_id, "score": _finite_or_none(result.score),
                    "trials": [t.model_dump(exclude={"protocol"}) for t in result.trials],
                    "worker": result.worker, "wall_time_s": float(result.wall_time_s), "created_at": now,
                })
            if rows:
                # The master is its runs' only writer, so nothing comes between the read above and
                # this insert; the conflict clause is there all the same.
                s.execute(sqlite_insert(EvaluationRow).on_conflict_do_nothing(), rows)
        return out

    def forget_evaluations(self, run_id: int, generations: Sequence[int]) -> int:
        """Delete the evaluations of these generations (for a scratch copy that replays them, as
        `demewalk bench scale` does); how many were deleted. Never used on a run that goes on."""
        with self._tx() as s:
            res = s.execute(delete(EvaluationRow).where(EvaluationRow.run_id == run_id,
                                                        EvaluationRow.generation.in_(list(generations))))
            return int(res.rowcount)  # type: ignore[attr-defined]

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

