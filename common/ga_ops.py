"""GA operators of paper 2.8, as pure functions of their inputs and an explicit numpy Generator.

Mutation: each chromosome independently, with probability chromosome_rate, receives one point
mutation on one of its weights chosen uniformly. A non-zero weight is multiplied by 10**r with
r ~ U[r_low, r_high] (by default [-1.1, 0.9]: up to about ten times larger or smaller, biased
towards zero), then negated with probability flip_rate; a weight that is exactly zero is instead
replaced by a draw from U[-zero_halfwidth, zero_halfwidth].

Segregation: a child takes every chromosome whole from one of its two parents, chosen with
probability 1/2 per chromosome; there is no recombination within a chromosome.
"""

from __future__ import annotations

from typing import Final

import numpy as np

from demewalk.common.genome import GENOME_DTYPE, Genome, GenomeLayout

CHROMOSOME_RATE: Final = 0.1
FLIP_RATE: Final = 0.1
R_LOW: Final = -1.1
R_HIGH: Final = 0.9
ZERO_HALFWIDTH: Final = 0.1


def mutate_weight(
    w: float,
    rng: np.random.Generator,
    *,
    flip_rate: float = FLIP_RATE,
    r_low: float = R_LOW,
    r_high: float = R_HIGH,
    zero_halfwidth: float = ZERO_HALFWIDTH,
) -> float:
    """One point mutation of weight w: scaled by 10**U[r_low, r_high] and maybe negated."""
    if w == 0.0:
        return float(rng.uniform(-zero_halfwidth, zero_halfwidth))
    w = float(w) * 10.0 ** float(rng.uniform(r_low, r_high))
    if rng.random() < flip_rate:
        w = -w
    return w


def mutate(
    genome: Genome,
    layout: GenomeLayout,
    rng: np.random.Generator,
    *,
    chromosome_rate: float = CHROMOSOME_RATE,
    flip_rate: float = FLIP_RATE,
    r_low: float = R_LOW,
    r_high: float = R_HIGH,
    zero_halfwidth: float = ZERO_HALFWIDTH,
) -> Genome:
    """A mutated copy of genome: at most one changed weight per chromosome (the input is kept)."""
    child = layout.check(genome).copy()
    hit = rng.random(layout.n_chromosomes) < chromosome_rate
    for c in np.flatnonzero(hit):
        i = layout.offsets[c] + int(rng.integers(layout.sizes[c]))
        child[i] = mutate_weight(float(child[i]), rng, flip_rate=flip_rate, r_low=r_low,
                                 r_high=r_high, zero_halfwidth=zero_halfwidth)
    return child


def segregate(
    parent_a: Genome, parent_b: Genome, layout: GenomeLayout, rng: np.random.Generator
) -> Genome:
    """A child genome taking each chromosome whole from parent_a or parent_b with probability 1/2."""
    from_a = rng.random(layout.n_chromosomes) < 0.5
    mask = np.repeat(from_a, layout.sizes)
    child = np.where(mask, layout.check(parent_a), layout.check(parent_b))
    return child.astype(GENOME_DTYPE, copy=False)
