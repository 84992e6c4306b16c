"""Network topologies, forward pass, the left-right mirror and network files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from demewalk.common.config.controller import NetworkConfig
from demewalk.common.networks import (
    TOPO_BALANCE,
    TOPO_STEP_OFF,
    TOPO_WALK_LEFT,
    TOPO_WALK_RIGHT,
    NetworkFileError,
    Topology,
    deviation,
    load_network,
    make_topologies,
    save_network,
)
from demewalk.common.robot import (
    ACTUATORS,
    CONTROLLER_INPUTS,
    INPUT_MIRROR_SIGN,
    actuator_index,
    mirror_actuators,
)

NET = NetworkConfig()
TOPS = make_topologies(NET)


def _reference(topo: Topology, w: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Plain numpy forward pass written from the documented weight layout."""
    w = w.astype(np.float64)
    n_in, n_h, n_out = topo.n_inputs, topo.n_hidden, topo.n_outputs
    w1 = w[: n_h * (n_in + 1)].reshape(n_h, n_in + 1)
    w2 = w[n_h * (n_in + 1):].reshape(n_out, n_h + 1)
    xin = np.array([s * x[CONTROLLER_INPUTS.index(i)]
                    for i, s in zip(topo.inputs, topo.input_signs, strict=True)])
    h = np.tanh(w1[:, :-1] @ xin + w1[:, -1])
    o = topo.output_scale_rad * np.tanh(w2[:, :-1] @ h + w2[:, -1])
    dev = np.zeros(len(ACTUATORS))
    for j, drive in enumerate(topo.outputs):
        for a, s in drive:
            dev[actuator_index(a)] += s * o[j]
    return dev


def test_balance_reads_only_the_sagittal_pair_with_five_neurons():
    t = TOPS[TOPO_BALANCE]
    assert t.inputs == ("lean_sagittal", "vel_forward")
    assert t.n_hidden == 5
    # One output per sagittal joint kind, shared by both legs; nothing lateral is driven.
    assert t.n_outputs == 3
    for drive in t.outputs:
        legs = {a.split("_", 1)[0] for a, _ in drive}
        assert legs == {"left", "right"}
    assert not any(k in a for a in t.driven_actuators() for k in ("roll", "yaw"))


def test_step_off_has_four_inputs_and_eight_outputs_with_shared_ankle_output():
    t = TOPS[TOPO_STEP_OFF]
    assert t.n_inputs == 4 and "yaw" not in t.inputs
    assert t.n_outputs == 8
    assert not any("hip_yaw" in a for a in t.driven_actuators())
    ankle_drives = [d for d in t.outputs if any("ankle" in a for a, _ in d)]
    assert len(ankle_drives) == 2
    for d in ankle_drives:
        assert {a.split("_", 1)[1] for a, _ in d} == {"ankle_inner", "ankle_outer"}
        assert len({a.split("_", 1)[0] for a, _ in d}) == 1  # one leg per ankle output


def test_walk_right_drives_every_actuator_from_every_input():
    t = TOPS[TOPO_WALK_RIGHT]
    assert t.inputs == CONTROLLER_INPUTS
    assert t.outputs == tuple(((a, 1.0),) for a in ACTUATORS)
    assert TOPS[TOPO_WALK_LEFT].n_weights == t.n_weights


def test_walk_left_negates_the_y_odd_inputs_and_swaps_legs():
    left = TOPS[TOPO_WALK_LEFT]
    signs = dict(zip(left.inputs, left.input_signs, strict=True))
    assert signs == {"lean_sagittal": 1.0, "lean_lateral": -1.0, "vel_forward": 1.0,
                     "vel_lateral": -1.0, "yaw": -1.0}
    drive = dict(d[0] for d in left.outputs)
    assert drive["right_knee"] == 1.0 and left.outputs[actuator_index("left_knee")][0][0] == "right_knee"
    assert left.outputs[actuator_index("left_hip_roll")][0] == ("right_hip_roll", -1.0)
    assert left.outputs[actuator_index("right_hip_yaw")][0] == ("left_hip_yaw", -1.0)
    assert left.outputs[actuator_index("left_ankle_inner")][0] == ("right_ankle_inner", 1.0)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_mirror_state_gives_exactly_the_mirrored_commands(dtype):
    rng = np.random.default_rng(11)
    right, left = TOPS[TOPO_WALK_RIGHT], TOPS[TOPO_WALK_LEFT]
    for _ in range(200):
        w = rng.normal(0.0, 2.0, right.n_weights).astype(dtype)
        x = rng.normal(0.0, 0.5, len(CONTROLLER_INPUTS))
        mirrored_state = x * INPUT_MIRROR_SIGN
        a = deviation(left, w, mirrored_state)
        b = mirror_actuators(deviation(right, w, x))
        assert np.array_equal(a, b)
        # And symmetrically: walk-right on the mirrored state mirrors walk-left.
        assert np.array_equal(deviation(right, w, mirrored_state),
                              mirror_actuators(deviation(left, w, x)))


