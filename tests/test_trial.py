"""The trial protocol and evaluate(): caching, determinism across processes, every deme, divergence."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from demewalk.common.config import RunConfig, apply_overrides
from demewalk.common.deme_tests import ladder
from demewalk.common.messages import EvalJob
from demewalk.common.seeding import held_out_seeds
from demewalk.worker.trial import TrialRunner, trial_condition

ROOT = Path(__file__).resolve().parents[1]
CFG = RunConfig()
SEEDS = (11, 22, 33, 44, 55)


@pytest.fixture(scope="module")
def runner():
    r = TrialRunner(CFG)
    yield r
    r.close()


def _genome(runner, seed=3, scale=0.3):
    rng = np.random.default_rng(seed)
    return rng.normal(0.0, scale, runner.layout.n_weights).astype(np.float32)


def _job(runner, genome, deme, seeds=SEEDS):
    return EvalJob(run_id="t", job_id="t:0:1", generation=0, deme=deme, genome=runner.layout.to_bytes(genome),
                   trial_seeds=seeds, config_digest=CFG.digest())


def test_conditions_come_from_the_seed_alone():
    a, b = trial_condition(CFG, 5), trial_condition(CFG, 5)
    assert a == b and trial_condition(CFG, 6) != a
    t = CFG.trial
    for s in range(50):
        c = trial_condition(CFG, s)
        assert t.push_impulse_min_n_s <= c.push_impulse_n_s <= t.push_impulse_max_n_s
        assert abs(c.width_offset_m) <= t.foot_spacing_range_m


def test_cached_and_uncached_prewalk_give_identical_scores(runner):
    g = _genome(runner)
    test = runner.tests[2]
    uncached = [runner.run_trial(g, test, s, use_cache=False) for s in SEEDS[:3]]
    sims = runner.prewalk_sims
    cached_first = [runner.run_trial(g, test, s, use_cache=True) for s in SEEDS[:3]]
    cached_again = [runner.run_trial(g, test, s, use_cache=True) for s in SEEDS[:3]]
    assert runner.prewalk_sims == sims + 3, "the second cached pass simulated nothing before the walk"
    assert uncached == cached_first == cached_again


def test_every_deme_runs_the_same_task_with_its_own_length(runner):
    tests = ladder(CFG)
    assert len(tests) == 19
    zero = runner.layout.zeros()
    for test in tests:
        tr = runner.run_trial(zero, test, SEEDS[0])
        assert tr.test_length_s == test.end_s
        assert 0.0 <= tr.time_survived_s <= test.end_s + 1e-9
        # Time survived is measured to the 10 ms control step.
        assert abs(tr.time_survived_s * 100 - round(tr.time_survived_s * 100)) < 1e-6
        assert tr.fell or tr.time_survived_s == pytest.approx(test.end_s)
        w = {"time": CFG.score.time_weight_per_s, "pitch": -CFG.score.pitch_weight,
             "roll": -CFG.score.roll_weight, "yaw": -CFG.score.yaw_weight, "com": -CFG.score.com_weight,
             "joints": -CFG.score.joint_weight, "support": -CFG.score.support_weight}
        assert tr.total == pytest.approx(sum(w[k] * v for k, v in tr.terms.items()))


def test_score_is_the_mean_of_the_trials(runner):
    res = runner.evaluate(_job(runner, _genome(runner), 1))
    assert len(res.trials) == 5
    assert res.score == pytest.approx(np.mean([t.total for t in res.trials]))


def test_bad_jobs_are_refused_with_a_clear_error(runner):
    g = _genome(runner)
    with pytest.raises(ValueError, match="deme 19 outside"):
        runner.evaluate(_job(runner, g, 19))
    bad = _job(runner, g, 0).model_copy(update={"config_digest": "0" * 64})
    with pytest.raises(ValueError, match="config"):
        runner.evaluate(bad)
    short = _job(runner, g, 0).model_copy(update={"genome": b"\x00" * 12})
    with pytest.raises(ValueError, match="genome"):
        runner.evaluate(short)


def test_divergence_is_a_fall_at_that_moment(runner, monkeypatch):
    g = runner.layout.zeros()
    test = runner.tests[5]
    real_step = runner.world.actuators.step
    calls = {"n": 0}

    def exploding(q, qdot):
        calls["n"] += 1
        tau = real_step(q, qdot)
        return tau * np.nan if calls["n"] > 300 else tau

    monkeypatch.setattr(runner.world.actuators, "step", exploding)
    tr = runner.run_trial(g, test, SEEDS[1])
    assert tr.fell and tr.diverged
    assert tr.time_survived_s < test.end_s
    assert np.isfinite(tr.total)


_CHILD = """
import json, sys
from demewalk.common.config import RunConfig, apply_overrides
from demewalk.common.messages import EvalJob
from demewalk.common.seeding import held_out_seeds
from demewalk.worker.trial import TrialRunner
job = EvalJob.model_validate_json(sys.stdin.read())
with TrialRunner(RunConfig()) as r:
    print(r.evaluate(job).model_copy(update={"wall_time_s": 0.0}).model_dump_json())
