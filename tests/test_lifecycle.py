"""The pure life cycle (founding, selection, reproduction, mutation, migration) and its random streams."""

from __future__ import annotations

import math

import numpy as np
import pytest

from demewalk.common.config import EvolutionConfig
from demewalk.common.genome import GenomeLayout
from demewalk.common.seeding import founders_rng, lifecycle_rng, trial_seeds
from demewalk.master.demes import NO_THRESHOLD, Ladder
from demewalk.master.lifecycle import Individual, Population, advance, found, scaled_scores

ROOT = 20070214


def small_layout(n_chromosomes: int = 22, size: int = 6) -> GenomeLayout:
    """A real GenomeLayout with tiny chromosomes, so tests do not depend on the network sizes."""
    sizes = (size,) * n_chromosomes
    offsets = tuple(range(0, size * n_chromosomes, size))
    return GenomeLayout({}, ("walk_right",) * n_chromosomes, sizes, offsets, size * n_chromosomes)


LAYOUT = small_layout()


def ladder_for(cfg: EvolutionConfig, th: tuple[float, ...] | None = None) -> Ladder:
    return Ladder.from_config(cfg, th if th is not None else (NO_THRESHOLD,) * cfg.n_demes)


def population(demes_positions: list[float], generation: int = 5, first_id: int = 100) -> Population:
    rng = np.random.default_rng(3)
    people = []
    for k, pos in enumerate(demes_positions):
        g = rng.normal(size=LAYOUT.n_weights).astype(np.float32)
        g.flags.writeable = False
        people.append(Individual(first_id + k, g, math.floor(pos), pos, generation, None))
    return Population(generation, tuple(people), first_id + len(people), frozenset({0}))


# --- seeding ---------------------------------------------------------------------------------


def test_seeds_are_stable_across_versions() -> None:
    # Pinned: stored runs depend on these streams never changing.
    assert trial_seeds(ROOT, 3, 2, 77, common_random_numbers=True) == (
        7217778121711936419, 7885205775127862246, 3219260413697238188, 6435498892301260565,
        5665452399281583114,
    )
    assert trial_seeds(ROOT, 3, 2, 77, common_random_numbers=False)[0] == 6946569874310631415
    assert int(lifecycle_rng(ROOT, 3).integers(2**62)) == 3158313489628789712
    assert int(founders_rng(ROOT).integers(2**62)) == 3948571507800251303


def test_trial_seeds_depend_on_the_right_things() -> None:
    crn = {"common_random_numbers": True}
    own = {"common_random_numbers": False}
    a = trial_seeds(ROOT, 4, 1, 10, **crn)
    assert a == trial_seeds(ROOT, 4, 1, 10, **crn)  # same inputs, same seeds
    assert a == trial_seeds(ROOT, 4, 1, 11, **crn)  # common random numbers: shared within a deme
    assert a != trial_seeds(ROOT, 4, 2, 10, **crn)  # ... but not across demes
    assert a != trial_seeds(ROOT, 5, 1, 10, **crn)  # ... nor generations
    assert a != trial_seeds(ROOT + 1, 4, 1, 10, **crn)
    b = trial_seeds(ROOT, 4, 1, 10, **own)
    assert b != trial_seeds(ROOT, 4, 1, 11, **own)  # own seeds per individual
    assert b == trial_seeds(ROOT, 4, 3, 10, **own)  # ... which do not depend on the deme
    assert b != trial_seeds(ROOT, 5, 1, 10, **own)
    for seeds in (a, b):
        assert len(seeds) == 5 and len(set(seeds)) == 5
        assert all(0 <= s < 2**63 for s in seeds)
    assert trial_seeds(ROOT, 4, 1, 10, n=3, **crn) == a[:3]


def test_lifecycle_streams_differ_by_generation() -> None:
    draws = [lifecycle_rng(ROOT, g).random(4).tolist() for g in range(3)]
    assert draws[0] != draws[1] != draws[2]
    assert lifecycle_rng(ROOT, 1).random(4).tolist() == draws[1]


# --- founding -----------------------------------------------------------------------------------


def test_founders_are_mutated_zero_genomes_in_deme_0() -> None:
    cfg = EvolutionConfig()
    pop = found(ladder_for(cfg), LAYOUT, cfg, founders_rng(ROOT))
    assert pop.generation == 0 and pop.ids() == tuple(range(30)) and pop.next_id == 30
    assert all(i.deme == 0 and 0.0 <= i.position < 1.0 and i.parents is None for i in pop.individuals)
    genomes = np.stack([i.genome for i in pop.individuals])
    assert genomes.dtype == np.float32
    assert np.abs(genomes).max() <= 0.1  # first mutation of a zero weight: U[-0.1, 0.1]
    assert (np.abs(genomes).sum(axis=1) > 0).sum() >= 20  # most differ from all-zero
    assert len({g.tobytes() for g in genomes}) >= 20
    again = found(ladder_for(cfg), LAYOUT, cfg, founders_rng(ROOT))
    pairs = zip(pop.individuals, again.individuals, strict=True)
    assert all(np.array_equal(x.genome, y.genome) for x, y in pairs)


