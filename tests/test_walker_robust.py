"""Issue 28's targets for walker-robust (common/data/walker-robust.json), on held-out conditions.

20 conditions of seed 555 a point, measured as `demewalk robustness measure` measures
them (the paper's task with nothing drawn but its push and stance). Skipped while the walker is not
shipped. By the CPU the shipped walker's points took (docs/robustness.json, cpu_s), they will cost
about 160 s of one core, which the suite's budget must make room for when it ships.
"""

from __future__ import annotations

import pytest

from demewalk.common.resources import WALKER_ROBUST_FILE
from demewalk.master.robustness import TARGET_CONDITIONS, TARGET_SEED, measure_point, on_floor, with_walk

#: The floors of the targets (combined friction mu).
TARGET_MUS = (0.4, 0.5, 0.7, 1.0, 1.25, 1.6, 2.0)

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not WALKER_ROBUST_FILE.is_file(), reason="walker-robust is not shipped yet (issue 28)"),
]


@pytest.fixture(scope="module")
def robust():
    from demewalk.master.export import load_controller

    return load_controller(WALKER_ROBUST_FILE)


def test_walker_robust_does_the_three_step_task_on_every_target_floor(robust) -> None:
    cfg, genome = robust
    for mu in TARGET_MUS:
        p = measure_point("floor", on_floor(cfg, mu), genome, TARGET_CONDITIONS, TARGET_SEED)
        assert p.n_middle_steps == 3 and p.mu == pytest.approx(mu)
        assert p.survived_whole >= 0.8, f"walker-robust survived {p.survived_whole:.0%} of the task at mu = {mu}"


def test_walker_robust_walks_31_steps_and_keeps_its_balance(robust) -> None:
    cfg, genome = robust
    p = measure_point("walk", with_walk(cfg, 31), genome, TARGET_CONDITIONS, TARGET_SEED)
    assert p.distance_m == pytest.approx(9.6) and p.mu == pytest.approx(0.81)
    assert p.survived_whole >= 0.8, f"walker-robust survived {p.survived_whole:.0%} of the 31-step walks"


def test_the_zero_genome_still_fails_alone_on_every_target_floor(robust) -> None:
    cfg, _ = robust
    for mu in TARGET_MUS:
        p = measure_point("floor", on_floor(cfg, mu), None, TARGET_CONDITIONS, TARGET_SEED)
        assert p.survived_whole < 0.5, f"the zero genome survived {p.survived_whole:.0%} of the task at mu = {mu}"
