"""The four network topologies (paper 2.5) as data, their forward pass and blend, and network files.

The forward pass (_forward) and the blend of scheduled networks (blend) are compiled kernels, the
only ones: the Python controller and the compiled walk (worker/native_loop.py) both call them.

A network maps some of the controller inputs (common.robot.CONTROLLER_INPUTS) through one hidden
tanh layer to a few outputs; each output drives one or more actuators with a sign, and is bounded
as output_scale_rad * tanh(.). The result is a (12,) deviation in actuator coordinates (rad) that
is added to the suggested trajectory. All weights zero gives exactly zero deviation.

Weights of one network, a flat vector (float32 or float64):
    W1: n_hidden rows of (n_inputs weights, then the bias), row-major,
    W2: n_outputs rows of (n_hidden weights, then the bias), row-major.

Reading the paper's axes. Section 2.5 says walk-left negates "Lean Y", "Velocity Y" and "Yaw" of
walk-right and swaps the legs' outputs, and that balance only reads "Lean Y" and "Velocity Y"
"because the robot is intrinsically stable from side to side". Under the left-right reflection
(y -> -y, the sagittal plane as mirror) the quantities that change sign are exactly those that
are odd in y: torso roll (lateral lean), lateral velocity and yaw; pitch and forward velocity are
unchanged. So for the mirror to be physically right, walk-left must negate lean_lateral,
vel_lateral and yaw (common.robot.INPUT_MIRROR_SIGN); negating pitch or forward speed instead
would tell the left-stepping network that a forward fall is a backward one. The balance remark
only makes sense for the sagittal pair: a network that is told nothing about the sagittal plane
cannot keep a robot upright that is stable side to side. The paper thus uses "Y" for two
different things ("lean about y" in the balance remark, "along y" in the mirror remark); we read
balance as lean_sagittal and vel_forward, and the mirror as the y-odd inputs.

The outputs of walk-left are those of walk-right moved to the other leg; in actuator
coordinates hip yaw and hip roll also change sign (common.robot.mirror_actuators), while the
ankle's inner and outer cylinders map onto the other ankle's inner and outer ones unchanged.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numba
import numpy as np
import numpy.typing as npt

from demewalk.common.robot import (
    ACTUATOR_MIRROR_PERM,
    ACTUATOR_MIRROR_SIGN,
    ACTUATORS,
    CONTROLLER_INPUTS,
    INPUT_MIRROR_SIGN,
    LEGS,
    N_ACTUATORS,
    actuator_index,
)

if TYPE_CHECKING:
    from demewalk.common.config.controller import NetworkConfig

FloatArray = npt.NDArray[np.float64]

TOPO_BALANCE: Final = "balance"
TOPO_STEP_OFF: Final = "step_off"
TOPO_WALK_RIGHT: Final = "walk_right"
TOPO_WALK_LEFT: Final = "walk_left"
TOPOLOGY_NAMES: Final = (TOPO_BALANCE, TOPO_STEP_OFF, TOPO_WALK_RIGHT, TOPO_WALK_LEFT)

NETWORK_FILE_FORMAT: Final = "demewalk.network"
NETWORK_FILE_VERSION: Final = 1

#: One output's drive: the actuators it moves, each with a sign.
Drive = tuple[tuple[str, float], ...]


class NetworkFileError(ValueError):
    """A network file that is unreadable or does not match the expected topology."""


@dataclass(frozen=True)
class Topology:
    """A network's wiring: which inputs feed it (with signs), hidden size, what each output drives."""

    name: str
    inputs: tuple[str, ...]
    input_signs: tuple[float, ...]
    n_hidden: int
    outputs: tuple[Drive, ...]
    output_scale_rad: float
    # Flat index arrays for the compiled forward pass, derived from the fields above.
    _in_idx: npt.NDArray[np.int64] = field(init=False, repr=False, compare=False)
    _in_sign: FloatArray = field(init=False, repr=False, compare=False)
    _conn_out: npt.NDArray[np.int64] = field(init=False, repr=False, compare=False)
    _conn_act: npt.NDArray[np.int64] = field(init=False, repr=False, compare=False)
    _conn_sign: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        unknown = [i for i in self.inputs if i not in CONTROLLER_INPUTS]
        if unknown:
            raise ValueError(f"topology {self.name!r}: unknown inputs {unknown}")
        if len(self.input_signs) != len(self.inputs):
            raise ValueError(f"topology {self.name!r}: {len(self.input_signs)} signs for "
                             f"{len(self.inputs)} inputs")
        if self.n_hidden < 1 or not self.outputs:
            raise ValueError(f"topology {self.name!r}: needs hidden neurons and outputs")
        driven = [a for drive in self.outputs for a, _ in drive]
        if len(set(driven)) != len(driven):
            raise ValueError(f"topology {self.name!r}: an actuator is driven by two outputs")
        conn = [(j, actuator_index(a), s) for j, drive in enumerate(self.outputs) for a, s in drive]

        def frozen(values: list[Any], dtype: type) -> npt.NDArray[Any]:
            arr = np.array(values, dtype=dtype)
            arr.setflags(write=False)
            return arr

        object.__setattr__(self, "_in_idx",
                           frozen([CONTROLLER_INPUTS.index(i) for i in self.inputs], np.int64))
        object.__setattr__(self, "_in_sign", frozen(list(self.input_signs), np.float64))
        object.__setattr__(self, "_conn_out", frozen([c[0] for c in conn], np.int64))
        object.__setattr__(self, "_conn_act", frozen([c[1] for c in conn], np.int64))
        object.__setattr__(self, "_conn_sign", frozen([c[2] for c in conn], np.float64))

    @property
    def n_inputs(self) -> int:
        return len(self.inputs)

    @property
    def n_outputs(self) -> int:
        return len(self.outputs)

    @property
    def n_weights(self) -> int:
        """Weights and biases of both layers."""
        return self.n_hidden * (self.n_inputs + 1) + self.n_outputs * (self.n_hidden + 1)

    def driven_actuators(self) -> tuple[str, ...]:
        """Actuators this topology moves, in ACTUATORS order."""
        driven = {a for drive in self.outputs for a, _ in drive}
        return tuple(a for a in ACTUATORS if a in driven)


