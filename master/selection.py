"""Choosing a deme's best controller by held-out trials instead of by its in-run score.

The in-run score of a deme's best is the mean of n_trials trials under its generation's common
conditions: the best of the latest generation is the one that did best on one small draw, partly
by luck. Here the stored bests of many generations of the deme (one per generation that has one)
are each tried again on the deme's test under the same N held-out conditions, and the one that
does best there is chosen:

1. the share of conditions in which it survives the whole test,
2. then its mean time survived (s),
3. then its mean trial total (score units),
4. then the later generation.

The selection's conditions must be disjoint from those that later judge the chosen controller,
or the judgement is no longer held out: choosing the best of 50 candidates on the test's own
conditions picks the one luckiest on them, and the test then reports that luck as skill. The
project judges its controllers on held-out conditions of seed TEST_SEED (`demewalk ladder-check
--seed 555`); held_out_seeds(seed, n) is a prefix of held_out_seeds(seed, m) for m > n, so the
same seed would give the same conditions whatever N. Selection therefore refuses that seed, and
defaults to DEFAULT_SEED; any other seed's conditions are independent 63-bit draws, which meet
the test's with a chance of about N * 20 / 2**63.

A second round (finalists) answers the first round's own luck: the best of 50 candidates on N
conditions is partly the luckiest on those N. The K best of the first round are tried on M more
conditions of the same seed (the M after the first N, so disjoint from them), and the one that
does best on all N + M is chosen: an estimate on N + M conditions of a few, for the cost of N of
many.

rank() is a pure function of the trial outcomes; select() is the protocol, its rounds asked for
by a SelectOptions; try_candidates() is the one place trials run,
through master/local's LocalEvaluator, in this process or in spawned worker processes (the results
are the same: a trial is a pure function of genome, test, seed and config); the command line is
master/viz_cli's export.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import closing
from dataclasses import dataclass, replace
from itertools import groupby
from typing import Any, Final

import numpy as np

from demewalk.common.deme_tests import ladder
from demewalk.common.messages import TrialResult
from demewalk.common.seeding import held_out_seeds
from demewalk.master.export import Best, UnknownConfigError, VizError, number_ranges, pick_best
from demewalk.master.local import LocalEvaluator, TrialCase
from demewalk.master.store import RunRecord, Store

#: The seed of the held-out conditions that judge the project's controllers (docs/results.md).
TEST_SEED: Final = 555
#: The default seed of the selection's conditions: anything but TEST_SEED.
DEFAULT_SEED: Final = 777
#: How many of the deme's most recent stored bests are tried, by default.
DEFAULT_CANDIDATES: Final = 50
#: A trial survived the whole test if its time survived reaches the test's length within this (s).
SURVIVED_TOL_S: Final = 1e-9


@dataclass(frozen=True, slots=True)
class Outcome:
    """One candidate's held-out trials on its deme's test."""

    generation: int  # the generation whose best it was
    individual_id: int
    in_run_score: float | None  # its stored score in the run, score units
    test_length_s: float  # the deme's test, from the start of the walk, s
    times_s: tuple[float, ...]  # time survived in each held-out trial, s
    totals: tuple[float, ...]  # each trial's total, score units

    @property
    def n_survived(self) -> int:
        """Trials in which it survived the whole test."""
        return sum(t >= self.test_length_s - SURVIVED_TOL_S for t in self.times_s)

    @property
    def survived_share(self) -> float:
        """Share of the held-out trials in which it survived the whole test, 0..1."""
        return self.n_survived / len(self.times_s)

    @property
    def mean_time_s(self) -> float:
        """Mean time survived over the held-out trials, s."""
        return float(np.mean(self.times_s))

    @property
    def mean_score(self) -> float:
        """Mean trial total over the held-out trials, score units."""
        return float(np.mean(self.totals))


def rank(outcomes: Sequence[Outcome]) -> list[Outcome]:
    """The outcomes best first: by survived share, then mean time, then mean score, then the later generation.

    Candidates equal in all four keep their given order (the sort is stable).
    """
    return sorted(outcomes, key=lambda o: (-o.survived_share, -o.mean_time_s, -o.mean_score, -o.generation))


def selection_seeds(n_conditions: int, seed: int = DEFAULT_SEED) -> tuple[int, ...]:
    """The selection's n_conditions held-out trial seeds; the test's seed is refused (see the module)."""
    if n_conditions < 1:
        raise VizError(f"--select must be at least 1 condition, got {n_conditions}")
    if seed == TEST_SEED:
        raise VizError(f"--select-seed {TEST_SEED} gives the held-out test's own conditions (ladder-check --seed "
                       f"{TEST_SEED}); choosing by them would select on the test set: use another seed "
                       f"(default {DEFAULT_SEED})")
    if seed < 0:
        raise VizError(f"--select-seed must be >= 0, got {seed}")
    return held_out_seeds(seed, n_conditions)


def final_seeds(n_conditions: int, n_final: int, seed: int = DEFAULT_SEED) -> tuple[int, ...]:
    """The second round's n_final seeds: those after the first round's n_conditions, of the same seed."""
    if n_final < 1:
        raise VizError(f"--final-conditions must be at least 1, got {n_final}")
    return selection_seeds(n_conditions + n_final, seed)[n_conditions:]


def candidates(
    store: Store,
    run: RunRecord,
    deme: int,
    since_generation: int | None = None,
    limit: int = DEFAULT_CANDIDATES,
    on_unknown_config: Callable[[int, UnknownConfigError], None] | None = None,
) -> list[Best]:
    """The deme's stored bests, one per generation from since_generation on: the `limit` most recent, oldest first.

    A generation whose best has no stored genome is skipped. So is one evaluated under a config the
    store lost (UnknownConfigError), but only if on_unknown_config is given: it is told each such
    generation, newest first, and the caller says so; without it the error is raised. A deme with
    no stored best at all is pick_best's error; one with none from since_generation on names the
    generations it has (or, if every one was skipped for its config, is that config's error).
    """
    if limit < 1:
        raise VizError(f"--candidates must be at least 1, got {limit}")
    try:
        pick_best(store, run, deme)  # the deme exists and has a stored best, or the usual error
    except UnknownConfigError:
        if on_unknown_config is None:
            raise  # else the loop below meets that best again, and says so
    gens = sorted({s.generation for s in store.deme_stats(run.id)
                   if s.deme == deme and s.best_individual is not None}, reverse=True)
    g0 = 0 if since_generation is None else since_generation
    picked: list[Best] = []
    unknown: UnknownConfigError | None = None
    for g in gens:
        if g < g0 or len(picked) == limit:
            break
        try:
            picked.append(pick_best(store, run, deme, g))
        except UnknownConfigError as err:
            if on_unknown_config is None:
                raise
            unknown = unknown or err
            on_unknown_config(g, err)
        except VizError:  # its genome was pruned
            continue
    if not picked:
        if unknown is not None:
            raise unknown
        raise VizError(f"deme {deme} has no stored best from generation {g0} on; "
                       f"generations with a best of deme {deme}: {number_ranges(gens)}")
    return picked[::-1]


# --------------------------------------------------------------------------------------------
# Running the trials


def _results(bests: Sequence[Best], seeds: tuple[int, ...], processes: int) -> Iterator[tuple[TrialResult, ...]]:
    """Each candidate's trials, in the candidates' order.

    A run's config may change between the candidates' generations: each run of consecutive
    candidates under one config has an evaluator of its own, in at most `processes` workers.
    """
    for _, same in groupby(bests, key=lambda b: b.config.digest()):
        group = list(same)
        workers = min(processes, len(group))
        cases = []
        for b in group:
            assert b.individual.genome is not None  # pick_best gives stored genomes only
            cases.append(TrialCase(b.evaluation.generation, b.evaluation.deme, b.individual.genome))
        with LocalEvaluator(group[0].config, workers, in_process=workers <= 1) as evaluate:
            yield from evaluate.trials(group[0].run.name, cases, seeds)


def try_candidates(
    bests: Sequence[Best],
    seeds: Sequence[int],
    processes: int = 1,
    on_outcome: Callable[[Outcome], None] | None = None,
) -> list[Outcome]:
    """Each candidate's trials on its deme's test under the seeds, in the candidates' order.

    processes > 1 runs them in that many spawned worker processes; the outcomes are the same.
    """
    out: list[Outcome] = []
    # closing: an on_outcome that raises stops the workers now, not when the generator is collected.
    with closing(_results(bests, tuple(seeds), processes)) as results:
        for b, trials in zip(bests, results, strict=True):
            e = b.evaluation
            o = Outcome(e.generation, b.individual.id, e.score, float(ladder(b.config)[e.deme].end_s),
                        tuple(t.time_survived_s for t in trials), tuple(t.total for t in trials))
            out.append(o)
            if on_outcome is not None:
                on_outcome(o)
    return out


# --------------------------------------------------------------------------------------------
# The selection


@dataclass(frozen=True, slots=True, kw_only=True)
class SelectOptions:
    """A selection as asked for (`export --select`): the first round tries the deme's n_candidates
    most recent stored bests (from since_generation on) under n_conditions held-out conditions of
    seed; with n_finalists, a second round tries the first round's n_finalists best under the
    n_final_conditions after those. Trials run in `processes` worker processes (1: this one).

    Checked when made, before anything is read or run: a bad value is a VizError naming its option.
    """

    n_conditions: int
    seed: int = DEFAULT_SEED
    since_generation: int | None = None
    n_candidates: int = DEFAULT_CANDIDATES
    processes: int = 1
    n_finalists: int | None = None
    n_final_conditions: int = 0

    def __post_init__(self) -> None:
        self.seeds()
        if self.n_candidates < 1:
            raise VizError(f"--candidates must be at least 1, got {self.n_candidates}")
        if self.processes < 1:
            raise VizError(f"--processes must be at least 1, got {self.processes}")
        if self.n_finalists is not None:
            if self.n_finalists < 1:
                raise VizError(f"--finalists must be at least 1, got {self.n_finalists}")
            self.final_seeds()

    def seeds(self) -> tuple[int, ...]:
        """The first round's condition seeds."""
        return selection_seeds(self.n_conditions, self.seed)

    def final_seeds(self) -> tuple[int, ...]:
        """The second round's condition seeds (none without finalists)."""
        if self.n_finalists is None:
            return ()
        return final_seeds(self.n_conditions, self.n_final_conditions, self.seed)


def select(
    bests: Sequence[Best],
    opts: SelectOptions,
    on_round: Callable[[int, Sequence[Best]], None] | None = None,
    on_outcome: Callable[[Outcome], None] | None = None,
) -> Selection:
    """The chosen one of the candidates `bests` (candidates(), oldest first) by the protocol of the
    module's docstring: every candidate tried under the first round's conditions and ranked; with
    opts.n_finalists, the first round's best few tried again under the second round's conditions
    and the choice made on the trials of both rounds.

    on_round(round, candidates) is told as each round (1, 2) starts, on_outcome each candidate's
    outcome in it as it comes.
    """
    seeds = opts.seeds()
    if on_round is not None:
        on_round(1, bests)
    first = choose(bests, try_candidates(bests, seeds, opts.processes, on_outcome), len(seeds), opts.seed)
    if opts.n_finalists is None:
        return first
    by_generation = {b.evaluation.generation: b for b in bests}
    again = [by_generation[o.generation] for o in finalists(first, opts.n_finalists)]
    more = opts.final_seeds()
    if on_round is not None:
        on_round(2, again)
    return choose_finalist(first, bests, try_candidates(again, more, opts.processes, on_outcome), len(more))


@dataclass(frozen=True, slots=True)
class Selection:
    """The chosen candidate and how every candidate did (ranked, best first).

    With a second round, finalists holds the first round's best few ranked on all the conditions
    of both rounds (n_conditions + n_final_conditions), and the chosen one is the first of them.
    """

    chosen: Best
    ranked: tuple[Outcome, ...]
    n_conditions: int
    seed: int
    finalists: tuple[Outcome, ...] = ()
    n_final_conditions: int = 0

    @property
    def outcome(self) -> Outcome:
        """The chosen candidate's outcome (on both rounds' conditions, if there was a second)."""
        return self.finalists[0] if self.finalists else self.ranked[0]

    def provenance(self) -> dict[str, Any]:
        """What the controller file's provenance says of the selection."""
        o = self.outcome
        doc: dict[str, Any] = {
            "by": "held-out trials on the deme's test: survived share, then mean time, mean score, later generation",
            "n_conditions": self.n_conditions, "seed": self.seed, "test_length_s": o.test_length_s,
            "candidates": len(self.ranked), "generations": number_ranges([r.generation for r in self.ranked]),
        }
        if self.finalists:
            doc |= {"finalists": len(self.finalists), "final_conditions": self.n_final_conditions,
                    "finalist_generations": number_ranges([f.generation for f in self.finalists])}
        # The chosen one's figures: over both rounds' conditions when there were two.
        doc |= {"survived_share": o.survived_share, "mean_time_s": o.mean_time_s, "mean_score": o.mean_score}
        return {"selection": doc}


def choose(bests: Sequence[Best], outcomes: Sequence[Outcome], n_conditions: int, seed: int) -> Selection:
    """The selection made from these candidates' outcomes (in the same order)."""
    if not bests or len(bests) != len(outcomes):
        raise ValueError(f"{len(bests)} candidates but {len(outcomes)} outcomes")
    ranked = tuple(rank(outcomes))
    by_generation = {b.evaluation.generation: b for b in bests}
    return Selection(by_generation[ranked[0].generation], ranked, n_conditions, seed)


def finalists(first: Selection, n_finalists: int) -> tuple[Outcome, ...]:
    """The first round's n_finalists best outcomes (all of them if there are fewer), best first."""
    if n_finalists < 1:
        raise VizError(f"--finalists must be at least 1, got {n_finalists}")
    return first.ranked[:n_finalists]


def joined(first: Outcome, more: Outcome) -> Outcome:
    """One candidate's outcome on the conditions of both rounds: the first round's trials, then the second's."""
    if (first.generation, first.individual_id) != (more.generation, more.individual_id):
        raise ValueError(f"outcomes of generation {first.generation} and {more.generation} are not one candidate's")
    return replace(first, times_s=first.times_s + more.times_s, totals=first.totals + more.totals)


def choose_finalist(
    first: Selection, bests: Sequence[Best], final_outcomes: Sequence[Outcome], n_final_conditions: int,
) -> Selection:
    """The second round's selection: first's finalists, in its order, with their outcomes on the
    second round's conditions (final_outcomes, in the same order), ranked on both rounds'."""
    picked = first.ranked[:len(final_outcomes)]
    both = tuple(rank([joined(o, f) for o, f in zip(picked, final_outcomes, strict=True)]))
    by_generation = {b.evaluation.generation: b for b in bests}
    return replace(first, chosen=by_generation[both[0].generation], finalists=both,
                   n_final_conditions=n_final_conditions)


def format_table(sel: Selection) -> list[str]:
    """The ranked candidates as text lines, best first; the chosen one marked with '*'.

    With a second round, the first round's table marks its finalists with '+', and a second
    table ranks them on both rounds' conditions, the chosen one first.
    """
    lines = _table(sel.ranked, sel.n_conditions, "+" if sel.finalists else "*", len(sel.finalists) or 1)
    if sel.finalists:
        n = sel.n_conditions + sel.n_final_conditions
        lines += [f"finalists on all {n} conditions ({sel.n_conditions} + {sel.n_final_conditions} more):"]
        lines += _table(sel.finalists, n, "*", 1)
    return lines


def _table(outcomes: Sequence[Outcome], n: int, mark: str, n_marked: int) -> list[str]:
    lines = [f"{'':1} {'generation':>10} {'individual':>10} {'in-run score':>12} {'survived':>8} "
             f"{'of ' + str(n):>5} {'mean time s':>11} {'mean score':>10}"]
    for i, o in enumerate(outcomes):
        score = "failed" if o.in_run_score is None or not math.isfinite(o.in_run_score) else f"{o.in_run_score:.2f}"
        lines.append(f"{mark if i < n_marked else ' ':1} {o.generation:>10} {o.individual_id:>10} {score:>12} "
                     f"{o.survived_share:>8.0%} {o.n_survived:>5} {o.mean_time_s:>11.2f} {o.mean_score:>10.2f}")
    return lines
