"""The network schedule: slices, chromosome reuse, cross-fades."""

from __future__ import annotations

import numpy as np
import pytest

from demewalk.common.config.controller import TrajectoryConfig
from demewalk.common.networks import TOPO_BALANCE, TOPO_STEP_OFF, TOPO_WALK_LEFT, TOPO_WALK_RIGHT
from demewalk.common.schedule import BALANCE, Schedule, ScheduleError

CFG = TrajectoryConfig()
SCHED = Schedule(CFG)
FADE = CFG.crossfade_s


def test_paper_table():
    assert SCHED.n_slices == 34
    assert SCHED.slice_s == pytest.approx(0.1)
    assert SCHED.walk_duration_s == pytest.approx(3.4)
    chroms = [s.chromosome for s in SCHED.slices]
    topos = [s.topology for s in SCHED.slices]
    assert sorted(set(chroms)) == list(range(22))
    assert SCHED.n_chromosomes == 22
    assert chroms[:10] == list(range(10))
    assert topos[:4] == [TOPO_STEP_OFF] * 4
    assert topos[4:10] == [TOPO_WALK_RIGHT] * 6
    # The six middle networks, reused as walk-left, walk-right, walk-left.
    assert chroms[10:28] == list(range(10, 16)) * 3
    assert topos[10:28] == [TOPO_WALK_LEFT] * 6 + [TOPO_WALK_RIGHT] * 6 + [TOPO_WALK_LEFT] * 6
    assert chroms[28:] == list(range(16, 22))
    assert topos[28:] == [TOPO_WALK_RIGHT] * 6


def test_longer_middle_reuses_the_same_six_networks_alternating():
    sched = Schedule(TrajectoryConfig(n_middle_steps=5))
    assert sched.n_slices == 46
    assert sched.n_chromosomes == 22
    middle = sched.slices[10:40]
    assert [s.chromosome for s in middle] == list(range(10, 16)) * 5
    kinds = [middle[6 * k].topology for k in range(5)]
    assert kinds == [TOPO_WALK_LEFT, TOPO_WALK_RIGHT] * 2 + [TOPO_WALK_LEFT]
    assert [s.chromosome for s in sched.slices[40:]] == list(range(16, 22))


def test_weights_sum_to_one_everywhere():
    for t in np.arange(-0.5, 4.0, 0.0005):
        parts = SCHED.blend(float(t))
        assert 1 <= len(parts) <= 2
        assert sum(p.weight for p in parts) == pytest.approx(1.0, abs=1e-12)
        assert all(0.0 <= p.weight <= 1.0 for p in parts)


def test_fades_last_50_ms_and_straddle_every_boundary():
    ts = np.arange(-0.2, 3.6, 1e-4) + 0.5e-4  # a fine grid that never lands on a fade edge
    fading = np.array([len(SCHED.blend(float(t))) == 2 for t in ts])
    # One fade per hand-over: 33 between slices, plus balance -> walk and walk -> balance.
    edges = np.flatnonzero(np.diff(fading.astype(int)))
    starts, ends = ts[edges[::2] + 1], ts[edges[1::2]]
    assert len(starts) == len(ends) == 35
    np.testing.assert_allclose(ends - starts, FADE, atol=2e-4)
    np.testing.assert_allclose((starts + ends) / 2, np.arange(35) * 0.1, atol=2e-4)


def test_fade_is_linear_from_the_earlier_to_the_next_network():
    for k in range(SCHED.n_slices + 1):
        b = k * 0.1
        for frac in (0.1, 0.25, 0.5, 0.9):
            t = b - FADE / 2 + frac * FADE
            before, after = SCHED.blend(t)
            assert before.weight == pytest.approx(1.0 - frac)
            assert after.weight == pytest.approx(frac)
            prev = (BALANCE, TOPO_BALANCE) if k == 0 else SCHED.slices[k - 1]
            nxt = (BALANCE, TOPO_BALANCE) if k == SCHED.n_slices else SCHED.slices[k]
            assert (before.chromosome, before.topology) == tuple(prev)
            assert (after.chromosome, after.topology) == tuple(nxt)


def test_each_slice_is_in_sole_control_at_its_middle():
    for i, s in enumerate(SCHED.slices):
        (part,) = SCHED.blend((i + 0.5) * 0.1)
        assert (part.chromosome, part.topology, part.weight) == (s.chromosome, s.topology, 1.0)


def test_balance_before_and_after_the_walk():
    for t in (-5.0, -0.1, -0.026, 3.426, 3.5, 100.0):
        (part,) = SCHED.blend(t)
        assert part == (BALANCE, TOPO_BALANCE, 1.0)
    first = SCHED.blend(0.0)
    assert [p.chromosome for p in first] == [BALANCE, 0]
    last = SCHED.blend(3.4)
    assert [p.chromosome for p in last] == [21, BALANCE]


def test_no_fade_switches_hard():
    sched = Schedule(TrajectoryConfig(crossfade_s=0.0))
    assert sched.blend(0.0999)[0].chromosome == 0
    assert sched.blend(0.1)[0].chromosome == 1
    assert sched.blend(0.3)[0].chromosome == 3  # 0.3 / 0.1 is 2.9999999999999996
    assert all(len(sched.blend(float(t))) == 1 for t in np.arange(-0.1, 3.5, 0.001))


def test_slices_that_do_not_fill_the_walk_are_refused():
    short = [(i, TOPO_STEP_OFF) for i in range(4)] + [(4 + i, TOPO_WALK_RIGHT) for i in range(29)]
    with pytest.raises(ScheduleError, match=r"33 slices of 0.1 s cover 3.3 s but the walk lasts 3.4 s"):
        Schedule(CFG, short)


def test_a_chromosome_cannot_be_both_step_off_and_walk():
    slices = list(SCHED.slices)
    slices[4] = (0, TOPO_WALK_RIGHT)
    with pytest.raises(ScheduleError, match="chromosome 0 is used both as step_off and as walk_right"):
        Schedule(CFG, slices)


def test_balance_and_gaps_are_refused():
    slices = list(SCHED.slices)
    slices[0] = (0, TOPO_BALANCE)
    with pytest.raises(ScheduleError, match="not an evolved one"):
        Schedule(CFG, slices)
    slices = list(SCHED.slices)
    slices[5] = (4, TOPO_WALK_RIGHT)  # chromosome 5 now unused
    with pytest.raises(ScheduleError, match=r"chromosomes \[5\] are never used"):
        Schedule(CFG, slices)
