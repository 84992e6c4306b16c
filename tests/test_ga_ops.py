"""The GA operators' statistics (paper 2.8), on many draws with fixed seeds."""

from __future__ import annotations

import numpy as np
import pytest

from demewalk.common.config.controller import NetworkConfig, TrajectoryConfig
from demewalk.common.ga_ops import mutate, mutate_weight, segregate
from demewalk.common.genome import GenomeError, GenomeLayout

LAYOUT = GenomeLayout.from_config(TrajectoryConfig(), NetworkConfig())
# A tiny layout (no networks needed by the operators) to look at where in a chromosome they act.
SMALL = GenomeLayout(topologies={}, chromosome_topology=("a", "b"), sizes=(3, 5), offsets=(0, 3),
                     n_weights=8)


def _ks_uniform(samples: np.ndarray, lo: float, hi: float) -> float:
    """Kolmogorov-Smirnov distance between the samples and U[lo, hi]."""
    u = np.sort((samples - lo) / (hi - lo))
    n = u.size
    i = np.arange(1, n + 1)
    return float(max(np.max(i / n - u), np.max(u - (i - 1) / n)))


def _ks_limit(n: int) -> float:
    return 1.95 / np.sqrt(n)  # the KS critical value at alpha = 0.001


def _within_binomial(count: int, n: int, p: float, sigmas: float = 4.0) -> bool:
    return abs(count - n * p) <= sigmas * np.sqrt(n * p * (1 - p))


def _nonzero_genome(rng: np.random.Generator, layout: GenomeLayout = LAYOUT) -> np.ndarray:
    g = rng.normal(0.0, 1.0, layout.n_weights).astype(np.float32)
    g[g == 0] = 0.5
    return g


def test_each_chromosome_mutates_with_probability_one_tenth_at_exactly_one_weight():
    rng = np.random.default_rng(100)
    g = _nonzero_genome(rng)
    owner = LAYOUT.chromosome_of_weight()
    n_draws = 3000
    hits = np.zeros(LAYOUT.n_chromosomes, dtype=int)
    none_mutated = 0
    for _ in range(n_draws):
        child = mutate(g, LAYOUT, rng)
        changed = np.flatnonzero(child != g)
        per_chrom = np.bincount(owner[changed], minlength=LAYOUT.n_chromosomes)
        assert per_chrom.max(initial=0) <= 1  # one point mutation per mutated chromosome
        hits += per_chrom
        none_mutated += not changed.size
    assert _within_binomial(int(hits.sum()), n_draws * LAYOUT.n_chromosomes, 0.1)
    for c in range(LAYOUT.n_chromosomes):
        assert _within_binomial(int(hits[c]), n_draws, 0.1)
    # Chromosomes are independent: the chance that none mutates is 0.9 ** 22.
    assert _within_binomial(none_mutated, n_draws, 0.9**22)


def test_the_mutated_weight_is_uniform_within_its_chromosome():
    rng = np.random.default_rng(101)
    g = _nonzero_genome(rng, SMALL)
    counts = np.zeros(SMALL.n_weights, dtype=int)
    n_draws = 6000
    for _ in range(n_draws):
        counts += mutate(g, SMALL, rng, chromosome_rate=1.0) != g
    assert counts[:3].sum() == counts[3:].sum() == n_draws  # every chromosome, once each draw
    for lo, size in zip(SMALL.offsets, SMALL.sizes, strict=True):
        for k in range(size):
            assert _within_binomial(int(counts[lo + k]), n_draws, 1.0 / size)


def test_scale_factor_is_ten_to_a_uniform_power():
    rng = np.random.default_rng(102)
    n = 20000
    w = rng.choice([-1.0, 1.0], n) * 10.0 ** rng.uniform(-3, 2, n)
    out = np.array([mutate_weight(float(v), rng) for v in w])
    r = np.log10(np.abs(out / w))
    assert r.min() >= -1.1 - 1e-12 and r.max() <= 0.9 + 1e-12
    assert _ks_uniform(r, -1.1, 0.9) < _ks_limit(n)
    assert np.mean(r) == pytest.approx(-0.1, abs=0.02)  # the bias towards zero
    flipped = int(np.sum(np.sign(out) != np.sign(w)))
    assert _within_binomial(flipped, n, 0.1)


