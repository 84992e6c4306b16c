"""Config of the pneumatic actuators (owned by the actuator model; see worker/pneumatics.py)."""

from __future__ import annotations

from common.config.base import Section


class PneumaticConfig(Section):
    """Cylinders, valves, air and the nominal-position valve controller."""