def test_founders_without_initial_mutation_are_all_zero() -> None:
    cfg = EvolutionConfig(initial_mutations=0)
    pop = found(ladder_for(cfg), LAYOUT, cfg, founders_rng(ROOT))
    assert all(not i.genome.any() for i in pop.individuals)


def test_genomes_are_read_only() -> None:
    cfg = EvolutionConfig()
    pop = found(ladder_for(cfg), LAYOUT, cfg, founders_rng(ROOT))
    with pytest.raises(ValueError):
        pop.individuals[0].genome[0] = 1.0


# --- one generation -----------------------------------------------------------------------------


def test_advance_replaces_each_reproducing_deme_with_n_offspring_of_its_own_residents() -> None:
    cfg = EvolutionConfig(deme_size=10, max_alive=40, migration_step_sd=0.3)
    pop = population([0.5] * 10 + [1.5] * 10)
    scores = {i.id: float(k) for k, i in enumerate(pop.individuals)}
    adv = advance(pop, scores, ladder_for(cfg), LAYOUT, cfg, lifecycle_rng(ROOT, 5))
    nxt = adv.population
    assert nxt.generation == 6 and len(nxt.individuals) == 20
    assert nxt.ids() == tuple(range(120, 140)) and nxt.next_id == 140
    by_id = {i.id: i for i in pop.individuals}
    moved = {m.individual_id: m for m in adv.migrations}
    for child in nxt.individuals:
        assert child.birth_generation == 6 and child.parents is not None
        a, b = (by_id[p] for p in child.parents)
        assert a.deme == b.deme  # mating only within a deme
        assert (child.id in moved) == (math.floor(child.position) != a.deme)
        assert child.deme == math.floor(child.position)
        # Segregation: every chromosome of the child comes whole from one parent (then <= 1 mutation).
        for c in range(LAYOUT.n_chromosomes):
            ch, ca, cb = (LAYOUT.chromosome(x, c) for x in (child.genome, a.genome, b.genome))
            assert min((ch != ca).sum(), (ch != cb).sum()) <= 1
    assert [s.n_offspring for s in adv.stats] == [10, 10]
    assert adv.stats[1].max == 19.0 and adv.stats[1].best_id == 119
    assert adv.invasions[0].deme == 1  # deme 1 reproduced for the first time


def test_advance_is_deterministic_and_ignores_score_order() -> None:
    cfg = EvolutionConfig(deme_size=10, max_alive=40)
    pop = population([0.5] * 10 + [1.5] * 10)
    scores = {i.id: float(i.id % 7) for i in pop.individuals}
    shuffled = dict(reversed(list(scores.items())))
    a = advance(pop, scores, ladder_for(cfg), LAYOUT, cfg, lifecycle_rng(ROOT, 5))
    b = advance(pop, shuffled, ladder_for(cfg), LAYOUT, cfg, lifecycle_rng(ROOT, 5))
    assert a.stats == b.stats and a.migrations == b.migrations
    for x, y in zip(a.population.individuals, b.population.individuals, strict=True):
        assert (x.id, x.position, x.parents) == (y.id, y.position, y.parents)
        assert np.array_equal(x.genome, y.genome)


def test_every_individual_needs_a_score() -> None:
    cfg = EvolutionConfig(deme_size=10, max_alive=40)
    pop = population([0.5] * 10)
    with pytest.raises(ValueError, match="no score"):
        advance(pop, {100: 1.0}, ladder_for(cfg), LAYOUT, cfg, lifecycle_rng(ROOT, 5))


def test_below_threshold_never_reproduces_and_a_deme_without_eligibles_empties() -> None:
    cfg = EvolutionConfig(n_demes=3, deme_size=10, max_alive=40, migration_step_sd=0.0)
    th = (NO_THRESHOLD, 5.0, 5.0)
    pop = population([0.5] * 10 + [1.5] * 5 + [2.5] * 5)
    scores: dict[int, float | None] = {i.id: 1.0 for i in pop.individuals}
    for i in pop.individuals[10:15]:
        scores[i.id] = 4.9 if i.id % 2 else 6.0  # deme 1: some reach the threshold
    scores[pop.individuals[12].id] = math.nan  # a failed evaluation
    adv = advance(pop, scores, ladder_for(cfg, th), LAYOUT, cfg, lifecycle_rng(ROOT, 5))
    eligible_1 = {i.id for i in pop.individuals[10:15] if scores[i.id] == 6.0}
    parents = {p for c in adv.population.individuals for p in (c.parents or ())}
    assert {p for p in parents if 110 <= p < 115} <= eligible_1
    assert not any(p >= 115 for p in parents)  # deme 2 (all 1.0 < 5.0) had no offspring
    assert pop.individuals[12].id not in parents
    stats = {s.deme: s for s in adv.stats}
    assert stats[2].n_offspring == 0 and stats[2].n_eligible == 0
    assert stats[1].n_eligible == len(eligible_1) and stats[1].n_offspring == 10
    assert {c.deme for c in adv.population.individuals} == {0, 1}
    assert [i.deme for i in adv.invasions] == [1]