@pytest.mark.parametrize("name", [TOPO_BALANCE, TOPO_STEP_OFF, TOPO_WALK_RIGHT, TOPO_WALK_LEFT])
def test_forward_pass_matches_reference_and_is_bounded(name):
    topo = TOPS[name]
    rng = np.random.default_rng(5)
    for _ in range(50):
        w = rng.normal(0.0, 3.0, topo.n_weights)
        x = rng.normal(0.0, 1.0, len(CONTROLLER_INPUTS))
        d = deviation(topo, w, x)
        np.testing.assert_allclose(d, _reference(topo, w, x), rtol=1e-12, atol=1e-15)
        assert np.all(np.abs(d) <= NET.output_scale_rad)
        undriven = [i for i, a in enumerate(ACTUATORS) if a not in topo.driven_actuators()]
        assert np.all(d[undriven] == 0.0)
    # float32 weights give the float64 result of the same (rounded) values.
    w32 = rng.normal(0.0, 1.0, topo.n_weights).astype(np.float32)
    np.testing.assert_allclose(deviation(topo, w32, x), deviation(topo, w32.astype(np.float64), x),
                               rtol=0, atol=0)


@pytest.mark.parametrize("name", [TOPO_BALANCE, TOPO_STEP_OFF, TOPO_WALK_RIGHT, TOPO_WALK_LEFT])
def test_zero_weights_give_exactly_zero(name):
    topo = TOPS[name]
    rng = np.random.default_rng(1)
    for _ in range(20):
        x = rng.normal(0.0, 10.0, len(CONTROLLER_INPUTS))
        assert np.all(deviation(topo, np.zeros(topo.n_weights, dtype=np.float32), x) == 0.0)


def test_inputs_a_network_does_not_read_have_no_effect():
    topo = TOPS[TOPO_BALANCE]
    w = np.random.default_rng(2).normal(size=topo.n_weights)
    x = np.array([0.1, 0.0, -0.2, 0.0, 0.0])
    y = x.copy()
    y[[1, 3, 4]] = [5.0, -3.0, 1.0]  # lateral lean, lateral velocity, yaw
    assert np.array_equal(deviation(topo, w, x), deviation(topo, w, y))


def test_sizes_follow_the_config():
    tops = make_topologies(NetworkConfig(hidden_walk=9, hidden_step_off=3, output_scale_rad=0.2))
    assert tops[TOPO_WALK_RIGHT].n_weights == 9 * 6 + 12 * 10
    assert tops[TOPO_STEP_OFF].n_weights == 3 * 5 + 8 * 4
    assert tops[TOPO_BALANCE].n_weights == 5 * 3 + 3 * 6
    w = np.full(tops[TOPO_WALK_RIGHT].n_weights, 50.0)
    assert np.max(np.abs(deviation(tops[TOPO_WALK_RIGHT], w, np.ones(5)))) == pytest.approx(0.2)


def test_wrong_sizes_are_refused():
    topo = TOPS[TOPO_WALK_RIGHT]
    with pytest.raises(ValueError, match=f"needs {topo.n_weights} weights"):
        deviation(topo, np.zeros(topo.n_weights - 1), np.zeros(5))
    with pytest.raises(ValueError, match="inputs must have shape"):
        deviation(topo, np.zeros(topo.n_weights), np.zeros(4))


def test_network_file_round_trip_is_exact(tmp_path):
    topo = TOPS[TOPO_BALANCE]
    w = np.random.default_rng(9).normal(size=topo.n_weights).astype(np.float32)
    path = tmp_path / "balancer.json"
    save_network(path, topo, w)
    back = load_network(path, topo)
    assert np.array_equal(back, w.astype(np.float64))
    x = np.array([0.05, 0.0, -0.1, 0.0, 0.0])
    assert np.array_equal(deviation(topo, back, x), deviation(topo, w, x))


def test_network_file_of_another_topology_or_size_is_refused(tmp_path):
    path = tmp_path / "net.json"
    save_network(path, TOPS[TOPO_STEP_OFF], np.zeros(TOPS[TOPO_STEP_OFF].n_weights))
    with pytest.raises(NetworkFileError, match="holds a 'step_off' network, expected 'balance'"):
        load_network(path, TOPS[TOPO_BALANCE])
    bigger = make_topologies(NetworkConfig(hidden_balance=7))[TOPO_BALANCE]
    save_network(path, bigger, np.zeros(bigger.n_weights))
    with pytest.raises(NetworkFileError, match="n_hidden is 7 but the balance topology has 5"):
        load_network(path, TOPS[TOPO_BALANCE])
    doc = json.loads(path.read_text())
    doc.update(n_hidden=5, n_weights=TOPS[TOPO_BALANCE].n_weights)
    path.write_text(json.dumps(doc))
    with pytest.raises(NetworkFileError, match="weights, expected"):
        load_network(path, TOPS[TOPO_BALANCE])
    path.write_text("{not json")
    with pytest.raises(NetworkFileError, match="not valid JSON"):
        load_network(path, TOPS[TOPO_BALANCE])
    with pytest.raises(NetworkFileError, match="does not exist"):
        load_network(tmp_path / "missing.json", TOPS[TOPO_BALANCE])
