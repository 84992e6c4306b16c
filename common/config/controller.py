"""Config of the controller: suggested trajectories and networks."""

from __future__ import annotations

from common.config.base import Section


class TrajectoryConfig(Section):
    """The suggested walk: steps, timing, centre-of-mass path."""


class NetworkConfig(Section):
    """Network topologies and output scaling."""
