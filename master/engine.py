"""The master's run loop, transport-agnostic: evaluate a generation, then advance it.

`Engine` turns the current generation's unevaluated individuals into EvalJobs, hands them to an
`evaluate_batch` callable (local processes, Zenoh, a fake in tests) and commits each result as
it arrives, in whatever order. Once every individual has a score it runs the pure life cycle and
commits the next generation in one transaction.

Resume is exact because nothing the engine computes depends on arrival order or on process
memory: each step reloads the generation from the store, scores are used in id order, and the
life cycle's Generator depends only on (root seed, generation). A restarted engine dispatches
only the jobs whose results were not committed.
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from demewalk.common.config import RunConfig
from demewalk.common.deme_tests import ladder
from demewalk.common.genome import GenomeLayout
from demewalk.common.messages import N_TRIALS, EvalJob, EvalResult
from demewalk.common.seeding import founders_rng, lifecycle_rng, trial_seeds
from demewalk.master import demes
from demewalk.master.demes import Ladder
from demewalk.master.growth import grow_if_due
from demewalk.master.lifecycle import Advance, DemeStats, Individual, Invasion, Population, advance, found, found_from
from demewalk.master.store import ConfigChangeRecord, IndividualRecord, RunRecord, Store

EvaluateBatch = Callable[[list[EvalJob]], Iterator[EvalResult]]

#: Results are committed in one transaction per this many seconds of arrivals (s) ...
COMMIT_EVERY_S = 0.05
#: ... or per this many results, whichever comes first.
COMMIT_MAX = 512


class EngineError(RuntimeError):
    """The run cannot go on as asked (config mismatch, missing results, unresolvable thresholds)."""


def individual_of(job: EvalJob) -> int:
    """The individual id of an engine job (set by Engine._job; every job the engine issues has one)."""
    if job.individual_id is None:
        raise EngineError(f"job {job.job_id} carries no individual id")
    return job.individual_id


def resolve_thresholds(cfg: RunConfig) -> tuple[float, ...]:
    """Each deme's threshold: the explicit list, or the rule over the run's deme test lengths."""
    evo = cfg.evolution
    if evo.single_deme:
        return (demes.NO_THRESHOLD,) * evo.n_demes  # the control experiment has no thresholds
    if evo.thresholds is not None:
        return demes.thresholds(evo, (), 1.0)
    lengths = [t.length_s for t in ladder(cfg)]
    try:
        return demes.thresholds(evo, lengths, cfg.score.time_weight_per_s)
    except ValueError as err:
        raise EngineError(str(err)) from None


def unfinished_generation(store: Store, run: RunRecord) -> str | None:
    """Why the run's config cannot change now, or None if it can: a change starts at a generation boundary.

    A generation is evaluated under one config (its residents meet the same trial conditions, and
    master/export's config_at gives the whole generation one config), but results the current
    generation already committed were made under the stored config.
    """
    done = len(store.evaluations(run.id, run.generation))
    if not done:
        return None
    return (f"run {run.name!r} stopped within generation {run.generation}: {done} of its evaluations were made "
            f"under config {run.config_digest[:12]}, and a config change starts at a generation boundary. Finish "
            f"that generation first (resume without the change, with --generations {run.generation + 1}), then "
            "resume with the change")


def _n_trials(cfg: RunConfig) -> int:
    return int(getattr(cfg.trial, "n_trials", N_TRIALS))


def start_run(
    store: Store,
    cfg: RunConfig,
    layout: GenomeLayout,
    name: str,
    *,
    thresholds: Sequence[float] | None = None,
    seeds: Sequence[tuple[np.ndarray, int]] = (),
) -> int:
    """Create a run in the store with its founding population (generation 0); returns its id.

    With seeds (genome, deme) the founders grow from those genomes instead of all-zero ones.
    """
    ladder = Ladder.from_config(cfg.evolution, resolve_thresholds(cfg) if thresholds is None else thresholds)
    if seeds:
        founders = found_from(ladder, layout, cfg.evolution, founders_rng(cfg.seed), seeds)
    else:
        founders = found(ladder, layout, cfg.evolution, founders_rng(cfg.seed))
    return store.create_run(name, cfg, founders)


@dataclass(frozen=True, slots=True)
class GenerationReport:
    """What one step did; times in seconds of wall clock."""

    generation: int  # the generation that was scored and advanced
    n_individuals: int
    n_dispatched: int  # jobs sent this step (fewer than n_individuals after a resume)
    n_ignored: int  # results for unknown or already-committed jobs
    stats: tuple[DemeStats, ...]
    n_migrations: int
    invasions: tuple[Invasion, ...]
    evaluate_s: float
    load_s: float  # reading the scored generation back from the store
    lifecycle_s: float  # the pure life cycle
    commit_s: float  # writing the next generation


@dataclass(frozen=True, slots=True)
class RunProgress:
    """Where run() left the run."""

    generation: int  # the current generation (life cycles completed so far)
    steps: int  # life cycles completed by this call
    stopped: bool  # True if the stop event (or a growth) ended it early
    grown: bool = False  # True if the walk grew (master/growth.py): resume it under the stored config


class Engine:
    """Runs one stored run forward. Set `engine.stop` (a threading.Event) to stop between results."""

    def __init__(
        self,
        store: Store,
        run_id: int,
        cfg: RunConfig,
        layout: GenomeLayout,
        evaluate_batch: EvaluateBatch,
        *,
        thresholds: Sequence[float] | None = None,
        allow_config_change: bool = False,
        on_generation: Callable[[GenerationReport], None] | None = None,
        foresee: Callable[[Sequence[int]], None] | None = None,
    ) -> None:
        self.store = store
        self.run_id = run_id
        self.cfg = cfg
        self.layout = layout
        self.evaluate_batch = evaluate_batch
        self.on_generation = on_generation
        #: Told, once a generation's jobs are out, the trial seeds the next one will probably need
        #: (the transport may prepare their pre-walks meanwhile); never changes what is computed.
        self.foresee = foresee
        self.stop = threading.Event()
        run = store.run(run_id)
        if run.config_digest != cfg.digest():
            if not allow_config_change:
                raise EngineError(
                    f"run {run.name!r} was stored with config {run.config_digest[:12]}, not "
                    f"{cfg.digest()[:12]}; pass allow_config_change=True to change it (recorded)"
                )
            if (why := unfinished_generation(store, run)) is not None:
                raise EngineError(why)
            store.change_config(run_id, cfg, note="engine started with a changed config")
        self.name = run.name
        self.root_seed = run.root_seed
        self.digest = cfg.digest()
        self.ladder = Ladder.from_config(
            cfg.evolution, resolve_thresholds(cfg) if thresholds is None else thresholds
        )
        self._test_length_s = [t.length_s for t in ladder(cfg)]
        #: The growth this engine recorded (master/growth.py); its transports carry the old digest, so
        #: it then does no more steps.
        self.grown: ConfigChangeRecord | None = None

    def request_stop(self) -> None:
        """Ask the engine to stop after the result being committed (safe from a signal handler)."""
        self.stop.set()

    @property
    def generation(self) -> int:
        """The current generation: the one being (or about to be) evaluated."""
        return self.store.run(self.run_id).generation

    def job_id(self, generation: int, individual_id: int) -> str:
        """The deterministic id of an individual's job."""
        return f"{self.name}:{generation}:{individual_id}"

    def _job(self, generation: int, rec: IndividualRecord) -> EvalJob:
        if rec.genome is None:
            raise EngineError(f"individual {rec.id} of the current generation has no stored genome")
        seeds = trial_seeds(
            self.root_seed, generation, rec.deme, rec.id,
            common_random_numbers=self.cfg.evolution.common_random_numbers, n=_n_trials(self.cfg),
            condition_pool_size=self.cfg.evolution.condition_pool_size,
        )
        return EvalJob(
            run_id=self.name, job_id=self.job_id(generation, rec.id), generation=generation,
            deme=rec.deme, genome=rec.genome, trial_seeds=seeds, config_digest=self.digest, individual_id=rec.id,
        )

    def pending_jobs(self) -> list[EvalJob]:
        """Jobs of the current generation that have no committed result, longest expected work first:
        by their deme's test length, then by individual id (the generation waits for its last job,
        so the long ones must not be handed out last; the order changes nothing that is computed)."""
        g = self.generation
        done = {(e.individual_id, e.deme) for e in self.store.evaluations(self.run_id, g)}
        todo = [r for r in self.store.population(self.run_id, g) if (r.id, r.deme) not in done]
        todo.sort(key=lambda r: (-self._test_length_s[r.deme], r.id))
        return [self._job(g, r) for r in todo]

    def next_conditions(self, jobs: Sequence[EvalJob]) -> tuple[int, ...]:
        """The trial seeds the generation after these jobs' will probably meet, longest test first:
        under common random numbers, those of every deme the jobs are in and of the deme above the
        highest (which may be invaded); none otherwise (seeds are then each individual's own)."""
        evo = self.cfg.evolution
        if not jobs or not evo.common_random_numbers or evo.condition_pool_size > 0:
            return ()
        g = jobs[0].generation + 1
        demes_now = {j.deme for j in jobs}
        top = max(demes_now)
        if top + 1 < evo.n_demes:
            demes_now.add(top + 1)
        out: dict[int, None] = {}
        for d in sorted(demes_now, key=lambda d: (-self._test_length_s[d], d)):
            for s in trial_seeds(self.root_seed, g, d, 0, common_random_numbers=True, n=_n_trials(self.cfg)):
                out.setdefault(s, None)
        return tuple(out)

    def _evaluate(self, generation: int) -> tuple[bool, int, int]:
        """Dispatch and commit the missing results; (complete, dispatched, ignored).

        Results are committed in groups: whatever arrived within COMMIT_EVERY_S of the last commit
        (at most COMMIT_MAX) goes in one transaction, so a slow stream commits each result at once
        and a fast one (a large cluster's) costs one commit per group. A result not yet committed
        when the master dies is evaluated again after the restart, with the same bits.
        """
        jobs = self.pending_jobs()
        if not jobs:
            return True, 0, 0
        by_id = {j.job_id: j for j in jobs}
        arrived: set[str] = set()
        ignored = 0
        buffer: list[tuple[int, int, EvalResult]] = []
        last_commit = time.monotonic()

        def commit() -> None:
            nonlocal ignored, last_commit
            if buffer:
                for (_, _, res), new in zip(buffer, self.store.add_evaluations(self.run_id, generation, buffer),
                                            strict=True):
                    if new:
                        del by_id[res.job_id]
                    else:
                        ignored += 1
                buffer.clear()
            last_commit = time.monotonic()

        results = self.evaluate_batch(jobs)
        if self.foresee is not None:
            self.foresee(self.next_conditions(jobs))
        try:
            for res in results:
                job = by_id.get(res.job_id)
                if job is None or res.run_id != self.name or res.job_id in arrived:
                    ignored += 1  # a duplicate, or a result for someone else's job
                    continue
                arrived.add(res.job_id)
                buffer.append((individual_of(job), job.deme, res))
                everything = len(arrived) == len(jobs)
                if everything or len(buffer) >= COMMIT_MAX or time.monotonic() - last_commit >= COMMIT_EVERY_S:
                    commit()
                if everything or self.stop.is_set():
                    break
        finally:
            commit()
            close = getattr(results, "close", None)
            if callable(close):
                close()  # lets a generator-based transport cancel its leases
        if by_id and not self.stop.is_set():
            raise EngineError(
                f"evaluate_batch ended with {len(by_id)} of {len(jobs)} results of generation "
                f"{generation} missing; the committed ones are kept, a restart dispatches the rest"
            )
        return not by_id, len(jobs), ignored

    def _load(self, generation: int, next_id: int) -> tuple[Population, dict[int, float | None]]:
        records = self.store.population(self.run_id, generation)
        people = []
        for r in records:
            if r.genome is None:
                raise EngineError(f"individual {r.id} of generation {generation} has no stored genome")
            genome = self.layout.from_bytes(r.genome)
            genome.flags.writeable = False
            people.append(Individual(r.id, genome, r.deme, r.position, r.birth_generation, r.parents))
        by_key = {(e.individual_id, e.deme): e.score for e in self.store.evaluations(self.run_id, generation)}
        scores = {r.id: by_key[(r.id, r.deme)] for r in records if (r.id, r.deme) in by_key}
        # Founded demes count as invaded: the home deme, and those a --seed-from run started in.
        founders = records if generation == 0 else self.store.population(self.run_id, 0)
        founded = {r.deme for r in founders}
        invaded = frozenset({self.ladder.home} | founded | {i.deme for i in self.store.invasions(self.run_id)})
        return Population(generation, tuple(people), next_id, invaded), scores

    def step(self) -> GenerationReport | None:
        """Evaluate the current generation and commit its life cycle; None if stopped first."""
        if self.stop.is_set() or self.grown is not None:
            return None
        if self.cfg.evolution.grow_to_middle_steps:
            self.grown = grow_if_due(self.store, self.run_id, self.cfg, self.ladder.thresholds)
            if self.grown is not None:
                return None
        run = self.store.run(self.run_id)
        g = run.generation
        t0 = time.perf_counter()
        complete, dispatched, ignored = self._evaluate(g)
        if not complete:
            return None
        t1 = time.perf_counter()
        pop, scores = self._load(g, run.next_individual_id)
        t2 = time.perf_counter()
        adv: Advance = advance(pop, scores, self.ladder, self.layout, self.cfg.evolution,
                               lifecycle_rng(self.root_seed, g))
        t3 = time.perf_counter()
        self.store.commit_generation(self.run_id, adv, retention=self.cfg.evolution.genome_retention)
        t4 = time.perf_counter()
        report = GenerationReport(
            generation=g, n_individuals=len(pop.individuals), n_dispatched=dispatched, n_ignored=ignored,
            stats=adv.stats, n_migrations=len(adv.migrations), invasions=adv.invasions,
            evaluate_s=t1 - t0, load_s=t2 - t1, lifecycle_s=t3 - t2, commit_s=t4 - t3,
        )
        if self.on_generation is not None:
            self.on_generation(report)
        return report

    def run(self, generations: int, evaluations: int | None = None) -> RunProgress:
        """Advance until the run has completed `generations` life cycles in total, or stop is set.

        With `evaluations`, it also ends at the first generation boundary at which the run has done at
        least that many evaluations in total (an evaluation budget, for comparing runs at equal cost).
        Both targets are absolute, so a restarted engine given the same numbers finishes the same run.
        """
        steps = 0
        while self.generation < generations:
            if evaluations is not None and self.store.count_evaluations(self.run_id) >= evaluations:
                break
            if self.step() is None:
                return RunProgress(self.generation, steps, True, grown=self.grown is not None)
            steps += 1
        return RunProgress(self.generation, steps, False)


class Stoppable(Protocol):
    """Anything a Ctrl-C can ask to stop: an Engine, or every run of a campaign (master/campaign_run.py)."""

    def request_stop(self) -> None: ...


@contextlib.contextmanager
def stop_on_sigint(engine: Stoppable) -> Iterator[None]:
    """While active, a first Ctrl-C asks the engine to stop between results; a second one interrupts."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers can only be installed from the main thread
        return
    previous = signal.getsignal(signal.SIGINT)

    def handler(signum: int, frame: object) -> None:
        engine.request_stop()
        signal.signal(signal.SIGINT, previous)  # a second Ctrl-C is not ignored

    signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
