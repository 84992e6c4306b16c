"""The whole task (the last deme's test) on held-out conditions that no run draws.

The suggested walk with the balancer (the zero genome) must not do the task alone, or evolving
the networks would prove nothing.
"""

from __future__ import annotations

import pytest

from demewalk.common.config import RunConfig
from demewalk.common.deme_tests import ladder
from demewalk.master.ladder_check import check_ladder
from demewalk.master.selection import TEST_SEED


@pytest.mark.slow
def test_the_zero_genome_alone_fails_the_whole_task_in_most_held_out_conditions() -> None:
    cfg = RunConfig()
    whole = len(ladder(cfg)) - 1
    (row,) = check_ladder(cfg, demes=[whole], n_conditions=60, seed=TEST_SEED)
    assert row.deme == whole and row.test_length_s == ladder(cfg)[whole].end_s
    assert row.survived_whole < 0.5, f"the zero genome survived {row.survived_whole:.0%} of 60 whole-task trials"
