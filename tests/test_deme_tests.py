import itertools

import pytest

from demewalk.common.config import RunConfig
from demewalk.common.deme_tests import deme_tests


@pytest.fixture
def trial():
    return RunConfig().trial


def test_paper_ladder_has_19_demes_with_paper_lengths(trial):
    tests = deme_tests(trial, 3.4)
    assert len(tests) == 19
    for t in tests[:15]:
        assert t.after == "inhibited"
        assert t.control_end_s == pytest.approx(0.4 + 0.2 * t.deme)
        assert t.end_s == pytest.approx(t.control_end_s + 0.6)
    assert tests[0].end_s == pytest.approx(1.0)
    assert tests[1].end_s == pytest.approx(1.2)
    for t in tests[15:]:
        assert t.after == "balance"
        assert t.control_end_s == t.end_s
        assert t.end_s == pytest.approx(3.4 + 0.6 * (t.deme - 14))


def test_every_deme_is_longer_than_the_last(trial):
    tests = deme_tests(trial, 3.4)
    assert [t.deme for t in tests] == list(range(len(tests)))
    for a, b in itertools.pairwise(tests):
        assert b.end_s > a.end_s
        assert b.control_end_s > a.control_end_s


def test_longer_walk_gives_longer_ladder(trial):
    # Two more full middle steps of 0.6 s each add 6 demes.
    assert len(deme_tests(trial, 3.4 + 1.2)) == 19 + 6


def test_walk_that_does_not_fit_the_steps_is_refused(trial):
    with pytest.raises(ValueError, match="whole"):
        deme_tests(trial, 3.45)
