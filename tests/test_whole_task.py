"""The whole task (the last deme's test) on held-out conditions that no run draws.

The suggested walk with the balancer (the zero genome) must not do the task alone, or evolving
the networks would prove nothing; the shipped walker (common/data/walker.json, exported from the
ladder run `ladder-r6`, runs/README.md) must do it in most conditions.
"""

from __future__ import annotations

import pytest

from demewalk.common.config import RunConfig
from demewalk.common.deme_tests import ladder
from demewalk.common.resources import WALKER_FILE
from demewalk.master.export import read_controller
from demewalk.master.ladder_check import check_ladder
from demewalk.master.selection import DEFAULT_SEED, TEST_SEED


@pytest.mark.slow
def test_the_zero_genome_alone_fails_the_whole_task_in_most_held_out_conditions() -> None:
    # Under the default config and under the walker's, the task it is judged on (once if they are one).
    configs = {c.digest(): c for c in (RunConfig(), read_controller(WALKER_FILE).config)}
    for cfg in configs.values():
        whole = len(ladder(cfg)) - 1
        (row,) = check_ladder(cfg, demes=[whole], n_conditions=60, seed=TEST_SEED)
        assert row.deme == whole and row.test_length_s == ladder(cfg)[whole].end_s
        assert row.survived_whole < 0.5, (f"the zero genome survived {row.survived_whole:.0%} of 60 whole-task "
                                          f"trials under config {cfg.digest()[:12]}")


def test_the_shipped_walker_says_where_it_came_from() -> None:
    ctrl = read_controller(WALKER_FILE)
    prov = ctrl.provenance
    assert prov["run"] == "ladder-r6" and prov["archive"] == "ladder-r6.dwa"
    assert prov["deme"] == len(ladder(ctrl.config)) - 1
    assert 0 < prov["generation"] <= prov["archive_generation"], "the archive named holds its generation"
    # Chosen on held-out conditions of another seed than the ones that judge it below.
    assert prov["selection"]["seed"] == DEFAULT_SEED != TEST_SEED


@pytest.mark.slow
def test_the_shipped_walker_survives_the_whole_task_in_most_held_out_conditions() -> None:
    ctrl = read_controller(WALKER_FILE)
    whole = len(ladder(ctrl.config)) - 1
    (row,) = check_ladder(ctrl.config, ctrl.genome, demes=[whole], n_conditions=20, seed=TEST_SEED)
    assert row.deme == whole and row.test_length_s == ladder(ctrl.config)[whole].end_s
    assert row.survived_whole >= 0.8, f"the walker survived {row.survived_whole:.0%} of 20 whole-task trials"
