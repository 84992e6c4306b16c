"""The control tick's shared kernels (worker/tick_kernels.py) and how the compiled walk is cached.

Both tick paths call the same kernels, so what is left to hold is that the kernels mean what the
Python code before them meant, and that numba's cache cannot keep a stale copy of a kernel inside
the compiled walk. The pieces that reproduce numpy are held to it in tests/test_native_tick.py.
"""

import math

import numpy as np

from demewalk.common import networks
from demewalk.worker import c_calls, tick_kernels
from demewalk.worker import native_loop as nl

LIMITS = np.array([0.6, 0.9, 40.0])  # fall height (m), tilt (rad), joint speed (rad/s)


def test_the_compiled_entry_points_are_keyed_on_the_files_they_compile_in():
    # numba keys a cached closure on what it closes over: an edit to any of these files recompiles.
    for entry in (nl.walk_ticks, nl.packed_block):
        cells = [c.cell_contents for c in entry.py_func.__closure__]
        assert cells == [nl._DEPENDENCIES]
    assert len(nl._DEPENDENCIES) == 64
    for module in (c_calls, tick_kernels, networks):
        assert module.__file__ is not None


def test_touches_tells_the_feet_from_a_fall():
    feet = np.array([5, 11, 5], dtype=np.int64)
    assert tick_kernels.touches(feet, 5, 11) == (True, True, False)
    assert tick_kernels.touches(np.array([11, 3], dtype=np.int64), 5, 11) == (False, True, True)
    assert tick_kernels.touches(np.zeros(0, dtype=np.int64), 5, 11) == (False, False, False)


def test_the_fall_test_and_its_shortcut_agree():
    rng = np.random.default_rng(3)
    for _ in range(200):
        q, qdot, pos = rng.normal(0, 1, 12), rng.normal(0, 20, 12), np.array([0.0, 0.0, rng.uniform(0.4, 1.2)])
        tilt = rng.uniform(0.0, 1.2)
        bound, qdot_max = tick_kernels.reading_bounds(q, qdot, pos)
        slow = tick_kernels.fall_test(q, qdot, pos, tilt, False, math.inf, math.inf, LIMITS)
        fast = tick_kernels.fall_test(q, qdot, pos, tilt, False, bound, qdot_max, LIMITS)
        assert slow == fast
        assert slow[2] == (pos[2] < 0.6 or tilt > 0.9 or bool(np.abs(qdot).max() > 40.0))
    q = np.zeros(12)
    q[3] = math.nan
    assert tick_kernels.reading_bounds(q, np.zeros(12), np.zeros(3))[0] == math.inf
    assert tick_kernels.fall_test(q, np.zeros(12), np.array([0.0, 0.0, 1.0]), 0.0, False, math.inf, math.inf,
                                  LIMITS) == (False, True, True)


def test_the_error_terms_are_squares_or_magnitudes_as_configured():
    sums = np.zeros(6)
    err = np.array([0.1, -0.2, 0.3])
    tick_kernels.add_errors(sums, np.array([1, 0, 1, 0, 0, 1]), 0.5, -0.25, -2.0, -0.1, err, 0.0, 0.3)
    assert sums.tolist() == [0.25 * 0.25, 0.5, 4.0, 0.1, float(np.abs(err).sum()), 0.3 * 0.3]
    com_off, joint_err = np.empty(3), np.empty(3)
    support = tick_kernels.tick_errors(np.array([1.0, 2.0, 3.0]), np.array([0.5, 0.5, 0.5]), np.array([0.25, 1.0, 2.0]),
                                       np.array([3.0, 4.0, 1.0]), np.array([0.0, 0.0, 0.0]), np.ones(3), err, com_off,
                                       joint_err)
    assert support == 5.0
    assert com_off.tolist() == [0.25, 0.5, 0.5]
    assert joint_err.tolist() == (1.0 - err).tolist()
