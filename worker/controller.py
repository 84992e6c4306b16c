"""One individual as a controller: the 22 networks on their schedule, added to the suggested walk.

At walk time t (s, 0 = start of the walk) the scheduled networks, cross-faded, read the processed
sensor values and give deviations (rad) that are added to the suggested joint trajectories,
mapped into actuator coordinates: the nominal positions sent to the 12 actuators (paper 2.5).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

from common.config import RunConfig
from common.genome import GenomeLayout
from common.networks import TOPOLOGIES, deviation, load_network
from common.robot import N_ACTUATORS, joints_to_actuators
from common.schedule import BALANCE, Schedule
from common.trajectories import SuggestedWalk

Vec = npt.NDArray[np.float64]

#: The pre-evolved balance network shipped with the project (made by `demewalk balance evolve`).
BALANCER_FILE = Path(__file__).resolve().parents[1] / "common" / "data" / "balancer.json"


def load_balancer(cfg: RunConfig, path: str | Path | None = None, required: bool = False) -> Vec:
    """Weights of the pre-evolved balance network; all zero if none has been made yet.

    With required=True a missing file is an error instead.
    """
    p = Path(path) if path else BALANCER_FILE
    if not p.is_file():
        if required:
            raise FileNotFoundError(f"balance network {str(p)!r} does not exist")
        return np.zeros(TOPOLOGIES["balance"].n_weights)
    return np.asarray(load_network(p, "balance"), dtype=np.float64)


class Controller:
    """Maps (walk time, controller inputs) to the 12 actuators' nominal positions (rad)."""

    def __init__(
        self,
        cfg: RunConfig,
        genome: npt.NDArray[np.float32],
        layout: GenomeLayout,
        balancer: Vec,
        width_offset_m: float = 0.0,
    ) -> None:
        layout.check(genome)
        self.walk = SuggestedWalk(cfg.trajectory, width_offset_m=width_offset_m)
        self.schedule = Schedule(cfg.trajectory)
        self.net_cfg = cfg.network
        self.balancer = balancer
        self.chromosomes = [
            np.asarray(layout.chromosome(genome, i), dtype=np.float64) for i in range(len(layout.sizes))
        ]

    def deviations(self, t_s: float, inputs: Vec, inhibit: bool) -> Vec:
        """The blended network outputs (rad, actuator coordinates); evolved ones zero if inhibited."""
        dev = np.zeros(N_ACTUATORS)
        for chrom, topology, weight in self.schedule.blend(t_s):
            if chrom == BALANCE:
                dev += weight * deviation(TOPOLOGIES["balance"], self.balancer, inputs, self.net_cfg)
            elif not inhibit:
                dev += weight * deviation(
                    TOPOLOGIES[topology], self.chromosomes[chrom], inputs, self.net_cfg
                )
        return dev

    def command(self, t_s: float, inputs: Vec, inhibit: bool) -> Vec:
        """Nominal actuator positions (rad) at walk time t_s."""
        return joints_to_actuators(self.walk.joints(t_s)) + self.deviations(t_s, inputs, inhibit)
