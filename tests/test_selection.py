"""export --select: a deme's best chosen by held-out trials on conditions disjoint from the test's.

The ranking is checked alone on made-up outcomes; the selection on the tiny real run (viz_fixtures),
against trials re-run here through TrialRunner, in this process and in spawned workers.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest

from demewalk.common.config import apply_overrides
from demewalk.common.genome import GenomeLayout
from demewalk.common.seeding import held_out_seeds
from demewalk.master.export import VizError, config_at, pick_best, pick_run, read_controller
from demewalk.master.selection import (
    DEFAULT_SEED,
    TEST_SEED,
    Outcome,
    candidates,
    choose,
    choose_finalist,
    final_seeds,
    joined,
    rank,
    selection_seeds,
    try_candidates,
)
from demewalk.worker.trial import TrialRunner
from tests import viz_fixtures as vf
from tests.viz_fixtures import assert_clean_failure, run_cli

tiny_db, tiny_store = vf.tiny_db, vf.tiny_store

#: The tiny run's deme 2 has a stored best in generations 1 and 2, which differ on held-out trials.
DEME = 2
N = 3


def _o(generation: int, times: tuple[float, ...], totals: tuple[float, ...], length: float = 1.0) -> Outcome:
    return Outcome(generation, 100 + generation, 5.0, length, times, totals)


def test_rank_orders_by_survival_then_time_then_score_then_generation() -> None:
    all_up = _o(1, (1.0, 1.0, 1.0), (1.0, 1.0, 1.0))  # the least score, the earliest generation
    two_long = _o(2, (1.0, 1.0, 0.9), (9.0, 9.0, 9.0))
    two_short = _o(3, (1.0, 1.0, 0.5), (9.0, 9.0, 9.0))
    two_long_better = _o(4, (1.0, 0.9, 1.0), (9.0, 9.0, 9.5))  # the same times as two_long, in another order
    two_long_later = _o(5, (0.9, 1.0, 1.0), (9.0, 9.0, 9.0))  # equal to two_long but for the generation
    one = _o(6, (1.0, 0.2, 0.2), (20.0, 20.0, 20.0))
    got = rank([one, two_short, two_long, all_up, two_long_later, two_long_better])
    assert [o.generation for o in got] == [1, 4, 5, 2, 3, 6]
    assert rank([]) == []


def test_the_whole_test_is_survived_up_to_rounding_of_the_time() -> None:
    o = _o(1, (1.4 - 1e-10, 1.4 - 1e-6, 1.4, 0.0), (0.0, 0.0, 0.0, 0.0), length=1.4)
    assert (o.n_survived, o.survived_share) == (2, 0.5)
    assert o.mean_time_s == pytest.approx((4.2 - 1e-6 - 1e-10) / 4)


def test_the_selection_conditions_are_not_the_tests() -> None:
    test = set(held_out_seeds(TEST_SEED, 60))
    assert held_out_seeds(TEST_SEED, 20) == held_out_seeds(TEST_SEED, 60)[:20]  # why the test's seed is refused
    assert not set(selection_seeds(60)) & test
    assert selection_seeds(5) == held_out_seeds(DEFAULT_SEED, 5) and DEFAULT_SEED != TEST_SEED
    with pytest.raises(VizError, match="select on the test set"):
        selection_seeds(5, TEST_SEED)
    with pytest.raises(VizError, match="at least 1"):
        selection_seeds(0)


def test_candidates_are_the_stored_bests_most_recent_first_cut(tiny_store) -> None:
    run = pick_run(tiny_store, None)
    stats = {s.generation: s.best_individual for s in tiny_store.deme_stats(run.id) if s.deme == 0}
    everything = candidates(tiny_store, run, 0)
    assert [b.evaluation.generation for b in everything] == sorted(stats) == [0, 1, 2]
    assert [b.individual.id for b in everything] == [stats[g] for g in sorted(stats)]
    assert [b.individual.id for b in everything] == [pick_best(tiny_store, run, 0, g).individual.id for g in stats]
    assert [b.evaluation.generation for b in candidates(tiny_store, run, 0, limit=2)] == [1, 2]
    assert [b.evaluation.generation for b in candidates(tiny_store, run, 0, since_generation=1)] == [1, 2]
    assert [b.evaluation.generation for b in candidates(tiny_store, run, 0, 2, limit=5)] == [2]
    with pytest.raises(VizError, match=re.escape("no stored best from generation 3 on; generations with a best "
                                                 "of deme 0: 0-2")):
        candidates(tiny_store, run, 0, since_generation=3)
    with pytest.raises(VizError, match="deme 18 has no stored best; demes with a best"):
        candidates(tiny_store, run, 18)


def _rerun(store, run) -> dict[int, tuple[int, float, float, float]]:
    """Deme DEME's stored best of each generation tried here: generation -> (id, share, mean time, mean score)."""
    seeds = held_out_seeds(DEFAULT_SEED, N)
    out = {}
    runners: dict[str, TrialRunner] = {}  # one per config: its world and pre-walks made once
    try:
        for s in store.deme_stats(run.id):
            if s.deme != DEME or s.best_individual is None:
                continue
            cfg = config_at(store, run, s.generation)
            genome = GenomeLayout.from_config(cfg.trajectory, cfg.network).from_bytes(
                store.individual(run.id, s.best_individual).genome)
            runner = runners.get(cfg.digest()) or runners.setdefault(cfg.digest(), TrialRunner(cfg))
            test = runner.tests[DEME]
            trials = [runner.run_trial(genome, test, seed) for seed in seeds]
            times = np.array([t.time_survived_s for t in trials])
            out[s.generation] = (s.best_individual, float(np.mean(times >= test.end_s)), float(np.mean(times)),
                                 float(np.mean([t.total for t in trials])))
    finally:
        for runner in runners.values():
            runner.close()
    return out