def mirrored(topology: Topology, name: str) -> Topology:
    """The left-right mirror of a topology: y-odd inputs negated, outputs moved to the other leg."""
    in_signs = tuple(
        s * float(INPUT_MIRROR_SIGN[CONTROLLER_INPUTS.index(i)])
        for i, s in zip(topology.inputs, topology.input_signs, strict=True)
    )
    outputs = tuple(
        tuple(
            (ACTUATORS[ACTUATOR_MIRROR_PERM[actuator_index(a)]],
             s * float(ACTUATOR_MIRROR_SIGN[actuator_index(a)]))
            for a, s in drive
        )
        for drive in topology.outputs
    )
    return Topology(name, topology.inputs, in_signs, topology.n_hidden, outputs,
                    topology.output_scale_rad)


def make_topologies(net_cfg: NetworkConfig) -> dict[str, Topology]:
    """The four topologies of paper 2.5, sized by the config, by name."""
    scale = net_cfg.output_scale_rad
    both = LEGS
    # Balance: sagittal only; one output per sagittal joint kind, shared by both legs (standing
    # is symmetric), and the ankle output moves inner and outer together, i.e. ankle pitch.
    balance = Topology(
        TOPO_BALANCE,
        inputs=("lean_sagittal", "vel_forward"),
        input_signs=(1.0, 1.0),
        n_hidden=net_cfg.hidden_balance,
        outputs=(
            tuple((f"{leg}_hip_pitch", 1.0) for leg in both),
            tuple((f"{leg}_knee", 1.0) for leg in both),
            tuple((f"{leg}_ankle_{c}", 1.0) for leg in both for c in ("inner", "outer")),
        ),
        output_scale_rad=scale,
    )
    # Step-off: all inputs but yaw; per leg hip roll, hip pitch, knee and one ankle output that
    # drives both cylinders (ankle pitch); hip yaw is not driven.
    step_off = Topology(
        TOPO_STEP_OFF,
        inputs=("lean_sagittal", "lean_lateral", "vel_forward", "vel_lateral"),
        input_signs=(1.0, 1.0, 1.0, 1.0),
        n_hidden=net_cfg.hidden_step_off,
        outputs=tuple(
            drive
            for leg in both
            for drive in (
                ((f"{leg}_hip_roll", 1.0),),
                ((f"{leg}_hip_pitch", 1.0),),
                ((f"{leg}_knee", 1.0),),
                ((f"{leg}_ankle_inner", 1.0), (f"{leg}_ankle_outer", 1.0)),
            )
        ),
        output_scale_rad=scale,
    )
    # Walk-right (the right leg swings): every input, one output per actuator.
    walk_right = Topology(
        TOPO_WALK_RIGHT,
        inputs=CONTROLLER_INPUTS,
        input_signs=(1.0,) * len(CONTROLLER_INPUTS),
        n_hidden=net_cfg.hidden_walk,
        outputs=tuple(((a, 1.0),) for a in ACTUATORS),
        output_scale_rad=scale,
    )
    walk_left = mirrored(walk_right, TOPO_WALK_LEFT)
    return {t.name: t for t in (balance, step_off, walk_right, walk_left)}