def test_zero_weight_is_redrawn_uniformly():
    rng = np.random.default_rng(103)
    n = 20000
    out = np.array([mutate_weight(0.0, rng) for _ in range(n)])
    assert np.all(np.abs(out) <= 0.1) and np.all(out != 0.0)
    assert _ks_uniform(out, -0.1, 0.1) < _ks_limit(n)
    wide = np.array([mutate_weight(0.0, rng, zero_halfwidth=2.0) for _ in range(n)])
    assert _ks_uniform(wide, -2.0, 2.0) < _ks_limit(n)


def test_zero_rule_inside_mutate():
    rng = np.random.default_rng(104)
    child = mutate(LAYOUT.zeros(), LAYOUT, rng, chromosome_rate=1.0)
    owner = LAYOUT.chromosome_of_weight()
    nz = np.flatnonzero(child)
    assert np.array_equal(np.bincount(owner[nz], minlength=22), np.ones(22, dtype=int))
    assert np.all(np.abs(child[nz]) <= 0.1)


def test_parameters_are_honoured():
    rng = np.random.default_rng(105)
    for _ in range(100):
        assert mutate_weight(0.3, rng, flip_rate=1.0) < 0
        assert mutate_weight(0.3, rng, flip_rate=0.0) > 0
        assert mutate_weight(2.0, rng, r_low=0.5, r_high=0.5, flip_rate=0.0) == pytest.approx(
            2.0 * 10**0.5)
    g = _nonzero_genome(rng)
    assert np.array_equal(mutate(g, LAYOUT, rng, chromosome_rate=0.0), g)


def test_mutate_stores_float32_and_keeps_its_input():
    rng = np.random.default_rng(106)
    g = _nonzero_genome(rng)
    before = g.copy()
    child = mutate(g, LAYOUT, rng, chromosome_rate=1.0)
    assert np.array_equal(g, before)
    assert child.dtype == np.float32 and child.shape == g.shape
    changed = np.flatnonzero(child != g)
    r = np.log10(np.abs(child[changed].astype(np.float64) / g[changed]))
    assert np.all((r >= -1.1 - 1e-6) & (r <= 0.9 + 1e-6))
    with pytest.raises(GenomeError):
        mutate(g.astype(np.float64), LAYOUT, rng)


def test_operators_are_deterministic_in_their_generator_only():
    g = _nonzero_genome(np.random.default_rng(0))
    h = _nonzero_genome(np.random.default_rng(1))
    np.random.seed(1)
    a = mutate(segregate(g, h, LAYOUT, np.random.default_rng(7)), LAYOUT, np.random.default_rng(8),
               chromosome_rate=0.5)
    np.random.seed(2)  # the global RNG plays no part
    b = mutate(segregate(g, h, LAYOUT, np.random.default_rng(7)), LAYOUT, np.random.default_rng(8),
               chromosome_rate=0.5)
    assert np.array_equal(a, b)
    c = mutate(g, LAYOUT, np.random.default_rng(9), chromosome_rate=0.5)
    assert not np.array_equal(c, mutate(g, LAYOUT, np.random.default_rng(10), chromosome_rate=0.5))


def test_segregation_takes_whole_chromosomes_half_from_each_parent():
    rng = np.random.default_rng(107)
    a, b = _nonzero_genome(rng), _nonzero_genome(rng)
    a_copy, b_copy = a.copy(), b.copy()
    n_children = 2000
    from_a = np.zeros((n_children, LAYOUT.n_chromosomes), dtype=bool)
    for k in range(n_children):
        child = segregate(a, b, LAYOUT, rng)
        assert child.dtype == np.float32
        for c in range(LAYOUT.n_chromosomes):
            ca, cb = LAYOUT.chromosome(a, c), LAYOUT.chromosome(b, c)
            got = LAYOUT.chromosome(child, c)
            is_a, is_b = np.array_equal(got, ca), np.array_equal(got, cb)
            assert is_a != is_b  # whole, from exactly one parent: no recombination inside
            from_a[k, c] = is_a
    assert np.array_equal(a, a_copy) and np.array_equal(b, b_copy)
    for c in range(LAYOUT.n_chromosomes):
        assert _within_binomial(int(from_a[:, c].sum()), n_children, 0.5)
    # Chromosomes segregate independently of each other.
    corr = np.corrcoef(from_a.T.astype(float))
    off_diagonal = corr[~np.eye(LAYOUT.n_chromosomes, dtype=bool)]
    assert np.max(np.abs(off_diagonal)) < 4.5 / np.sqrt(n_children)
