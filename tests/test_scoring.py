import numpy as np
import pytest

from demewalk.common.config import ScoreConfig
from demewalk.worker.scoring import TERMS, ScoreAccumulator


def _run(cfg, n=50, rpy=(0.0, 0.0, 0.0), com=0.0, joints=0.0, support=0.0, survived=0.5):
    acc = ScoreAccumulator(cfg)
    for _ in range(n):
        acc.add(rpy, com, np.full(12, joints), support)
    return acc.finish(survived)


def test_total_is_weighted_sum_of_terms():
    cfg = ScoreConfig(pitch_form="square", com_form="square")
    terms, total = _run(cfg, rpy=(0.05, -0.1, 0.02), com=0.03, joints=0.01, support=0.02, survived=0.4)
    assert set(terms) == set(TERMS)
    w = ScoreAccumulator(cfg).weights()
    assert total == pytest.approx(sum(w[k] * terms[k] for k in TERMS))
    assert w["time"] > 0 and all(w[k] < 0 for k in TERMS if k != "time")


@pytest.mark.parametrize(
    ("term", "kwargs"),
    [
        ("pitch", {"rpy": (0.0, 0.1, 0.0)}),
        ("roll", {"rpy": (0.1, 0.0, 0.0)}),
        ("yaw", {"rpy": (0.0, 0.0, 0.1)}),
        ("com", {"com": 0.1}),
        ("joints", {"joints": 0.1}),
        ("support", {"support": 0.1}),
    ],
)
def test_each_term_responds_to_what_it_measures(term, kwargs):
    cfg = ScoreConfig()
    base_terms, base_total = _run(cfg)
    terms, total = _run(cfg, **kwargs)
    assert terms[term] > base_terms[term]
    assert total < base_total
    for other in TERMS:
        if other not in (term, "time"):
            assert terms[other] == base_terms[other]


def test_abs_and_square_forms():
    a, _ = _run(ScoreConfig(pitch_form="abs"), n=10, rpy=(0, -0.2, 0))
    s, _ = _run(ScoreConfig(pitch_form="square"), n=10, rpy=(0, -0.2, 0))
    assert a["pitch"] == pytest.approx(10 * 0.2)
    assert s["pitch"] == pytest.approx(10 * 0.04)


def test_time_is_predominant_for_moderate_errors():
    cfg = ScoreConfig()
    _, short = _run(cfg, n=50, rpy=(0.05, 0.05, 0.05), com=0.05, joints=0.05, support=0.05, survived=0.5)
    _, long = _run(cfg, n=100, rpy=(0.05, 0.05, 0.05), com=0.05, joints=0.05, support=0.05, survived=1.0)
    assert long > short


def test_non_finite_errors_give_a_finite_bad_total():
    terms, total = _run(ScoreConfig(), n=3, rpy=(float("nan"), 0.0, 0.0))
    assert np.isfinite(total) and terms["roll"] == 1e6
