"""`demewalk verify`: stored evaluations of a real tiny run re-evaluated in real PyBullet worlds."""

from __future__ import annotations

import json
import shutil
import sqlite3
from pathlib import Path

from demewalk.master.export import pick_run
from demewalk.master.verify import verify_run
from tests import viz_fixtures as vf
from tests.viz_fixtures import assert_clean_failure, run_cli

tiny_db, tiny_store, empty_db = vf.tiny_db, vf.tiny_store, vf.empty_db


def test_every_stored_evaluation_with_a_genome_reproduces(tiny_store) -> None:
    run = pick_run(tiny_store, None)
    checks = verify_run(tiny_store, run, every=1)
    with_genome = [e for g in range(vf.TINY_GENERATIONS) for e in tiny_store.evaluations(run.id, g)
                   if tiny_store.individual(run.id, e.individual_id).genome is not None]
    assert len(checks) == len(with_genome) > 0
    assert all(c.same and c.new_score == c.stored_score for c in checks)


def test_a_tampered_trial_is_found_and_the_command_fails(tiny_db: Path, tmp_path: Path) -> None:
    db = tmp_path / "tampered.db"
    shutil.copy(tiny_db, db)
    con = sqlite3.connect(db)
    job, trials = con.execute(  # the first evaluation whose genome is kept, so verify re-runs it
        "select e.job_id, e.trials from evaluations e join genomes g on g.run_id = e.run_id and "
        "g.individual_id = e.individual_id order by e.generation, e.individual_id").fetchone()
    changed = json.loads(trials)
    changed[0]["time_survived_s"] += 0.01  # a trial that lasted one control step longer
    con.execute("update evaluations set trials = ? where job_id = ?", (json.dumps(changed), job))
    con.commit()
    con.close()
    res = run_cli("verify", db, "--every", "1")
    assert res.code == 1
    assert res.out.count("DIFFERENT") == 1 and "reproduced bit for bit" in res.out
    assert run_cli("verify", tiny_db, "--every", "1", "--limit", "2").code == 0


def test_bad_input_gets_one_clear_line(empty_db: Path, tiny_db: Path, tmp_path: Path) -> None:
    assert_clean_failure(run_cli("verify", empty_db), "no completed generation")
    assert_clean_failure(run_cli("verify", tiny_db, "--every", "0"), "--every")
    assert_clean_failure(run_cli("verify", tiny_db, "--limit", "0"), "--limit")
    assert_clean_failure(run_cli("verify", tmp_path / "none.db"), "none.db")
