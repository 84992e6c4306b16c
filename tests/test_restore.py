"""Restoring a trial's world to its condition's pre-walk snapshot: keeping the loaded bodies must give
bit for bit what a world rebuilt from nothing gives, within one process and across fresh processes.

The sequences mix demes, genomes of every size, sensor noise, falls and a diverging walk (after
which the world must be rebuilt), so that whatever a walk leaves behind in the kept bodies would
show in the next trial. Nothing asserts on timings.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from demewalk.worker.trial import TrialRunner
from tests.tick_cases import NOISY, SCALES, as_record, genome

ROOT = Path(__file__).resolve().parents[1]


def _sequence(n: int, seed: int) -> list[tuple[int, float, int, int, bool]]:
    """(trial seed, genome scale, deme, genome seed, explode) per trial; explode: a diverging walk."""
    rng = np.random.default_rng(seed)
    return [(int(rng.choice([11, 22])), float(rng.choice(SCALES)), int(rng.integers(0, 19)), int(rng.integers(0, 9)),
             i == n // 2) for i in range(n)]


def _run(runner: TrialRunner, seq: list[tuple[int, float, int, int, bool]]) -> list[dict]:
    out = []
    for seed, scale, deme, gseed, explode in seq:
        cyl = runner.world.actuators._cyl
        keep = cyl[4, 0]
        if explode:
            cyl[4, 0] = np.nan  # NaN torques from the first physics step: the walk diverges
        out.append(as_record(runner.run_trial(genome(runner.layout, scale, seed=gseed), runner.tests[deme], seed)))
        cyl[4, 0] = keep
    return out


def test_kept_bodies_restore_what_a_rebuilt_world_restores():
    seq = _sequence(28, 3)
    results, rebuilt = [], []
    for reuse in (False, True):
        with TrialRunner(NOISY) as runner:
            runner.world.reuse_bodies = reuse
            calls = []
            real = runner.world.rebuild
            runner.world.rebuild = lambda real=real, calls=calls: (calls.append(1), real())[1]
            results.append(_run(runner, seq))
            rebuilt.append(len(calls))
    assert results[0] == results[1]
    assert rebuilt[0] >= len(seq) + 2, "without reuse every restore rebuilds"
    # With reuse: one rebuild per pre-walk simulation and its first restore, and one after the divergence.
    assert rebuilt[1] <= 2 * 2 + 1 + 1
    fell = [r["fell"] for r in results[0]]
    assert any(fell) and not all(fell) and any(r["diverged"] for r in results[0])


_CHILD = """
import json, sys
sys.path.insert(0, {root!r})
from tests.test_restore import _run, _sequence
from tests.tick_cases import NOISY
from demewalk.worker.trial import TrialRunner
with TrialRunner(NOISY) as r:
    print(json.dumps(_run(r, _sequence(8, 5))))
"""


def test_kept_bodies_restore_the_same_in_two_fresh_processes():
    code = _CHILD.format(root=str(ROOT))
    children = [subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, text=True)
                for _ in range(2)]
    outs = []
    for p in children:
        stdout, _ = p.communicate(timeout=300)
        assert p.returncode == 0
        outs.append(json.loads(stdout.strip().splitlines()[-1]))
    with TrialRunner(NOISY) as runner:
        runner.world.reuse_bodies = False
        here = _run(runner, _sequence(8, 5))
    assert outs[0] == outs[1] == here
