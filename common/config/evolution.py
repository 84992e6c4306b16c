"""Config of the evolution: GA operators, the deme ladder, population sizes, thresholds (paper 2.7-2.8).

Interpretations of the paper that are not obvious are stated in each field's description; the
module docstrings of master/demes.py and master/lifecycle.py explain how they fit together.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, ValidationInfo, field_validator, model_validator

from demewalk.common.config.base import Section

#: The paper's migration step "normally distributed about zero with variance 0.3": read as a variance.
PAPER_STEP_VARIANCE = 0.3


class EvolutionConfig(Section):
    """GA and ladder parameters; sizes are individuals, positions are in deme units."""

    # --- the ladder and its population -------------------------------------------------------
    n_demes: int = Field(default=19, ge=1, le=1000, description="demes in the line (paper: 19)")
    deme_size: int = Field(default=30, ge=1, le=100_000, description="N, offspring per reproducing deme")
    max_alive: int = Field(
        default=120,
        ge=1,
        le=1_000_000,
        description=(
            "individuals alive per generation, allotted N at a time to the highest reproducing demes "
            "first, then downward (paper: about 120, so about four demes); migrants count against the "
            "deme they were born in"
        ),
    )
    single_deme: bool = Field(
        default=False,
        description=(
            "the paper's control: one deme running the last deme's test (the whole task) with all "
            "max_alive individuals, no thresholds and no migration"
        ),
    )

    # --- migration ---------------------------------------------------------------------------
    migration_step_sd: float = Field(
        default=math.sqrt(PAPER_STEP_VARIANCE),
        ge=0.0,
        le=100.0,
        description=(
            "standard deviation of each generation's Gaussian position step, deme units; the paper's "
            "'variance 0.3' is taken as a variance, so the default is sqrt(0.3) = 0.548"
        ),
    )
    boundary: Literal["reflect", "clip"] = Field(
        default="reflect",
        description=(
            "how a step past either end of the ladder is kept inside [0, n_demes): 'reflect' mirrors "
            "it back (the walk stays unbiased, nobody piles up at the ends), 'clip' stops it at the end"
        ),
    )

    # --- growth of the walk (issue 28; master/growth.py says why it grows this way) ---------------
    grow_to_middle_steps: int = Field(
        default=0,
        ge=0,
        le=99,
        description=(
            "the longest walk the run grows to, in full middle steps (odd); 0: the walk never grows (the "
            "paper's fixed walk). The walk grows by grow_by_middle_steps, with its demes, at the start of a "
            "generation after one in which grow_eligible_share of deme_size residents of the top deme "
            "reached its threshold; each growth is a recorded config change"
        ),
    )
    grow_by_middle_steps: int = Field(
        default=2, ge=2, le=98, description="full steps added per growth (even, so the walk stays odd)"
    )
    grow_eligible_share: float = Field(
        default=0.5,
        gt=0.0,
        le=1.0,
        description=(
            "share of deme_size that must reach the top deme's threshold in one generation for the walk to "
            "grow: a settled top deme, not one lucky invader"
        ),
    )

    # --- selection ---------------------------------------------------------------------------
    thresholds: tuple[float | None, ...] | None = Field(
        default=None,
        description=(
            "explicit minimum score to reproduce, one per deme (null: no threshold for that deme); "
            "None derives them by the rule "
            "threshold[d] = threshold_fraction * time_weight_per_s * test_length_s[d] for d >= 1, "
            "none for deme 0"
        ),
    )
    # 0.7, not 0.8: with the errors at about 11 % of the score, 0.8 asked a resident to survive about
    # 90 % of its test in the mean of five trials, which the front demes' bests met only on easy draws,
    # so the deme at the walk's hard point stood empty most generations (docs/results.md).
    threshold_fraction: float = Field(
        default=0.7,
        ge=0.0,
        le=10.0,
        description=(
            "for derived thresholds: the fraction of a deme's test length, scored as time survived, "
            "that a resident must reach to reproduce (time is the score's predominant term)"
        ),
    )
    selection_floor: float = Field(
        default=0.1,
        ge=0.0,
        le=1.0,
        description=(
            "scaled score of a deme's worst eligible individual: scores at or above the threshold are "
            "mapped linearly onto [selection_floor, 1] (best = 1) and parents are drawn in proportion"
        ),
    )

    # --- mutation (paper 2.8) -----------------------------------------------------------------
    chromosome_rate: float = Field(
        default=0.1, ge=0.0, le=1.0, description="chance that a chromosome gets one point mutation"
    )
    flip_rate: float = Field(default=0.1, ge=0.0, le=1.0, description="chance a mutated weight flips sign")
    r_low: float = Field(default=-1.1, description="mutated weight is multiplied by 10**U[r_low, r_high]")
    r_high: float = Field(default=0.9)
    zero_halfwidth: float = Field(
        default=0.1, ge=0.0, description="a zero weight is replaced by U[-zero_halfwidth, +zero_halfwidth]"
    )
    initial_mutations: int = Field(
        default=1,
        ge=0,
        le=1000,
        description=(
            "mutation passes applied to each all-zero founder before generation 0, so founders differ "
            "(with the default rates about 10% of founders are still all-zero after one pass)"
        ),
    )

    # --- evaluation and storage ---------------------------------------------------------------
    common_random_numbers: bool = Field(
        default=True,
        description=(
            "all individuals of one deme in one generation share the same trial seeds, so they are "
            "compared under the same pushes; off: each individual gets its own seeds (from the "
            "condition pool when condition_pool_size > 0)"
        ),
    )
    condition_pool_size: int = Field(
        default=0,
        ge=0,
        le=100_000,
        description=(
            "with common_random_numbers off: trial conditions in the run's fixed pool, from which each "
            "individual draws its five trials, distinct, afresh in every generation, while workers "
            "simulate each condition's pre-walk phase once (0: no pool, fresh seeds per trial). Its "
            "luck is then its own, not its deme's, but selection within a deme is much weaker: see "
            "docs/results.md"
        ),
    )
    genome_retention: Literal["population_and_best", "all"] = Field(
        default="population_and_best",
        description=(
            "what the store keeps: the current population plus each generation's best per deme (genome "
            "and evaluation), or every genome and evaluation; statistics, events and the evaluation "
            "count are always kept"
        ),
    )

    @field_validator("max_alive")
    @classmethod
    def _one_deme_fits(cls, v: int, info: ValidationInfo) -> int:
        n = info.data.get("deme_size")
        if n is not None and v < n:
            raise ValueError(f"max_alive={v} is smaller than deme_size={n}: not even one deme fits")
        return v

    @field_validator("thresholds")
    @classmethod
    def _one_per_deme(
        cls, v: tuple[float | None, ...] | None, info: ValidationInfo
    ) -> tuple[float | None, ...] | None:
        if v is None:
            return v
        n = info.data.get("n_demes")
        if n is not None and len(v) != n:
            raise ValueError(f"thresholds has {len(v)} values but n_demes={n}: give one per deme")
        if any(t is not None and not math.isfinite(t) for t in v):
            # JSON (and so the config digest) cannot carry inf or NaN; null means "no threshold".
            raise ValueError("thresholds must be finite numbers or null (null: no threshold)")
        return v

    @model_validator(mode="after")
    def _ordered(self) -> EvolutionConfig:
        if self.r_high < self.r_low:
            raise ValueError(f"r_high={self.r_high} must be at least r_low={self.r_low}")
        if self.grow_by_middle_steps % 2:
            raise ValueError(f"grow_by_middle_steps={self.grow_by_middle_steps} must be even: the walk's middle "
                             "steps stay odd")
        if self.common_random_numbers and self.condition_pool_size > 0:
            raise ValueError(
                "common_random_numbers=true and condition_pool_size>0 are two ways to draw trial seeds; "
                "set condition_pool_size=0 for common random numbers"
            )
        return self

    @property
    def mutation_kwargs(self) -> dict[str, float]:
        """Keyword arguments of common.ga_ops.mutate."""
        return {
            "chromosome_rate": self.chromosome_rate,
            "flip_rate": self.flip_rate,
            "r_low": self.r_low,
            "r_high": self.r_high,
            "zero_halfwidth": self.zero_halfwidth,
        }
