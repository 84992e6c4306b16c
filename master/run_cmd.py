"""`demewalk run`: start or resume a run in a SQLite file and evaluate it on this machine.

A run is found by name in the database; if it exists it is resumed with its stored config (a
different --config/--set is refused unless --allow-config-change, and then recorded). Progress is
printed as the run goes: a line per generation with the evaluation rate and, per occupied deme,
its occupancy, mean and best score and threshold, and the highest deme reached so far.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from common.config import ConfigError, RunConfig
from common.genome import GenomeLayout
from master.engine import Engine, GenerationReport, start_run, stop_on_sigint
from master.local import LocalEvaluator
from master.store import Store, StoreError

#: The demonstration `make run` performs: small enough to finish in about two minutes here.
DEMO_GENERATIONS = 12


@dataclass(frozen=True, slots=True)
class RunOutcome:
    """Where a `demewalk run` left its run."""

    db: Path
    run_name: str
    run_id: int
    generation: int
    stopped: bool


def _fmt(x: float | None) -> str:
    if x is None or not math.isfinite(x):
        return "-"
    return f"{x:.2f}"


class ProgressPrinter:
    """Prints a line per generation; keeps the highest deme reached and the evaluation rate."""

    def __init__(self, out: TextIO = sys.stdout) -> None:
        self.out = out
        self.highest = 0
        self.t_last = time.perf_counter()

    def __call__(self, rep: GenerationReport) -> None:
        now = time.perf_counter()
        rate = rep.n_dispatched / rep.evaluate_s if rep.evaluate_s > 0 else 0.0
        self.t_last = now
        occupied = [s for s in rep.stats if s.occupancy > 0]
        if occupied:
            self.highest = max(self.highest, max(s.deme for s in occupied))
        for inv in rep.invasions:
            print(f"  ** deme {inv.deme} invaded in generation {rep.generation} "
                  f"(founder {inv.individual_id}, score {inv.score:.2f})", file=self.out)
        demes = "  ".join(
            f"d{s.deme}:{s.occupancy} mean {_fmt(s.mean)} best {_fmt(s.max)} thr {_fmt(s.threshold)}"
            for s in occupied
        )
        print(f"gen {rep.generation:5d} | {rep.n_dispatched:4d} evals {rate:6.1f}/s | highest deme "
              f"{self.highest:2d} | {demes}", file=self.out, flush=True)


def open_or_start(store: Store, cfg: RunConfig | None, name: str, allow_change: bool) -> tuple[int, RunConfig]:
    """The run's id and config: resumed if the file has it, else started from cfg (or defaults)."""
    try:
        rec = store.run_by_name(name)
    except StoreError:
        rec = None
    if rec is None:
        cfg = cfg or RunConfig()
        run_id = start_run(store, cfg, GenomeLayout.from_config(cfg.trajectory, cfg.network), name)
        return run_id, cfg
    stored = rec.config()
    if cfg is None or cfg.digest() == stored.digest():
        return rec.id, stored
    if not allow_change:
        raise ConfigError(
            f"run {name!r} in {str(store.path)!r} was made with config {stored.digest()[:12]}; the given "
            f"config is {cfg.digest()[:12]}. Resume without --config/--set, use another --run name, or "
            "pass --allow-config-change to change it (the change is recorded)"
        )
    return rec.id, cfg


def run_local(
    db: Path,
    cfg: RunConfig | None,
    *,
    name: str,
    generations: int,
    processes: int,
    single_process: bool,
    allow_change: bool = False,
    out: TextIO = sys.stdout,
) -> RunOutcome:
    """Start or resume run `name` in db and advance it until `generations` life cycles are done."""
    db.parent.mkdir(parents=True, exist_ok=True)
    with Store(db) as store:
        run_id, run_cfg = open_or_start(store, cfg, name, allow_change)
        rec = store.run(run_id)
        layout = GenomeLayout.from_config(run_cfg.trajectory, run_cfg.network)
        mode = "in this process" if single_process else f"{processes or 'one per core'} worker process(es)"
        print(f"run {name!r} (id {run_id}) in {db}: generation {rec.generation}, target {generations}, "
              f"config {run_cfg.digest()[:12]}, evaluating {mode}", file=out, flush=True)
        with LocalEvaluator(run_cfg, processes, in_process=single_process) as evaluator:
            engine = Engine(store, run_id, run_cfg, layout, evaluator, allow_config_change=allow_change,
                            on_generation=ProgressPrinter(out))
            with stop_on_sigint(engine):
                progress = engine.run(generations)
        if progress.stopped:
            print(f"stopped at generation {progress.generation}; run the same command again to resume",
                  file=out)
        return RunOutcome(db, name, run_id, progress.generation, progress.stopped)
