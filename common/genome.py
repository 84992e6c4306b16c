"""The genome (paper 2.8): one chromosome per evolved network, stored as one flat float32 array.

Chromosome i holds the weights of the network that the schedule runs as chromosome i, laid out
as common.networks documents; chromosomes follow each other in index order. On the wire a genome
is its raw little-endian float32 bytes.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Final

import numpy as np
import numpy.typing as npt

from demewalk.common.errors import CliError
from demewalk.common.networks import TOPOLOGY_NAMES, Topology, blend, make_topologies, topology_tables
from demewalk.common.robot import CONTROLLER_INPUTS, N_ACTUATORS
from demewalk.common.schedule import BALANCE, BlendPart, Schedule

if TYPE_CHECKING:
    from demewalk.common.config.controller import NetworkConfig, TrajectoryConfig

Genome = npt.NDArray[np.float32]
GENOME_DTYPE: Final = np.dtype(np.float32)
_WIRE_DTYPE: Final = np.dtype("<f4")


class GenomeError(CliError, ValueError):
    """A genome of the wrong shape, dtype or byte length for its layout."""


@dataclass(frozen=True, eq=False)
class GenomeLayout:
    """Where each chromosome's weights sit in the flat genome, and which topology each one has."""

    topologies: Mapping[str, Topology]
    chromosome_topology: tuple[str, ...]
    sizes: tuple[int, ...]
    offsets: tuple[int, ...]
    n_weights: int

    @classmethod
    def from_schedule(cls, schedule: Schedule, topologies: Mapping[str, Topology]) -> GenomeLayout:
        """The layout of the chromosomes a schedule uses, sized by the topologies."""
        names = tuple(schedule.chromosome_topology(c) for c in range(schedule.n_chromosomes))
        for s in schedule.slices:
            # A chromosome reused with another connection (walk_left / walk_right) keeps its size.
            if topologies[s.topology].n_weights != topologies[names[s.chromosome]].n_weights:
                raise GenomeError(f"chromosome {s.chromosome} is run as {names[s.chromosome]} and "
                                  f"{s.topology}, which need different numbers of weights")
        sizes = tuple(topologies[n].n_weights for n in names)
        offsets = tuple(int(v) for v in np.concatenate([[0], np.cumsum(sizes)[:-1]]))
        return cls(dict(topologies), names, sizes, offsets, int(sum(sizes)))

    @classmethod
    def from_config(cls, traj_cfg: TrajectoryConfig, net_cfg: NetworkConfig) -> GenomeLayout:
        """The layout of the configured walk's schedule and network sizes."""
        return cls.from_schedule(Schedule(traj_cfg), make_topologies(net_cfg))

    @property
    def n_chromosomes(self) -> int:
        return len(self.sizes)

    def zeros(self) -> Genome:
        """An all-zero genome: every network outputs exactly zero deviation."""
        return np.zeros(self.n_weights, dtype=GENOME_DTYPE)

    def check(self, genome: object) -> Genome:
        """Return genome if it is a 1-D float32 array of n_weights, else raise GenomeError."""
        if not isinstance(genome, np.ndarray):
            raise GenomeError(f"genome must be a numpy array, got {type(genome).__name__}")
        if genome.dtype != GENOME_DTYPE or genome.shape != (self.n_weights,):
            raise GenomeError(f"genome must be float32 of shape ({self.n_weights},), "
                              f"got {genome.dtype} of shape {genome.shape}")
        return genome

    def chromosome(self, genome: Genome, i: int) -> Genome:
        """A view of chromosome i's weights inside genome."""
        if not 0 <= i < self.n_chromosomes:
            raise IndexError(f"chromosome {i} out of range 0..{self.n_chromosomes - 1}")
        off = self.offsets[i]
        return genome[off: off + self.sizes[i]]

    @cached_property
    def tables(self) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
        """networks.topology_tables() of every topology, in TOPOLOGY_NAMES order (a name this
        layout lacks keeps a row of zeros)."""
        return topology_tables([self.topologies.get(n) for n in TOPOLOGY_NAMES])

    @cached_property
    def offset_array(self) -> npt.NDArray[np.int64]:
        """The chromosomes' offsets and, last, the genome's length (int64), for compiled code."""
        return np.array([*self.offsets, self.n_weights], dtype=np.int64)

    def chromosome_of_weight(self) -> npt.NDArray[np.int64]:
        """(n_weights,) the chromosome index of every weight."""
        return np.repeat(np.arange(self.n_chromosomes), self.sizes)

    def to_bytes(self, genome: Genome) -> bytes:
        """The genome as raw little-endian float32 bytes (4 per weight)."""
        return self.check(genome).astype(_WIRE_DTYPE, copy=False).tobytes()

    def from_bytes(self, data: bytes) -> Genome:
        """A genome (writable float32 copy) from raw little-endian float32 bytes, bit-exact."""
        expected = self.n_weights * _WIRE_DTYPE.itemsize
        if len(data) != expected:
            raise GenomeError(f"genome bytes have length {len(data)}, expected {expected} "
                              f"({self.n_weights} float32 weights)")
        return np.frombuffer(data, dtype=_WIRE_DTYPE).astype(GENOME_DTYPE)


def blended_deviation(
    layout: GenomeLayout,
    genome: Genome,
    balance_weights: npt.NDArray[np.floating],
    parts: Iterable[BlendPart],
    inputs: npt.NDArray[np.float64],
) -> npt.NDArray[np.float64]:
    """(12,) actuator deviation (rad): the weighted sum of the networks of a Schedule.blend."""
    if inputs.shape != (len(CONTROLLER_INPUTS),):
        raise ValueError(f"network inputs must have shape ({len(CONTROLLER_INPUTS)},), got {inputs.shape}")
    chroms, topos, weights = [], [], []
    for chrom, topo, weight in parts:
        # The kernel reads the weights through offsets: each network's must be there, of its size.
        w = balance_weights if chrom == BALANCE else layout.chromosome(genome, chrom)
        if w.shape != (layout.topologies[topo].n_weights,):
            raise ValueError(f"{topo} network needs {layout.topologies[topo].n_weights} weights, "
                             f"got an array of shape {w.shape}")
        chroms.append(chrom)
        topos.append(TOPOLOGY_NAMES.index(topo))
        weights.append(weight)
    topo_i, topo_f = layout.tables
    total = np.zeros(N_ACTUATORS)
    blend(genome, layout.offset_array, np.asarray(balance_weights, dtype=np.float64), topo_i, topo_f,
          np.array(chroms, dtype=np.int64), np.array(topos, dtype=np.int64), np.array(weights, dtype=np.float64),
          np.asarray(inputs, dtype=np.float64), total)
    return total