def test_select_exports_the_best_on_held_out_trials(tiny_db: Path, tiny_store, tmp_path: Path) -> None:
    out = tmp_path / "chosen.json"
    res = run_cli("export", tiny_db, "--deme", DEME, "--select", N, "--out", out)
    assert res.code == 0, res.err
    prov = read_controller(out).provenance
    run = pick_run(tiny_store, None)
    again = _rerun(tiny_store, run)
    assert len(again) == 2, "the tiny run should give deme 2 two candidates"
    best_gen = max(again, key=lambda g: (again[g][1], again[g][2], again[g][3], g))
    ind, share, mean_time, mean_score = again[best_gen]
    assert (prov["generation"], prov["deme"], prov["individual_id"]) == (best_gen, DEME, ind)
    sel = prov["selection"]
    assert (sel["n_conditions"], sel["seed"], sel["candidates"], sel["generations"]) == (N, DEFAULT_SEED, 2, "1-2")
    assert (sel["survived_share"], sel["mean_time_s"], sel["mean_score"]) == (share, mean_time, mean_score)
    assert sel["test_length_s"] == 1.4
    # The table: a row per candidate (generation, individual, in-run score, survived %, of N, mean time,
    # mean score), best first, the chosen one marked.
    rows = [ln.split() for ln in res.out.splitlines() if re.match(r"[* ] +\d+ +\d+ ", ln)]
    assert rows[0][0] == "*" and all(r[0] != "*" for r in rows[1:])
    assert rows[0][1:3] == [str(best_gen), str(ind)] and sorted(int(r[-7]) for r in rows) == sorted(again)
    assert rows[0][-3:] == [str(round(share * N)), f"{mean_time:.2f}", f"{mean_score:.2f}"]
    # The file is the normal export of that individual, plus the selection.
    plain = tmp_path / "plain.json"
    assert run_cli("export", tiny_db, "--deme", DEME, "--generation", best_gen, "--out", plain).code == 0
    a, b = json.loads(out.read_text()), json.loads(plain.read_text())
    for doc in (a, b):
        doc["provenance"].pop("exported_at")
    a["provenance"].pop("selection")
    assert a == b


def test_worker_processes_give_the_same_outcomes(tiny_store) -> None:
    run = pick_run(tiny_store, None)
    bests = candidates(tiny_store, run, DEME)
    seeds = selection_seeds(2)
    seen: list[int] = []
    here = try_candidates(bests, seeds)
    there = try_candidates(bests, seeds, processes=2, on_outcome=lambda o: seen.append(o.generation))
    assert there == here and len(here) == 2
    assert seen == [1, 2]


