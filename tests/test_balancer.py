"""The shipped pre-evolved balance network keeps the pushed robot standing; the fixed pose does not."""

import json

import numpy as np
import pytest

from demewalk.common.config import ConfigError, RunConfig, apply_overrides
from demewalk.common.config.controller import BALANCER_FILE
from demewalk.common.networks import TOPO_STEP_OFF, NetworkFileError, load_network, make_topologies
from demewalk.worker.balancer import check_balancer
from demewalk.worker.controller import load_balancer

CFG = RunConfig()
#: The pushes the balancer was evolved and checked under (its .meta.json), up to 15 N s: the
#: fixed pose falls in about half of them.
STRONG = apply_overrides(CFG, ["trial.push_impulse_max_n_s=15.0"])


def test_shipped_balancer_file_is_a_balance_network_with_its_provenance():
    assert BALANCER_FILE.is_file(), "run `demewalk balance evolve` to make it"
    w = load_balancer(CFG)
    assert w.shape == (make_topologies(CFG.network)["balance"].n_weights,)
    assert np.abs(w).max() > 0
    np.testing.assert_array_equal(w, load_network(BALANCER_FILE, make_topologies(CFG.network)["balance"]))
    meta = json.loads(BALANCER_FILE.with_suffix(".meta.json").read_text())
    assert {"seed", "config", "check", "command"} <= set(meta)


def test_the_balancer_is_part_of_the_config_digest():
    other = apply_overrides(CFG, [f"network.balancer_weights={json.dumps([0.0] * 33)}"])
    assert other.digest() != CFG.digest()
    with pytest.raises(ConfigError, match="balancer_weights"):
        apply_overrides(CFG, ["network.balancer_weights=[0.1, 0.2]"])


def test_a_network_file_of_the_wrong_topology_is_refused():
    with pytest.raises(NetworkFileError):
        load_network(BALANCER_FILE, make_topologies(CFG.network)[TOPO_STEP_OFF])


def test_balancer_survives_pushes_that_topple_the_fixed_pose():
    # In two spawned processes (worker/simulate.py's pool). 6 s, not 10: every fall of these seeds,
    # with the balancer or the fixed pose, comes before 5.4 s, so the survival figures are those of
    # 10 s trials (a shorter trial is the start of a longer one) for 60 % of the simulation.
    report = check_balancer(STRONG, load_balancer(STRONG), trials=20, duration_s=6.0, seed=2024,
                            processes=2)
    assert report["trials"] == 20
    assert report["survival"] >= 0.9
    assert report["survival_fixed_pose"] <= report["survival"] - 0.3
