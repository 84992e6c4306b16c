"""The deme ladder: thresholds, position bounds, the migration walk, capacity, config validation."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from demewalk.common.config import ConfigError, EvolutionConfig, validate_config
from demewalk.master.demes import NO_THRESHOLD, Ladder, allot, deme_of, keep_inside, thresholds, walk

PAPER_LENGTHS_S = [1.0 + 0.2 * d for d in range(16)] + [4.6, 5.2, 5.8]


def test_threshold_rule_is_fraction_of_time_term_and_none_for_deme_0() -> None:
    cfg = EvolutionConfig(threshold_fraction=0.5)
    th = thresholds(cfg, PAPER_LENGTHS_S, time_weight=10.0)
    assert len(th) == 19
    assert th[0] == NO_THRESHOLD
    for d in range(1, 19):
        assert th[d] == pytest.approx(0.5 * 10.0 * PAPER_LENGTHS_S[d])
    assert all(a < b for a, b in itertools.pairwise(th[1:]))  # longer tests, higher bars


def test_explicit_thresholds_win_and_null_means_none() -> None:
    cfg = EvolutionConfig(n_demes=3, thresholds=(None, 2.0, 5.5))
    assert thresholds(cfg, [], time_weight=1.0) == (NO_THRESHOLD, 2.0, 5.5)


def test_threshold_rule_needs_one_test_per_deme() -> None:
    with pytest.raises(ValueError, match="n_demes=19"):
        thresholds(EvolutionConfig(), PAPER_LENGTHS_S[:10], time_weight=10.0)


@pytest.mark.parametrize(
    ("evolution", "field"),
    [
        ({"thresholds": [0.0] * 5}, "evolution.thresholds"),
        ({"thresholds": [0.0] * 18 + [float("inf")]}, "evolution.thresholds"),
        ({"max_alive": 29}, "evolution.max_alive"),
        ({"deme_size": 50, "max_alive": 40}, "evolution.max_alive"),
        ({"n_demes": 0}, "evolution.n_demes"),
        ({"migration_step_sd": -0.1}, "evolution.migration_step_sd"),
        ({"boundary": "wrap"}, "evolution.boundary"),
        ({"n_demes": 4, "thresholds": [1.0, 2.0, 3.0]}, "evolution.thresholds"),
    ],
)
def test_bad_evolution_config_is_refused_with_the_field_named(evolution: dict, field: str) -> None:
    with pytest.raises(ConfigError) as err:
        validate_config({"evolution": evolution})
    assert field in str(err.value)


def test_default_step_is_sqrt_of_the_papers_variance() -> None:
    assert EvolutionConfig().migration_step_sd == pytest.approx(math.sqrt(0.3))


def test_deme_of_is_the_integer_part() -> None:
    assert [deme_of(p) for p in (0.0, 0.999, 1.0, 18.9999)] == [0, 0, 1, 18]


@given(st.floats(min_value=-200.0, max_value=200.0), st.sampled_from(["reflect", "clip"]))
def test_positions_are_kept_inside_the_ladder(x: float, boundary: str) -> None:
    y = float(keep_inside(np.array([x]), 0.0, 19.0, boundary)[0])
    assert 0.0 <= y < 19.0
    if 0.0 <= x < 19.0:
        assert y == x  # inside the ladder nothing changes


def test_reflect_mirrors_and_clip_stops() -> None:
    x = np.array([-0.25, 19.5, -19.5, 2.5])
    assert keep_inside(x, 0.0, 19.0, "reflect") == pytest.approx([0.25, 18.5, 18.5, 2.5])
    clipped = keep_inside(x, 0.0, 19.0, "clip")
    assert clipped[0] == 0.0 and deme_of(clipped[1]) == 18 and clipped[3] == 2.5


def test_walk_steps_have_the_configured_spread() -> None:
    ladder = Ladder.from_config(EvolutionConfig(n_demes=1000, max_alive=30), (0.0,) * 1000)
    start = np.full(20_000, 500.5)
    steps = walk(start, ladder, np.random.default_rng(1)) - start
    assert steps.var() == pytest.approx(0.3, rel=0.03)  # a variance of 0.3 per generation
    assert abs(steps.mean()) < 0.02


def test_walk_is_a_pure_function_of_the_generator() -> None:
    ladder = Ladder.from_config(EvolutionConfig(), (0.0,) * 19)
    start = np.linspace(0.0, 18.9, 50)
    a = walk(start, ladder, np.random.default_rng(7))
    b = walk(start, ladder, np.random.default_rng(7))
    assert np.array_equal(a, b)
    assert ((a >= 0.0) & (a < 19.0)).all()


def test_capacity_goes_to_the_highest_demes_first() -> None:
    assert allot([0, 1, 2, 3, 4], 30, 120) == {4: 30, 3: 30, 2: 30, 1: 30, 0: 0}
    assert allot([7, 2], 30, 120) == {7: 30, 2: 30}
    assert allot([0, 1, 2], 30, 70) == {2: 30, 1: 30, 0: 10}
    assert allot([], 30, 120) == {}


def test_single_deme_ladder_is_the_last_deme_holding_everyone() -> None:
    cfg = EvolutionConfig(single_deme=True)
    ladder = Ladder.from_config(cfg, (5.0,) * 19)
    assert (ladder.lo, ladder.hi, ladder.home) == (18, 19, 18)
    assert ladder.deme_size == ladder.max_alive == 120
    assert ladder.step_sd == 0.0
    assert all(t == NO_THRESHOLD for t in ladder.thresholds)


def test_a_longer_ladder_is_supported() -> None:
    cfg = EvolutionConfig(n_demes=40)
    lengths = [1.0 + 0.2 * d for d in range(40)]
    ladder = Ladder.from_config(cfg, thresholds(cfg, lengths, 10.0))
    far = keep_inside(np.array([39.7, 40.3]), float(ladder.lo), float(ladder.hi), ladder.boundary)
    assert [deme_of(p) for p in far] == [39, 39]
    assert len(ladder.thresholds) == 40