def test_bad_select_arguments_get_one_line(tiny_db: Path, tmp_path: Path) -> None:
    out = tmp_path / "c.json"
    cases = [
        (("--select", 3, "--generation", 1), "cannot be combined with --generation"),
        (("--select", 0), "--select: 0 is not at least 1"),
        (("--select", 3, "--select-seed", TEST_SEED), "select on the test set"),
        (("--candidates", 2, "--processes", 2), "--candidates, --processes need --select N"),
        (("--select", 3, "--since-generation", 9), "no stored best from generation 9 on"),
    ]
    for extra, words in cases:
        assert_clean_failure(run_cli("export", tiny_db, "--deme", DEME, *extra, "--out", out), words)
    assert_clean_failure(run_cli("export", tiny_db, "--deme", 18, "--select", 3, "--out", out),
                         "deme 18 has no stored best")
    assert not out.exists()


class _Direct:
    """Candidates' times and totals under seeds, each from a TrialRunner of its own config, one runner
    per config for the whole test: its world and its pre-walk of each seed are made once, as a
    worker's are (tests/test_trial.py holds a reused runner to a fresh one's results)."""

    def __init__(self) -> None:
        self._runners: dict[str, TrialRunner] = {}

    def __call__(self, b, seeds) -> tuple[tuple[float, ...], tuple[float, ...]]:
        runner = self._runners.get(b.config.digest())
        if runner is None:
            runner = self._runners[b.config.digest()] = TrialRunner(b.config)
        trials = [runner.run_trial(b.genome, runner.tests[b.evaluation.deme], s) for s in seeds]
        return tuple(t.time_survived_s for t in trials), tuple(t.total for t in trials)

    def __enter__(self) -> _Direct:
        return self

    def __exit__(self, *exc: object) -> None:
        for runner in self._runners.values():
            runner.close()


def test_candidates_are_tried_under_their_own_generations_configs(tiny_store) -> None:
    # A run's config can change mid-history (config_changes): here the tiny run's bests of demes 0
    # and 2 in runs of configs A, B, A, with B scoring time twice as high (the same genome layout).
    run = pick_run(tiny_store, None)
    a = run.config()
    b = apply_overrides(a, [f"score.time_weight_per_s={2 * a.score.time_weight_per_s}"])
    d0, d2 = candidates(tiny_store, run, 0), candidates(tiny_store, run, DEME)
    bests = [d0[0], dataclasses.replace(d0[1], config=b), dataclasses.replace(d0[2], config=b), *d2]
    assert [x.config.digest() for x in bests] == [a.digest(), b.digest(), b.digest(), a.digest(), a.digest()]
    seeds = selection_seeds(1)  # one condition shows whose config a trial ran under (more: the test above)
    with _Direct() as direct:
        want = [direct(x, seeds) for x in bests]
        assert want[1] != direct(d0[1], seeds), "config B should change the trials' totals"
    for processes in (1, 3):
        got = try_candidates(bests, seeds, processes=processes)
        assert [(o.generation, o.individual_id) for o in got] == [
            (x.evaluation.generation, x.individual.id) for x in bests]
        assert [(o.times_s, o.totals) for o in got] == want


def _snapshot_folders(where: Path) -> list[Path]:
    return sorted(where.glob("demewalk-prewalk-*"))


