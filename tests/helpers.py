"""Shared test helpers."""

from __future__ import annotations

import os
from typing import Any

import pytest


def small_ladder(n_demes: int, walk_s: float = 3.4, first_s: float = 0.4) -> dict[str, Any]:
    """Trial-config fields whose deme ladder for the default walk has exactly n_demes tests.

    The partial demes step by (walk - first) / (n - 1) and there are no balance extensions, so
    tests of the master can use a short ladder that the RunConfig check accepts.
    """
    if n_demes < 2:
        raise ValueError("a derived ladder has at least two demes")
    return {"control_step_s": (walk_s - first_s) / (n_demes - 1), "balance_extensions": 0}


def require(ok: bool, what: str, ci_provides: bool = True) -> None:
    """Skip the calling test when `ok` is false, naming `what` is missing; but fail it where the CI
    environment variable is set and `ci_provides` (CI's image is meant to have it), so that a piece
    missing in CI is a failure, never a silent skip."""
    if ok:
        return
    if ci_provides and os.environ.get("CI"):
        pytest.fail(f"{what} is missing, and CI is set: the CI image must provide it", pytrace=False)
    pytest.skip(f"{what} is missing")


def pinned_pybullet() -> bool:
    """The installed pybullet is one pyproject.toml pins (>=3.2.6,<3.3), whose client table the C API reads."""
    from importlib.metadata import version

    v = tuple(int(x) for x in version("pybullet").split(".")[:3])
    return (3, 2, 6) <= v < (3, 3)