"""


def test_same_job_in_two_fresh_processes_is_bit_identical(runner):
    job = _job(runner, _genome(runner, seed=9), 3, seeds=SEEDS[:2])
    outs = []
    for _ in range(2):
        p = subprocess.run([sys.executable, "-c", _CHILD], input=job.model_dump_json(), capture_output=True,
                           text=True, cwd=ROOT, timeout=300, check=True)
        outs.append(json.loads(p.stdout.strip().splitlines()[-1]))
    assert outs[0] == outs[1]
    here = runner.evaluate(job).model_copy(update={"wall_time_s": 0.0}).model_dump(mode="json")
    assert here == outs[0]


def test_sensor_noise_depends_on_the_trial_not_on_what_ran_before():
    from demewalk.common.config import apply_overrides

    cfg = apply_overrides(CFG, ["world.imu_gyro_noise_rad_s=0.5", "world.imu_accel_noise_m_s2=2.0",
                                "world.joint_angle_noise_rad=0.01"])
    layout_runner = TrialRunner(cfg)
    other = TrialRunner(cfg)
    try:
        g = _genome(layout_runner, seed=4)
        test = layout_runner.tests[1]
        first = layout_runner.run_trial(g, test, SEEDS[0])
        other.run_trial(g, test, SEEDS[1])  # a different trial first, in the other runner
        again = other.run_trial(g, test, SEEDS[0], use_cache=False)
        assert first == again
        clean = TrialRunner(CFG)
        try:
            assert clean.run_trial(g, test, SEEDS[0]) != first, "the noise reaches the trial"
        finally:
            clean.close()
    finally:
        layout_runner.close()
        other.close()


def test_a_condition_that_falls_before_the_walk_is_replaced(monkeypatch):
    import demewalk.worker.trial as trial_mod

    runner = TrialRunner(CFG)
    try:
        real = runner._simulate_prewalk
        calls: list[int] = []

        def first_falls(cond):
            calls.append(cond.attempt)
            fell = real(cond)
            return True if cond.attempt == 0 else fell

        monkeypatch.setattr(runner, "_simulate_prewalk", first_falls)
        tr = runner.run_trial(runner.layout.zeros(), runner.tests[0], SEEDS[2])
        assert calls[:2] == [0, 1]
        assert tr.condition == 1 and tr.time_survived_s > 0
        assert trial_mod.trial_condition(CFG, SEEDS[2], 1) != trial_mod.trial_condition(CFG, SEEDS[2], 0)
    finally:
        runner.close()


def _max_yaw_and_survival(cfg: RunConfig, seed: int) -> tuple[float, float]:
    """The largest torso yaw (rad) the zero genome reaches in the whole task, and its time survived (s)."""
    yaw = [0.0]

    def hook(t: float, m, ctrl) -> None:
        yaw[0] = max(yaw[0], abs(m.torso_rpy[2]))

    with TrialRunner(cfg) as runner:
        r = runner.run_trial(runner.layout.zeros(), runner.tests[18], seed, on_tick=hook)
    return yaw[0], r.time_survived_s


def test_the_soles_torsional_friction_stops_the_robot_spinning_on_one_corner():
    # Without it the stance foot, on one corner in the swing, pivots freely: the suggested walk turns
    # the whole robot by more than a radian within a step. The flat sole's torsional friction stops it.
    seed = held_out_seeds(555, 1)[0]
    free_yaw, _ = _max_yaw_and_survival(apply_overrides(RunConfig(), ["world.foot_spinning_friction_m=0"]), seed)
    held_yaw, held_t = _max_yaw_and_survival(RunConfig(), seed)
    assert free_yaw > 1.0
    assert held_yaw < 0.5
    assert held_t > 1.0, "the walk got going"