def test_worker_processes_leave_no_snapshot_folder_behind(tiny_store, tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    # Each spawned worker's TrialRunner keeps its pre-walk snapshots in a temporary folder; the
    # workers (fresh interpreters) take their temporary directory from TMPDIR.
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    run = pick_run(tiny_store, None)
    bests = candidates(tiny_store, run, 0)
    during: list[int] = []
    got = try_candidates(bests, selection_seeds(1), processes=2,
                         on_outcome=lambda o: during.append(len(_snapshot_folders(tmp_path))))
    assert len(got) == 3
    assert min(during) >= 1, "the workers should keep their snapshots under TMPDIR while they run"
    assert _snapshot_folders(tmp_path) == []


def test_a_second_round_ranks_the_finalists_on_both_rounds_conditions(tiny_store) -> None:
    run = pick_run(tiny_store, None)
    bests = candidates(tiny_store, run, DEME)  # generations 1 and 2
    lucky_first = [_o(1, (1.0, 1.0, 1.0), (9.0,) * 3, 1.4), _o(2, (1.0, 1.0, 0.5), (9.0,) * 3, 1.4)]
    first = choose(bests, lucky_first, 3, DEFAULT_SEED)
    assert first.chosen.evaluation.generation == 1
    # Generation 1 was lucky in the first round: on three more conditions it falls in all.
    again = [_o(1, (0.1, 0.1, 0.1), (1.0,) * 3, 1.4), _o(2, (1.4, 1.4, 1.4), (9.0,) * 3, 1.4)]
    final = choose_finalist(first, bests, [again[g - 1] for g in (1, 2)], 3)
    assert final.chosen.evaluation.generation == 2 and final.outcome.generation == 2
    assert final.outcome.times_s == (1.0, 1.0, 0.5, 1.4, 1.4, 1.4)
    assert [o.generation for o in final.finalists] == [2, 1] and final.ranked == first.ranked
    prov = final.provenance()["selection"]
    assert (prov["finalists"], prov["final_conditions"], prov["n_conditions"]) == (2, 3, 3)
    assert prov["survived_share"] == 3 / 6  # the three of the second round
    # One finalist: the second round cannot change the choice.
    assert choose_finalist(first, bests, [again[0]], 3).chosen.evaluation.generation == 1
    with pytest.raises(ValueError, match="not one candidate's"):
        joined(lucky_first[0], again[1])
    assert final_seeds(3, 4) == held_out_seeds(DEFAULT_SEED, 7)[3:]


def test_select_with_finalists_exports_the_best_of_them_on_all_conditions(tiny_db: Path, tiny_store,
                                                                          tmp_path: Path) -> None:
    out, m = tmp_path / "chosen.json", 2
    res = run_cli("export", tiny_db, "--deme", 0, "--select", N, "--finalists", 2, "--final-conditions", m,
                  "--out", out)
    assert res.code == 0, res.err
    run = pick_run(tiny_store, None)
    bests = candidates(tiny_store, run, 0)
    assert len(bests) == 3, "deme 0 of the tiny run should give three candidates"
    seeds = held_out_seeds(DEFAULT_SEED, N + m)

    with _Direct() as direct:
        def outcome(b, ss) -> Outcome:
            times, totals = direct(b, ss)
            return Outcome(b.evaluation.generation, b.individual.id, b.evaluation.score, 1.0, times, totals)

        top2 = rank([outcome(b, seeds[:N]) for b in bests])[:2]
        by_gen = {b.evaluation.generation: b for b in bests}
        best = rank([outcome(by_gen[o.generation], seeds) for o in top2])[0]
    prov = read_controller(out).provenance
    assert prov["generation"] == best.generation and prov["individual_id"] == best.individual_id
    sel = prov["selection"]
    assert (sel["n_conditions"], sel["finalists"], sel["final_conditions"], sel["candidates"]) == (N, 2, m, 3)
    assert (sel["survived_share"], sel["mean_time_s"], sel["mean_score"]) == pytest.approx(
        (best.survived_share, best.mean_time_s, best.mean_score), rel=0, abs=1e-12)
    assert f"finalists on all {N + m} conditions ({N} + {m} more):" in res.out
    marked = [ln.split()[1] for ln in res.out.splitlines() if ln.startswith(("+", "*"))]
    assert marked == [str(o.generation) for o in top2] + [str(best.generation)]


def test_bad_finalist_arguments_get_one_line(tiny_db: Path, tmp_path: Path) -> None:
    out = tmp_path / "c.json"
    for extra, words in [(("--finalists", 2), "--finalists needs --select N"),
                         (("--select", 3, "--final-conditions", 5), "--final-conditions needs --finalists K"),
                         (("--select", 3, "--finalists", 0), "--finalists: 0 is not at least 1")]:
        assert_clean_failure(run_cli("export", tiny_db, "--deme", DEME, *extra, "--out", out), words)
    assert not out.exists()
