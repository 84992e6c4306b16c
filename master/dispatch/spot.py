"""Spot checks: which jobs are evaluated twice, and how two results of one job are compared.

A cluster's determinism holds only if every worker computes the same numbers; a worker on another
CPU, with a broken build, or one that lies, computes others. The job book (book.py) gives a
fraction of the jobs to a second worker and compares the two results with `first_difference`.
Both are pure functions, so the choice of jobs depends on the run and the job alone: not on the
workers, their number or the order in which results arrive.
"""

from __future__ import annotations

import hashlib
import math
import struct
from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel

from demewalk.common.messages import EvalResult

#: What a mismatch does: "warn" logs it and keeps the first result; "stop" stops the run.
MismatchPolicy = Literal["warn", "stop"]
POLICIES: tuple[MismatchPolicy, ...] = ("warn", "stop")

#: The share of jobs `demewalk master` and `demewalk run` spot-check unless told otherwise: small
#: enough to cost little (about 2 % more evaluations with two or more workers, none with one),
#: large enough that a worker computing other numbers shows up within a generation or two.
DEFAULT_SPOT_FRACTION = 0.02

#: Fields of EvalResult that say who evaluated a job and how long it took, not what came out.
CIRCUMSTANCE = frozenset({"worker", "wall_time_s"})


def check_fraction(fraction: float) -> float:
    """`fraction` as a float; ValueError unless it is a number in [0, 1]."""
    if not (isinstance(fraction, int | float) and math.isfinite(fraction) and 0.0 <= fraction <= 1.0):
        raise ValueError(f"spot-check fraction {fraction!r} is not a number in [0, 1]")
    return float(fraction)


def selected(run_id: str, job_id: str, fraction: float) -> bool:
    """Whether job `job_id` of run `run_id` is spot-checked at `fraction` (0: none, 1: all).

    The first 8 bytes of sha256("run_id:job_id"), read as a big-endian unsigned integer and divided
    by 2**64, give a number in [0, 1) that is uniform over job ids; the job is checked when it is
    below the fraction.
    """
    if fraction <= 0.0:
        return False
    digest = hashlib.sha256(f"{run_id}:{job_id}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2**64 < fraction


@dataclass(frozen=True, slots=True)
class Difference:
    """Where two results first differ: a field's path (e.g. "trials[1].total") and its two values."""

    path: str
    first: object
    second: object

    def __str__(self) -> str:
        return f"{self.path} ({self.first!r} vs {self.second!r})"


def first_difference(a: EvalResult, b: EvalResult) -> Difference | None:
    """The first field in which two results of a job differ bit for bit, None if they are identical.

    Every field counts (the score, and each trial's seed, condition, times, flags, terms and total)
    except CIRCUMSTANCE. Floats are compared by their IEEE-754 bits, so -0.0 differs from 0.0 and a
    NaN equals only the same NaN; a dict's keys are compared as a set, then its values key by key.
    """
    return _diff(a, b, "", CIRCUMSTANCE)


def _diff(a: object, b: object, path: str, skip: frozenset[str] = frozenset()) -> Difference | None:
    if type(a) is not type(b):
        return Difference(path or "type", type(a).__name__, type(b).__name__)
    if isinstance(a, BaseModel):
        assert isinstance(b, BaseModel)
        for name in type(a).model_fields:
            if name not in skip:
                d = _diff(getattr(a, name), getattr(b, name), f"{path}.{name}" if path else name)
                if d is not None:
                    return d
        return None
    if isinstance(a, tuple | list):
        assert isinstance(b, tuple | list)
        if len(a) != len(b):
            return Difference(f"len({path})", len(a), len(b))
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            if (d := _diff(x, y, f"{path}[{i}]")) is not None:
                return d
        return None
    if isinstance(a, dict):
        assert isinstance(b, dict)
        if set(a) != set(b):
            return Difference(f"{path} keys", sorted(a), sorted(b))
        for k in sorted(a):
            if (d := _diff(a[k], b[k], f"{path}[{k!r}]")) is not None:
                return d
        return None
    if isinstance(a, float) and isinstance(b, float):
        # by bits: == would call -0.0 and 0.0 equal, and a NaN unequal to itself
        return None if struct.pack("<d", a) == struct.pack("<d", b) else Difference(path, a, b)
    return None if a == b else Difference(path, a, b)
