"""Trial results pinned bit for bit to those of the code before the compiled control tick.

A long evolution run started before the compiled tick must go on with the identical history, so
every trial here (sensor noise on and off, genomes from zero to weights of size 10, short and long
deme tests) must reproduce the recorded time survived, each score term and the total exactly.
"""

import json

import pytest

from demewalk.worker.trial import TrialRunner
from tests.tick_cases import CONFIGS, PIN_FILE, as_record, genome

PINS = json.loads(PIN_FILE.read_text())


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_trials_reproduce_the_results_recorded_before_the_compiled_tick(name):
    cases = [p for p in PINS if p["config"] == name]
    assert len(cases) >= 8
    with TrialRunner(CONFIGS[name]) as runner:
        got = [as_record(runner.run_trial(genome(runner.layout, p["scale"]), runner.tests[p["deme"]], p["seed"]))
               for p in cases]
    for p, g in zip(cases, got, strict=True):
        assert g == p["result"], f"deme {p['deme']}, scale {p['scale']}, seed {p['seed']}"
    assert any(float.fromhex(p["result"]["time_survived_s"]) > 2.0 for p in cases), "some trials walk for a while"