def test_if_nobody_can_reproduce_the_lowest_deme_does_anyway() -> None:
    cfg = EvolutionConfig(n_demes=3, deme_size=10, max_alive=40)
    th = (50.0, 50.0, 50.0)
    pop = population([0.5] * 10 + [1.5] * 3)
    adv = advance(pop, {i.id: 1.0 for i in pop.individuals}, ladder_for(cfg, th), LAYOUT, cfg,
                  lifecycle_rng(ROOT, 5))
    assert len(adv.population.individuals) == 10
    assert {p for c in adv.population.individuals for p in (c.parents or ())} <= set(range(100, 110))


def test_capacity_is_allotted_from_the_top_and_the_lowest_deme_dies_out() -> None:
    cfg = EvolutionConfig(n_demes=6, deme_size=4, max_alive=12, migration_step_sd=0.0)
    pop = population([0.5] * 4 + [1.5] * 4 + [2.5] * 4 + [3.5] * 1)
    adv = advance(pop, {i.id: 1.0 for i in pop.individuals}, ladder_for(cfg), LAYOUT, cfg,
                  lifecycle_rng(ROOT, 5))
    assert {s.deme: s.n_offspring for s in adv.stats} == {0: 0, 1: 4, 2: 4, 3: 4}
    assert len(adv.population.individuals) == 12  # a single migrant's deme gets a full share
    assert sorted({c.deme for c in adv.population.individuals}) == [1, 2, 3]


def test_scaled_scores_span_floor_to_one() -> None:
    w = scaled_scores(np.array([2.0, 4.0, 3.0]), 0.1)
    assert w == pytest.approx([0.1, 1.0, 0.55])
    assert scaled_scores(np.array([5.0, 5.0]), 0.1) == pytest.approx([1.0, 1.0])


def test_selection_is_proportional_to_scaled_score() -> None:
    cfg = EvolutionConfig(n_demes=1, deme_size=600, max_alive=600, selection_floor=0.0)
    pop = population([0.5] * 3)
    scores = {100: 0.0, 101: 1.0, 102: 2.0}  # scaled: 0, 0.5, 1
    adv = advance(pop, scores, ladder_for(cfg), LAYOUT, cfg, lifecycle_rng(ROOT, 5))
    first = [c.parents[0] for c in adv.population.individuals if c.parents]
    assert 100 not in first  # a scaled score of 0 never reproduces
    share = first.count(102) / len(first)
    assert share == pytest.approx(2 / 3, abs=0.06)
    assert all(c.parents[0] != c.parents[1] for c in adv.population.individuals if c.parents)


def test_single_deme_mode_keeps_everyone_in_the_last_deme() -> None:
    cfg = EvolutionConfig(n_demes=5, deme_size=10, max_alive=40, single_deme=True)
    ladder = ladder_for(cfg, (1e9,) * 5)
    pop = found(ladder, LAYOUT, cfg, founders_rng(ROOT))
    assert len(pop.individuals) == 40 and {i.deme for i in pop.individuals} == {4}
    for g in range(3):
        scores = {i.id: float(np.abs(i.genome).sum()) for i in pop.individuals}
        adv = advance(pop, scores, ladder, LAYOUT, cfg, lifecycle_rng(ROOT, g))
        assert adv.migrations == () and adv.invasions == ()
        pop = adv.population
        assert len(pop.individuals) == 40 and {i.deme for i in pop.individuals} == {4}
        assert all(4.0 <= i.position < 5.0 for i in pop.individuals)


def test_newborns_stay_inside_the_ladder() -> None:
    cfg = EvolutionConfig(n_demes=2, deme_size=50, max_alive=100, migration_step_sd=3.0)
    pop = population([0.01] * 50 + [1.99] * 50)
    for boundary in ("reflect", "clip"):
        c = cfg.model_copy(update={"boundary": boundary})
        adv = advance(pop, {i.id: 1.0 for i in pop.individuals}, ladder_for(c), LAYOUT, c,
                      lifecycle_rng(ROOT, 5))
        assert all(0.0 <= i.position < 2.0 for i in adv.population.individuals)
        assert adv.migrations  # a step of sd 3 crosses often
