"""Config of the evolution: GA operators, the deme ladder, population sizes, thresholds."""

from __future__ import annotations

from common.config.base import Section


class EvolutionConfig(Section):
    """GA and ladder parameters."""
