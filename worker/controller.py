"""One individual as a controller: the 22 networks on their schedule, added to the suggested walk.

At walk time t (s, 0 = start of the walk) the scheduled networks, cross-faded, read the processed
sensor values and give deviations (rad) that are added to the suggested joint trajectories,
mapped into actuator coordinates: the nominal positions sent to the 12 actuators (paper 2.5).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

from demewalk.common.config import RunConfig
from demewalk.common.genome import GenomeLayout, blended_deviation
from demewalk.common.networks import TOPO_BALANCE, Topology, deviation, load_network, make_topologies
from demewalk.common.schedule import BALANCE, Schedule
from demewalk.common.trajectories import SuggestedWalk

Vec = npt.NDArray[np.float64]

def load_balancer(cfg: RunConfig, path: str | Path | None = None) -> Vec:
    """Weights of the pre-evolved balance network: the config's, or those of a network file.

    With a path, the file must exist and hold a balance network of the config's size.
    """
    topo = make_topologies(cfg.network)[TOPO_BALANCE]
    if path is None:
        return np.asarray(cfg.network.balancer_weights, dtype=np.float64)
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"balance network {str(p)!r} does not exist")
    return np.asarray(load_network(p, topo), dtype=np.float64)


def balance_deviation(topology: Topology, weights: Vec, inputs: Vec) -> Vec:
    """The balance network's deviation (rad, actuator coordinates) for the controller inputs."""
    return deviation(topology, weights, inputs)


class Controller:
    """Maps (walk time, controller inputs) to the 12 actuators' nominal positions (rad)."""

    def __init__(
        self,
        cfg: RunConfig,
        genome: npt.NDArray[np.float32],
        layout: GenomeLayout,
        balancer: Vec,
        width_offset_m: float = 0.0,
        *,
        walk: SuggestedWalk | None = None,
        schedule: Schedule | None = None,
    ) -> None:
        self.genome = layout.check(genome)
        self.layout = layout
        # Building a walk costs milliseconds (it tabulates the trajectories), so callers that run
        # many trials of one condition pass theirs in.
        self.walk = walk if walk is not None else SuggestedWalk(cfg.trajectory, width_offset_m=width_offset_m)
        self.schedule = schedule if schedule is not None else Schedule(cfg.trajectory)
        self.balancer = balancer

    def deviations(self, t_s: float, inputs: Vec, inhibit: bool) -> Vec:
        """The blended network outputs (rad, actuator coordinates); evolved ones left out if inhibited.

        Inhibiting drops the evolved networks' shares rather than renormalising, so during an
        inhibited tail only the suggested trajectories act (and the balancer, where it is scheduled).
        """
        parts = self.schedule.blend(t_s)
        if inhibit:
            parts = tuple(p for p in parts if p.chromosome == BALANCE)
        return blended_deviation(self.layout, self.genome, self.balancer, parts, inputs)

    def command(self, t_s: float, inputs: Vec, inhibit: bool) -> Vec:
        """Nominal actuator positions (rad) at walk time t_s."""
        return self.walk.actuators(t_s) + self.deviations(t_s, inputs, inhibit)
