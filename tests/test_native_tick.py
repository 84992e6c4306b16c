"""The compiled control tick (worker/native_binding.NativeTick) against the Python tick, bit for bit.

Every trial result (time survived, each score term, the total) must be identical on both paths:
over all 19 deme tests, with sensor noise on and off, for the zero genome and random genomes with
weights from 0.01 to 10 in size, through hand-overs to Python mid-walk and through a divergence.
The pieces that reproduce numpy's own arithmetic (its BLAS calls, its pairwise sums, Python's
min and max) are held to numpy directly. Nothing asserts on timings.
"""

import math
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from demewalk.common.config import RunConfig
from demewalk.common.messages import TrialResult
from demewalk.worker import c_calls, c_symbols, native_binding, tick_kernels
from demewalk.worker import native_loop as nl
from demewalk.worker.trial import TrialRunner
from tests.helpers import pinned_pybullet, require
from tests.tick_cases import CFG, CONFIGS, SCALES, as_record, genome

ROOT = Path(__file__).resolve().parents[1]
SEEDS = (11, 22)

@pytest.fixture(scope="module")
def c_api() -> None:
    """For the compiled-versus-Python tests: skip where pybullet's client table or numpy's BLAS is not
    found (or DEMEWALK_NO_NATIVE_LOOP=1); in CI with the pinned pybullet, fail instead."""
    require(c_symbols.find_c_api() is not None, "pybullet's C API (client table) for the compiled tick",
            pinned_pybullet())
    require(native_binding.blas_api() is not None, "numpy's OpenBLAS dgemv/ddot for the compiled tick",
            pinned_pybullet())


#: The tests that compare or drive the compiled tick; the pure pieces and the disable variable need neither.
needs_c_api = pytest.mark.usefixtures("c_api")


def _whole_walk(runner: TrialRunner, run: Callable[[], TrialResult], native: bool) -> TrialResult:
    """run() (one trial of runner), checked to have walked on the compiled tick from start to end or
    fall with no hand-over if native, else in Python alone: a tick that handed its walks over to
    Python at once would otherwise compare Python with Python."""
    started, whole = runner.native_walks, runner.native_whole_walks
    tr = run()
    assert runner.native_walks == started + native, "the compiled tick started exactly when asked"
    assert runner.native_whole_walks == whole + native, "the compiled tick took the walk to its end, no hand-over"
    return tr


def _both_paths(runner: TrialRunner, g: np.ndarray, deme: int, seed: int) -> tuple[dict, dict]:
    out = []
    for native in (False, True):
        runner.native_tick = native
        out.append(as_record(_whole_walk(runner, lambda: runner.run_trial(g, runner.tests[deme], seed), native)))
    return out[0], out[1]


@needs_c_api
@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_every_deme_gives_identical_trials_on_the_compiled_and_the_python_tick(name):
    random_scales = SCALES[1:]
    survived = []
    with TrialRunner(CONFIGS[name]) as runner:
        for deme in range(len(runner.tests)):
            seed = SEEDS[deme % 2]
            for scale in (0.0, random_scales[deme % len(random_scales)]):
                py, native = _both_paths(runner, genome(runner.layout, scale, seed=deme), deme, seed)
                assert native == py, f"deme {deme}, weights of size {scale}"
                survived.append((py["fell"], float.fromhex(py["time_survived_s"])))
    assert len(runner.tests) == 19
    assert any(fell for fell, _ in survived) and not all(fell for fell, _ in survived), "falls and whole tests"
    assert max(t for _, t in survived) > 2.0


@needs_c_api
@pytest.mark.parametrize("cfg", [CFG, RunConfig()], ids=["without-sole-torsion", "default"])
def test_every_weight_size_at_the_longest_deme(cfg):
    with TrialRunner(cfg) as runner:
        for scale in SCALES:
            py, native = _both_paths(runner, genome(runner.layout, scale, seed=3), 18, SEEDS[1])
            assert native == py, f"weights of size {scale}"


@needs_c_api
@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_a_hand_over_to_python_mid_walk_changes_nothing(name):
    with TrialRunner(CONFIGS[name]) as runner:
        g = genome(runner.layout, 0.1, seed=4)
        def trial() -> TrialResult:
            return runner.run_trial(g, runner.tests[14], SEEDS[0])

        runner.native_tick = False
        ref = as_record(_whole_walk(runner, trial, False))
        runner.native_tick = True
        assert as_record(_whole_walk(runner, trial, True)) == ref, "no hand-over"
        assert runner._tick, "the compiled tick is built"

        def handed_over() -> TrialResult:
            """trial(), checked to have started on the compiled tick and been handed over to Python."""
            started, whole = runner.native_walks, runner.native_whole_walks
            tr = trial()
            assert (runner.native_walks, runner.native_whole_walks) == (started + 1, whole), "a hand-over"
            return tr

        for tick in (0, 1, 5, 6, 77, 150):
            runner._tick.settings[nl.Q_HANDOFF_TICK] = tick
            assert as_record(handed_over()) == ref, f"hand-over at tick {tick}"
        # More contact points than the tick reads itself: World.measure() asks for them from Python.
        runner._tick.settings[nl.Q_HANDOFF_TICK] = -1
        runner._tick.settings[nl.Q_MAX_CONTACTS] = 0
        assert as_record(handed_over()) == ref
    assert float.fromhex(ref["time_survived_s"]) > 1.5, "the hand-overs fell inside the walk"


