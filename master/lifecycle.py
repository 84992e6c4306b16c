"""The GA life cycle of paper 2.8 as pure functions: founding, and one generation's advance.

`advance` takes a scored population, the run's Ladder, the genome layout, the config and a seeded
Generator, and returns the next population plus the generation's statistics and events. It does
no I/O and reads no clock; everything it draws comes from the Generator, in id order, so the
result depends only on its arguments. Order within a generation is the paper's: scoring (the
scores come in), reproduction, mutation of offspring, migration.

Choices where the paper is open:

- Generational: each deme's offspring replace the whole population; an individual lives one
  generation, in one deme, and is evaluated once, on that deme's test. A migrant is therefore
  always scored afresh on its new deme's test; no score crosses demes.
- Eligible parents: residents whose score reaches their deme's threshold. A non-finite score (a
  failed evaluation) never does. A deme with no eligible resident has no offspring and empties,
  so a migrant below its new deme's threshold dies out there. If no deme at all has an eligible
  resident, the lowest occupied deme reproduces with its threshold waived: the population (and
  deme 0, alone at the start) can never die out.
- Scaled score: eligible scores are mapped linearly onto [selection_floor, 1] (worst eligible to
  best; all equal -> all 1), and both parents are drawn in proportion to it; the second parent
  is drawn from the others when there are any (no selfing unless only one is eligible).
- Offspring: segregation of the parents' chromosomes, then mutation; the child starts at its
  first parent's position, so each lineage is an unbiased random walk, then takes its step.
- Capacity: see master/demes.py `allot`; migrants count against the deme they were born in.
- Founders: deme_size all-zero genomes at uniform positions in the founding deme, each mutated
  `initial_mutations` times so they differ.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from demewalk.common import ga_ops
from demewalk.common.config import EvolutionConfig
from demewalk.common.genome import GenomeLayout
from demewalk.master.demes import Ladder, allot, deme_of, walk

Genome = npt.NDArray[np.float32]


def _frozen(genome: npt.ArrayLike) -> Genome:
    g = np.array(genome, dtype=np.float32, copy=True)
    g.flags.writeable = False
    return g


@dataclass(frozen=True, slots=True, eq=False)
class Individual:
    """One individual; birth_generation is the generation whose population it belongs to."""

    id: int
    genome: Genome  # read-only float32
    deme: int
    position: float  # deme units
    birth_generation: int
    parents: tuple[int, int] | None = None


@dataclass(frozen=True, slots=True)
class Population:
    """The individuals of one generation (sorted by id) and the counters that go with them."""

    generation: int
    individuals: tuple[Individual, ...]
    next_id: int  # the id the next newborn gets
    invaded: frozenset[int]  # demes that have ever reproduced (the founding deme from the start)

    def ids(self) -> tuple[int, ...]:
        return tuple(i.id for i in self.individuals)


@dataclass(frozen=True, slots=True)
class DemeStats:
    """One occupied deme in one generation; scores are in score units, None when none finite."""

    deme: int
    occupancy: int
    n_eligible: int  # residents that reached the threshold (or all, when it was waived)
    n_offspring: int
    mean: float | None
    max: float | None
    min: float | None
    threshold: float  # -inf: none
    best_id: int | None


@dataclass(frozen=True, slots=True)
class Migration:
    """A newborn whose step crossed one or more deme boundaries."""

    individual_id: int
    from_deme: int
    to_deme: int
    from_position: float
    to_position: float


@dataclass(frozen=True, slots=True)
class Invasion:
    """A deme reproducing for the first time: its best eligible resident founded it."""

    deme: int
    individual_id: int
    score: float


@dataclass(frozen=True, slots=True)
class Advance:
    """What one life cycle produced from the population of `generation`."""

    generation: int
    population: Population  # of generation + 1, unscored
    stats: tuple[DemeStats, ...]  # occupied demes, ascending
    migrations: tuple[Migration, ...]
    invasions: tuple[Invasion, ...]


def found(ladder: Ladder, layout: GenomeLayout, cfg: EvolutionConfig, rng: np.random.Generator) -> Population:
    """Generation 0: deme_size founders in the founding deme (all-zero genomes, mutated)."""
    n = ladder.deme_size
    positions = ladder.home + rng.random(n)
    kwargs = cfg.mutation_kwargs
    people = []
    for i in range(n):
        genome = layout.zeros()
        for _ in range(cfg.initial_mutations):
            genome = ga_ops.mutate(genome, layout, rng, **kwargs)
        pos = float(positions[i])
        people.append(Individual(i, _frozen(genome), deme_of(pos), pos, 0, None))
    return Population(0, tuple(people), n, frozenset({ladder.home}))


def found_from(
    ladder: Ladder,
    layout: GenomeLayout,
    cfg: EvolutionConfig,
    rng: np.random.Generator,
    seeds: Sequence[tuple[Genome, int]],
) -> Population:
    """Generation 0 grown from given genomes (each with the deme it comes from): --seed-from.

    Each seed founds deme_size individuals in its deme (clipped to the ladder): the first an exact
    copy, the others copies mutated once, so that selection has variation to work on at once.
    """
    if not seeds:
        raise ValueError("found_from needs at least one seed genome")
    n = ladder.deme_size
    people: list[Individual] = []
    invaded = {ladder.home}
    for genome, deme in seeds:
        layout.check(genome)
        d = min(max(int(deme), ladder.lo), ladder.hi - 1)
        invaded.add(d)
        positions = d + rng.random(n)
        for k in range(n):
            g = np.array(genome, dtype=np.float32)
            if k > 0:
                g = ga_ops.mutate(g, layout, rng, **cfg.mutation_kwargs)
            pos = float(positions[k])
            people.append(Individual(len(people), _frozen(g), deme_of(pos), pos, 0, None))
    return Population(0, tuple(people), len(people), frozenset(invaded))


def scaled_scores(scores: npt.NDArray[np.float64], floor: float) -> npt.NDArray[np.float64]:
    """Linear scaling of finite scores onto [floor, 1], worst to best; all equal -> all 1."""
    s = np.asarray(scores, dtype=np.float64)
    lo, hi = float(s.min()), float(s.max())
    if not hi > lo:
        return np.ones_like(s)
    return floor + (1.0 - floor) * (s - lo) / (hi - lo)


def _finite(x: float | None) -> float:
    return x if x is not None and math.isfinite(x) else -math.inf


def _draw(weights: npt.NDArray[np.float64], rng: np.random.Generator) -> int:
    # Inverse-CDF draw: one uniform per pick, so the stream's use is fixed by the number of picks.
    cdf = np.cumsum(weights)
    return int(min(np.searchsorted(cdf, rng.random() * cdf[-1], side="right"), len(weights) - 1))


def _parents(
    weights: npt.NDArray[np.float64], n: int, rng: np.random.Generator
) -> list[tuple[int, int]]:
    pairs = []
    for _ in range(n):
        a = _draw(weights, rng)
        others = weights.copy()
        others[a] = 0.0
        b = _draw(others, rng) if others.sum() > 0.0 else a
        pairs.append((a, b))
    return pairs


def advance(
    pop: Population,
    scores: Mapping[int, float | None],
    ladder: Ladder,
    layout: GenomeLayout,
    cfg: EvolutionConfig,
    rng: np.random.Generator,
) -> Advance:
    """One life cycle: the scored population of generation g becomes that of g + 1.

    scores maps every individual's id to its score (None or non-finite: a failed evaluation).
    """
    missing = [i.id for i in pop.individuals if i.id not in scores]
    if missing:
        raise ValueError(f"{len(missing)} individuals have no score, e.g. id {missing[0]}")
    people = sorted(pop.individuals, key=lambda i: i.id)
    by_deme: dict[int, list[Individual]] = {}
    for ind in people:
        by_deme.setdefault(ind.deme, []).append(ind)

    # Scoring and eligibility, deme by deme.
    deme_scores = {d: np.array([_finite(scores[i.id]) for i in res]) for d, res in by_deme.items()}
    eligible: dict[int, npt.NDArray[np.bool_]] = {}
    for d, s in deme_scores.items():
        eligible[d] = np.isfinite(s) & (s >= ladder.thresholds[d])
    waived: int | None = None
    if by_deme and not any(e.any() for e in eligible.values()):
        waived = min(by_deme)
        s = deme_scores[waived]
        eligible[waived] = np.isfinite(s) if np.isfinite(s).any() else np.ones(len(s), dtype=bool)
    quota = allot((d for d, e in eligible.items() if e.any()), ladder.deme_size, ladder.max_alive)

    # Reproduction and mutation, deme by deme in ascending order, offspring in id order.
    kwargs = cfg.mutation_kwargs
    child_gen = pop.generation + 1
    next_id = pop.next_id
    born: list[tuple[int, Genome, float, tuple[int, int]]] = []
    stats: list[DemeStats] = []
    invasions: list[Invasion] = []
    for d in sorted(by_deme):
        residents, s, ok = by_deme[d], deme_scores[d], eligible[d]
        n_off = quota.get(d, 0)
        idx = np.flatnonzero(ok)
        if n_off > 0:
            es = s[idx]
            weights = scaled_scores(np.where(np.isfinite(es), es, 0.0), cfg.selection_floor)
            for a, b in _parents(weights, n_off, rng):
                pa, pb = residents[idx[a]], residents[idx[b]]
                child = ga_ops.segregate(pa.genome, pb.genome, layout, rng)
                child = ga_ops.mutate(child, layout, rng, **kwargs)
                born.append((next_id, _frozen(child), pa.position, (pa.id, pb.id)))
                next_id += 1
        finite = s[np.isfinite(s)]
        best = int(np.argmax(s)) if finite.size else None
        if n_off > 0 and d not in pop.invaded:
            top = int(idx[np.argmax(s[idx])])
            invasions.append(Invasion(d, residents[top].id, float(s[top])))
        stats.append(
            DemeStats(
                deme=d,
                occupancy=len(residents),
                n_eligible=int(ok.sum()),
                n_offspring=n_off,
                mean=float(finite.mean()) if finite.size else None,
                max=float(finite.max()) if finite.size else None,
                min=float(finite.min()) if finite.size else None,
                threshold=ladder.thresholds[d],
                best_id=residents[best].id if best is not None else None,
            )
        )

    # Migration: every newborn takes its step, in id order.
    start = np.array([b[2] for b in born], dtype=np.float64)
    moved = walk(start, ladder, rng)
    children = []
    migrations = []
    for (cid, genome, _, parents), p0, p1 in zip(born, start, moved, strict=True):
        d0, d1 = deme_of(float(p0)), deme_of(float(p1))
        if d0 != d1:
            migrations.append(Migration(cid, d0, d1, float(p0), float(p1)))
        children.append(Individual(cid, genome, d1, float(p1), child_gen, parents))

    invaded = pop.invaded | {inv.deme for inv in invasions}
    nxt = Population(child_gen, tuple(children), next_id, frozenset(invaded))
    return Advance(pop.generation, nxt, tuple(stats), tuple(migrations), tuple(invasions))
