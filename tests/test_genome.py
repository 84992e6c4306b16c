"""The genome layout: sizes, views, checks, the wire form, and the blended controller output."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from demewalk.common.config.controller import NetworkConfig, TrajectoryConfig
from demewalk.common.genome import GenomeError, GenomeLayout, blended_deviation
from demewalk.common.networks import TOPO_BALANCE, TOPO_WALK_LEFT, TOPO_WALK_RIGHT, deviation
from demewalk.common.schedule import BALANCE, BlendPart, Schedule

LAYOUT = GenomeLayout.from_config(TrajectoryConfig(), NetworkConfig())


def test_default_layout_sizes():
    tops = LAYOUT.topologies
    assert LAYOUT.n_chromosomes == 22
    assert LAYOUT.sizes == (tops["step_off"].n_weights,) * 4 + (tops["walk_right"].n_weights,) * 18
    assert LAYOUT.n_weights == 4 * 73 + 18 * 120 == 2452
    assert LAYOUT.offsets[0] == 0
    for i in range(1, 22):
        assert LAYOUT.offsets[i] == LAYOUT.offsets[i - 1] + LAYOUT.sizes[i - 1]
    assert LAYOUT.offsets[-1] + LAYOUT.sizes[-1] == LAYOUT.n_weights
    assert np.bincount(LAYOUT.chromosome_of_weight()).tolist() == list(LAYOUT.sizes)


def test_sizes_follow_the_network_config():
    layout = GenomeLayout.from_config(TrajectoryConfig(n_middle_steps=5), NetworkConfig(hidden_walk=4))
    assert layout.n_chromosomes == 22  # a longer middle reuses the same six networks
    assert layout.sizes[4] == 4 * 6 + 12 * 5


def test_zeros_and_chromosome_views():
    g = LAYOUT.zeros()
    assert g.dtype == np.float32 and g.shape == (LAYOUT.n_weights,) and not g.any()
    view = LAYOUT.chromosome(g, 7)
    assert view.shape == (LAYOUT.sizes[7],)
    view[:] = 1.5
    assert np.flatnonzero(g).tolist() == list(range(LAYOUT.offsets[7], LAYOUT.offsets[8]))
    with pytest.raises(IndexError):
        LAYOUT.chromosome(g, 22)


def test_check_names_expected_and_got():
    with pytest.raises(GenomeError, match=r"float32 of shape \(2452,\), got float64 of shape \(2452,\)"):
        LAYOUT.check(np.zeros(LAYOUT.n_weights))
    with pytest.raises(GenomeError, match=r"got float32 of shape \(10,\)"):
        LAYOUT.check(np.zeros(10, dtype=np.float32))
    with pytest.raises(GenomeError, match="numpy array"):
        LAYOUT.check([0.0] * LAYOUT.n_weights)
    g = LAYOUT.zeros()
    assert LAYOUT.check(g) is g


def test_bytes_round_trip_is_bit_exact_and_little_endian():
    rng = np.random.default_rng(4)
    bits = rng.integers(0, 2**32, LAYOUT.n_weights, dtype=np.uint64).astype(np.uint32)
    bits[:4] = [0x80000000, 0x00000001, 0x7F800000, 0x7FC00001]  # -0, subnormal, inf, NaN payload
    g = bits.view(np.float32)
    data = LAYOUT.to_bytes(g)
    assert len(data) == 4 * LAYOUT.n_weights
    assert data[4:8] == struct.pack("<I", 1)
    back = LAYOUT.from_bytes(data)
    assert np.array_equal(back.view(np.uint32), bits)
    assert back.dtype == np.float32 and back.flags.writeable
    h = np.linspace(-2.0, 2.0, LAYOUT.n_weights, dtype=np.float32)
    assert LAYOUT.to_bytes(h) == struct.pack(f"<{LAYOUT.n_weights}f", *h.tolist())


def test_from_bytes_refuses_a_wrong_length():
    with pytest.raises(GenomeError, match=r"length 9804, expected 9808 \(2452 float32 weights\)"):
        LAYOUT.from_bytes(bytes(4 * LAYOUT.n_weights - 4))


def test_blended_deviation_is_the_weighted_sum_of_the_networks():
    rng = np.random.default_rng(8)
    g = rng.normal(0.0, 1.0, LAYOUT.n_weights).astype(np.float32)
    balance = rng.normal(0.0, 1.0, LAYOUT.topologies[TOPO_BALANCE].n_weights)
    x = rng.normal(0.0, 0.3, 5)
    tops = LAYOUT.topologies
    left = deviation(tops[TOPO_WALK_LEFT], LAYOUT.chromosome(g, 15), x)
    right = deviation(tops[TOPO_WALK_RIGHT], LAYOUT.chromosome(g, 10), x)
    parts = (BlendPart(15, TOPO_WALK_LEFT, 0.3), BlendPart(10, TOPO_WALK_RIGHT, 0.7))
    np.testing.assert_allclose(blended_deviation(LAYOUT, g, balance, parts, x), 0.3 * left + 0.7 * right)
    bal = (BlendPart(BALANCE, TOPO_BALANCE, 1.0),)
    np.testing.assert_array_equal(blended_deviation(LAYOUT, g, balance, bal, x),
                                  deviation(tops[TOPO_BALANCE], balance, x))


def test_zero_genome_deviates_only_by_the_balancer():
    sched = Schedule(TrajectoryConfig())
    balance = np.ones(LAYOUT.topologies[TOPO_BALANCE].n_weights)
    x = np.array([0.1, 0.05, -0.2, 0.1, 0.02])
    full = deviation(LAYOUT.topologies[TOPO_BALANCE], balance, x)
    for t in np.arange(-0.1, 3.5, 0.01):
        parts = sched.blend(float(t))
        share = sum(p.weight for p in parts if p.chromosome == BALANCE)
        np.testing.assert_allclose(blended_deviation(LAYOUT, LAYOUT.zeros(), balance, parts, x),
                                   share * full, atol=1e-15)