@needs_c_api
def test_a_tick_hook_takes_the_python_tick_and_sees_the_same_trial():
    with TrialRunner(CFG) as runner:
        g = genome(runner.layout, 0.1, seed=8)
        native = as_record(_whole_walk(runner, lambda: runner.run_trial(g, runner.tests[9], SEEDS[0]), True))
        seen = []
        hooked = as_record(_whole_walk(
            runner, lambda: runner.run_trial(g, runner.tests[9], SEEDS[0], on_tick=lambda t, m, c: seen.append(t)),
            False))
    assert hooked == native
    assert len(seen) > 100


@needs_c_api
def test_a_diverging_simulation_is_the_same_fall_on_both_ticks_and_in_python_physics():
    results = []
    for native_physics, native_tick in ((False, False), (True, False), (True, True)):
        with TrialRunner(CFG) as runner:
            runner.world.native_enabled = native_physics
            runner.native_tick = native_tick
            g = runner.layout.zeros()
            runner.run_trial(g, runner.tests[5], SEEDS[1])
            # A NaN in one cylinder's parameters makes its torque NaN from the first physics step on.
            runner.world.actuators._cyl[4, 0] = np.nan
            results.append(runner.run_trial(g, runner.tests[5], SEEDS[1]))
            # Both walks on the compiled tick to their end or fall (the diverging one too), no hand-over.
            assert runner.native_walks == runner.native_whole_walks == (2 if native_tick else 0)
    assert results[0] == results[1] == results[2]
    assert results[0].fell and results[0].diverged and math.isfinite(results[0].total)
    assert results[0].time_survived_s < 0.1


def test_the_disable_variable_keeps_the_tick_in_python():
    code = ("from demewalk.worker import native_binding; from demewalk.common.config import RunConfig; "
            "from demewalk.worker.trial import TrialRunner\n"
            "with TrialRunner(RunConfig()) as r:\n"
            "    r.run_trial(r.layout.zeros(), r.tests[0], 11)\n"
            "    print(native_binding.blas_api() is None, r.native_walks, r.world.native_loop)")
    env = {**os.environ, c_symbols.DISABLE_ENV: "1"}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=env,
                       timeout=300, check=True)
    assert p.stdout.split()[-3:] == ["True", "0", "False"]


# -- the pieces that reproduce numpy ---------------------------------------------------------------
@needs_c_api
def test_the_blas_calls_and_the_pairwise_sum_are_numpys():
    fns = native_binding.blas_api()
    rng = np.random.default_rng(99)
    y = np.empty(3)
    for _ in range(300):
        scale = 10.0 ** rng.uniform(-4.0, 4.0)
        masses = rng.uniform(0.1, 30.0, 13)
        buf = rng.normal(0.0, scale, 5 + 36)
        c_calls.com_blas(fns, masses, buf.ctypes.data + 40, y)
        assert np.array_equal(y, masses[1:] @ buf[5:].reshape(12, 3))
        for n in (3, 12):
            v = rng.normal(0.0, scale, n)
            assert c_calls.dot_blas(fns, v) == float(np.dot(v, v))
        v = rng.normal(0.0, scale, 3)
        assert math.sqrt(c_calls.dot_blas(fns, v)) == float(np.linalg.norm(v))
        for n in range(1, 30):
            a = rng.normal(0.0, scale, n) * rng.choice([1.0, 1e8, 1e-8], n)
            assert tick_kernels.pairwise_sum(a) == float(a.sum()), n
            assert tick_kernels.pairwise_sum(np.abs(a)) == float(np.abs(a).sum()), n


def test_clipping_follows_pythons_min_and_max():
    for x in (-2.0, -1.0, -0.5, -0.0, 0.0, 0.3, 1.0, 1.5, math.inf, -math.inf, math.nan):
        want = max(-1.0, min(1.0, x))
        got = tick_kernels.clip_unit(x)
        assert (got == want and math.copysign(1.0, got) == math.copysign(1.0, want)) or (got != got and want != want)

