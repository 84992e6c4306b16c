"""The ladder of demes (paper 2.7-2.8): positions, the migration walk, thresholds and capacity.

Pure functions over explicit values; no I/O. Choices where the paper is open:

- Position: every individual has a real position; its deme is floor(position). The ladder covers
  [0, n_demes); a step that leaves it is reflected back (or clipped, by config).
- Step: Gaussian with standard deviation `migration_step_sd` (default sqrt(0.3): the paper's
  "variance 0.3" read as a variance). Crossing an integer is a migration.
- Thresholds: explicit per deme, or the rule fraction * time weight * test length for demes >= 1
  and none for deme 0 (nobody invades the founding deme).
- Capacity: max_alive is allotted deme_size at a time to the reproducing demes, highest first;
  a deme left without an allotment has no offspring and empties.
- Single-deme mode (the paper's control): the ladder shrinks to the last deme alone, which runs the
  whole task with all max_alive individuals, without threshold or migration.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from demewalk.common.config import EvolutionConfig

#: The threshold of a deme that has none: every finite score reaches it.
NO_THRESHOLD = -math.inf


def thresholds(
    cfg: EvolutionConfig, test_lengths_s: Sequence[float], time_weight: float
) -> tuple[float, ...]:
    """Minimum score to reproduce in each deme (score units; -inf = none).

    cfg.thresholds, if given, is used as is (null entries: none). Otherwise deme d >= 1 gets
    cfg.threshold_fraction * time_weight (score per s survived) * test_lengths_s[d] (s), deme 0 none.
    """
    if cfg.thresholds is not None:
        return tuple(NO_THRESHOLD if t is None else float(t) for t in cfg.thresholds)
    if len(test_lengths_s) != cfg.n_demes:
        raise ValueError(
            f"evolution.n_demes={cfg.n_demes} but the deme test ladder has {len(test_lengths_s)} tests; "
            "make them agree"
        )
    if not (math.isfinite(time_weight) and time_weight > 0):
        raise ValueError(f"time_weight must be a positive number, got {time_weight}")
    out = [NO_THRESHOLD]
    out += [cfg.threshold_fraction * time_weight * float(length) for length in test_lengths_s[1:]]
    return tuple(out)


@dataclass(frozen=True, slots=True)
class Ladder:
    """The demes a run uses and their rules: positions live in [lo, hi), deme indices are absolute."""

    n_demes: int  # tests in the ladder; deme indices 0..n_demes-1
    lo: int  # lowest deme that can hold individuals (the founding deme)
    hi: int  # one past the highest
    deme_size: int  # offspring of a reproducing deme (N)
    max_alive: int  # individuals alive per generation
    thresholds: tuple[float, ...]  # per deme index, length n_demes; -inf = none
    step_sd: float  # deme units; 0 = no migration
    boundary: str  # "reflect" or "clip"

    def __post_init__(self) -> None:
        if not 0 <= self.lo < self.hi <= self.n_demes:
            raise ValueError(f"ladder bounds [{self.lo}, {self.hi}) do not fit {self.n_demes} demes")
        if len(self.thresholds) != self.n_demes:
            raise ValueError(f"{len(self.thresholds)} thresholds for {self.n_demes} demes")
        if self.max_alive < self.deme_size:
            raise ValueError(f"max_alive={self.max_alive} < deme_size={self.deme_size}")

    @classmethod
    def from_config(cls, cfg: EvolutionConfig, deme_thresholds: Sequence[float]) -> Ladder:
        """The ladder of a run; in single-deme mode only the last deme, holding max_alive."""
        if cfg.single_deme:
            last = cfg.n_demes - 1
            return cls(
                n_demes=cfg.n_demes,
                lo=last,
                hi=cfg.n_demes,
                deme_size=cfg.max_alive,
                max_alive=cfg.max_alive,
                thresholds=(NO_THRESHOLD,) * cfg.n_demes,
                step_sd=0.0,
                boundary=cfg.boundary,
            )
        return cls(
            n_demes=cfg.n_demes,
            lo=0,
            hi=cfg.n_demes,
            deme_size=cfg.deme_size,
            max_alive=cfg.max_alive,
            thresholds=tuple(float(t) for t in deme_thresholds),
            step_sd=cfg.migration_step_sd,
            boundary=cfg.boundary,
        )

    @property
    def home(self) -> int:
        """The founding deme: deme 0, or the last deme in single-deme mode."""
        return self.lo


def deme_of(position: float) -> int:
    """The deme of a position: the integer part."""
    return math.floor(position)


def keep_inside(x: npt.NDArray[np.float64], lo: float, hi: float, boundary: str) -> npt.NDArray[np.float64]:
    """Positions folded (reflect) or clamped (clip) into [lo, hi)."""
    top = np.nextafter(hi, -math.inf)  # the largest position still in the last deme
    if boundary == "clip":
        return np.clip(x, lo, top)
    if boundary != "reflect":
        raise ValueError(f"unknown boundary {boundary!r}")
    span = hi - lo
    # Reflection at both ends is a fold with period 2*span; it also handles steps longer than span.
    y = np.mod(x - lo, 2.0 * span)
    y = np.where(y > span, 2.0 * span - y, y)
    return np.minimum(lo + y, top)


def walk(
    positions: npt.NDArray[np.float64], ladder: Ladder, rng: np.random.Generator
) -> npt.NDArray[np.float64]:
    """Each position after one Gaussian step (sd ladder.step_sd), kept inside the ladder."""
    pos = np.asarray(positions, dtype=np.float64)
    if ladder.step_sd == 0.0 or pos.size == 0:
        return pos.copy()
    steps = rng.normal(0.0, ladder.step_sd, size=pos.shape)
    return keep_inside(pos + steps, float(ladder.lo), float(ladder.hi), ladder.boundary)


def allot(reproducing: Iterable[int], deme_size: int, max_alive: int) -> dict[int, int]:
    """Offspring per reproducing deme: deme_size each, highest deme first, until max_alive is used."""
    left = max_alive
    out: dict[int, int] = {}
    for d in sorted(set(reproducing), reverse=True):
        n = min(deme_size, left)
        out[d] = n
        left -= n
    return out
