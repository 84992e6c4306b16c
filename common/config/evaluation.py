"""Config of the evaluation: trial protocol and score weights."""

from __future__ import annotations

from common.config.base import Section


class TrialConfig(Section):
    """The trial protocol: lowering, balancing, push, foot spacing."""


class ScoreConfig(Section):
    """Score term weights and error forms."""