# The compiled forward pass writes a fixed (12,) vector.
assert N_ACTUATORS == 12


@numba.njit(cache=True, nogil=True)
def _forward(
    w: npt.NDArray[Any],
    x: FloatArray,
    in_idx: npt.NDArray[np.int64],
    in_sign: FloatArray,
    n_hidden: int,
    n_out: int,
    conn_out: npt.NDArray[np.int64],
    conn_act: npt.NDArray[np.int64],
    conn_sign: FloatArray,
    scale: float,
) -> FloatArray:
    """Hidden tanh layer, bounded outputs, scattered onto the 12 actuators (all in float64)."""
    n_in = in_idx.shape[0]
    row1 = n_in + 1
    hidden = np.empty(n_hidden)
    for j in range(n_hidden):
        base = j * row1
        s = np.float64(w[base + n_in])
        for i in range(n_in):
            s += np.float64(w[base + i]) * (in_sign[i] * x[in_idx[i]])
        hidden[j] = np.tanh(s)
    off = n_hidden * row1
    row2 = n_hidden + 1
    out = np.empty(n_out)
    for k in range(n_out):
        base = off + k * row2
        s = np.float64(w[base + n_hidden])
        for j in range(n_hidden):
            s += np.float64(w[base + j]) * hidden[j]
        out[k] = scale * np.tanh(s)
    dev = np.zeros(12)
    for c in range(conn_out.shape[0]):
        dev[conn_act[c]] += conn_sign[c] * out[conn_out[c]]
    return dev


#: The topologies as padded arrays for compiled code, one row per topology (topology_tables()):
#: int64 the numbers of inputs, hidden neurons, outputs and output connections, the input indices
#: (up to 5), each connection's output and actuator (up to 12 each); float64 the output scale (rad),
#: the input signs, the connections' signs. What _forward reads of a Topology.
TT_NIN, TT_NHID, TT_NOUT, TT_NCONN, TT_IN, TT_CONN_OUT, TT_CONN_ACT, N_TT = 0, 1, 2, 3, 4, 9, 21, 33
TF_SCALE, TF_IN_SIGN, TF_CONN_SIGN, N_TF = 0, 1, 6, 18


def topology_tables(topologies: Sequence[Topology | None]) -> tuple[npt.NDArray[np.int64], FloatArray]:
    """The (int64, float64) tables (TT_*, TF_* columns) of these topologies, in this order (None: a
    row of zeros)."""
    ints, floats = np.zeros((len(topologies), N_TT), dtype=np.int64), np.zeros((len(topologies), N_TF))
    for ti, tf, topo in zip(ints, floats, topologies, strict=True):
        if topo is None:
            continue
        n_in, n_conn = topo._in_idx.shape[0], topo._conn_out.shape[0]
        ti[TT_NIN], ti[TT_NHID], ti[TT_NOUT], ti[TT_NCONN] = n_in, topo.n_hidden, topo.n_outputs, n_conn
        ti[TT_IN:TT_IN + n_in], tf[TF_IN_SIGN:TF_IN_SIGN + n_in] = topo._in_idx, topo._in_sign
        ti[TT_CONN_OUT:TT_CONN_OUT + n_conn], ti[TT_CONN_ACT:TT_CONN_ACT + n_conn] = topo._conn_out, topo._conn_act
        tf[TF_CONN_SIGN:TF_CONN_SIGN + n_conn], tf[TF_SCALE] = topo._conn_sign, topo.output_scale_rad
    return ints, floats


@numba.njit(cache=True, nogil=True)
def blend(
    genome: npt.NDArray[Any],
    offsets: npt.NDArray[np.int64],
    balancer: FloatArray,
    topo_i: npt.NDArray[np.int64],
    topo_f: FloatArray,
    chromosomes: npt.NDArray[np.int64],
    topology_ids: npt.NDArray[np.int64],
    weights: FloatArray,
    inputs: FloatArray,
    total: FloatArray,
) -> None:
    """total (12,) = the weighted sum of the parts' deviations (rad) on the inputs: part p runs
    chromosome chromosomes[p] (weights genome[offsets[c]:offsets[c + 1]]; -1 is the balancer's) as
    the topology of row topology_ids[p] of the tables (topology_tables), with weight weights[p]."""
    total[:] = 0.0
    for p in range(chromosomes.shape[0]):
        chrom, ti, tf = chromosomes[p], topo_i[topology_ids[p]], topo_f[topology_ids[p]]
        n_in, n_conn = ti[TT_NIN], ti[TT_NCONN]
        in_idx, in_sign = ti[TT_IN:TT_IN + n_in], tf[TF_IN_SIGN:TF_IN_SIGN + n_in]
        conn_out, conn_act = ti[TT_CONN_OUT:TT_CONN_OUT + n_conn], ti[TT_CONN_ACT:TT_CONN_ACT + n_conn]
        conn_sign = tf[TF_CONN_SIGN:TF_CONN_SIGN + n_conn]
        if chrom < 0:
            dev = _forward(balancer, inputs, in_idx, in_sign, ti[TT_NHID], ti[TT_NOUT], conn_out, conn_act,
                           conn_sign, tf[TF_SCALE])
        else:
            dev = _forward(genome[offsets[chrom]:offsets[chrom + 1]], inputs, in_idx, in_sign, ti[TT_NHID],
                           ti[TT_NOUT], conn_out, conn_act, conn_sign, tf[TF_SCALE])
        for j in range(12):
            total[j] += weights[p] * dev[j]


def deviation(topology: Topology, weights: npt.NDArray[Any], inputs: npt.NDArray[Any]) -> FloatArray:
    """(12,) actuator-coordinate deviation (rad) of one network for inputs in CONTROLLER_INPUTS order."""
    if weights.ndim != 1 or weights.shape[0] != topology.n_weights:
        raise ValueError(f"{topology.name} network needs {topology.n_weights} weights, "
                         f"got an array of shape {weights.shape}")
    if inputs.shape != (len(CONTROLLER_INPUTS),):
        raise ValueError(f"network inputs must have shape ({len(CONTROLLER_INPUTS)},), "
                         f"got {inputs.shape}")
    if inputs.dtype != np.float64:
        inputs = inputs.astype(np.float64)
    return _forward(weights, inputs, topology._in_idx, topology._in_sign, topology.n_hidden,
                    topology.n_outputs, topology._conn_out, topology._conn_act,
                    topology._conn_sign, topology.output_scale_rad)


def save_network(path: str | Path, topology: Topology, weights: npt.ArrayLike) -> None:
    """Write one network of the given topology to a JSON file (weights exactly, as float64)."""
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (topology.n_weights,):
        raise ValueError(f"{topology.name} network needs {topology.n_weights} weights, "
                         f"got shape {w.shape}")
    doc = {
        "format": NETWORK_FILE_FORMAT,
        "version": NETWORK_FILE_VERSION,
        "topology": topology.name,
        "inputs": list(topology.inputs),
        "n_hidden": topology.n_hidden,
        "n_outputs": topology.n_outputs,
        "n_weights": topology.n_weights,
        "weights": [float(v) for v in w],
    }
    Path(path).write_text(json.dumps(doc, indent=1) + "\n")


def load_network(path: str | Path, topology: Topology) -> FloatArray:
    """Read one network's weights (float64, read-only) from a file written by save_network.

    The file must hold a network of this topology with these sizes; anything else is an error
    that says what the file holds and what was expected.
    """
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except FileNotFoundError:
        raise NetworkFileError(f"network file {str(p)!r} does not exist") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise NetworkFileError(f"network file {str(p)!r} is not valid JSON: {err}") from None
    if not isinstance(doc, dict) or doc.get("format") != NETWORK_FILE_FORMAT:
        raise NetworkFileError(f"{str(p)!r} is not a {NETWORK_FILE_FORMAT} file")
    if doc.get("version") != NETWORK_FILE_VERSION:
        raise NetworkFileError(f"{str(p)!r}: version {doc.get('version')!r}, "
                               f"expected {NETWORK_FILE_VERSION}")
    if doc.get("topology") != topology.name:
        raise NetworkFileError(f"{str(p)!r} holds a {doc.get('topology')!r} network, "
                               f"expected {topology.name!r}")
    expected = {"inputs": list(topology.inputs), "n_hidden": topology.n_hidden,
                "n_outputs": topology.n_outputs, "n_weights": topology.n_weights}
    for key, want in expected.items():
        if doc.get(key) != want:
            raise NetworkFileError(f"{str(p)!r}: {key} is {doc.get(key)!r} but the "
                                   f"{topology.name} topology has {want!r}")
    raw = doc.get("weights")
    if not isinstance(raw, list) or len(raw) != topology.n_weights:
        got = len(raw) if isinstance(raw, list) else type(raw).__name__
        raise NetworkFileError(f"{str(p)!r}: {got} weights, expected {topology.n_weights}")
    try:
        w = np.array(raw, dtype=np.float64)
    except (TypeError, ValueError):
        raise NetworkFileError(f"{str(p)!r}: weights are not all numbers") from None
    if not np.all(np.isfinite(w)):
        raise NetworkFileError(f"{str(p)!r}: weights are not all finite")
    w.setflags(write=False)
    return w
