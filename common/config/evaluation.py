"""Config of the evaluation: the trial protocol before the walk, and the score's terms and weights."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from demewalk.common.config.base import Section


class TrialConfig(Section):
    """The trial protocol of paper 2.4: lower the robot, balance, push, vary the foot spacing, walk.

    Times are seconds since the robot was placed above the ground. The walk starts at
    push_time_s + recover_s; everything before it is independent of the genome.
    """

    n_trials: int = Field(default=5, ge=1, le=64, description="trials per individual (paper: five)")
    drop_height_m: float = Field(default=0.02, ge=0.0, le=0.5, description="soles above ground at start")
    lower_speed_m_s: float = Field(default=0.2, gt=0.0, le=2.0)
    release_s: float = Field(default=0.3, ge=0.0, le=2.0, description="crane lets go over this time")
    push_time_s: float = Field(default=1.5, gt=0.0, le=20.0)
    push_duration_s: float = Field(default=0.1, gt=0.0, le=1.0)
    # 10.5-15 N s (0.23-0.33 m/s of COM velocity): the fixed standing pose falls in about half of
    # such trials (sagittal pushes), the shipped balancer in about 3 %. Much larger pushes topple the
    # robot sideways, which a sagittal balancer (paper 2.5: it reads only the sagittal lean and
    # velocity) cannot prevent.
    push_impulse_min_n_s: float = Field(default=10.5, ge=0.0)
    # 13.5, not 15: deme 18's bests of the default ladder survived the whole task in about half of
    # the trials pushed with 13.5-15 N s and in about nine in ten of the rest, so the strongest
    # pushes, 4 s before the walk, decided it more than the genome did. The paper varies its initial
    # conditions "slightly" (docs/results.md, "The pushes capped at 13.5 N s").
    push_impulse_max_n_s: float = Field(default=13.5, ge=0.0)
    # 4 s, not 2 s: the stance is under-damped and still rings 2 s after a push, so the state at the
    # walk's start decided more than the genome did (held-out survival of the zero genome on deme 6,
    # 20 conditions: 10 % at 2 s, 40 % at 4 s; docs/results.md). The paper balances "several seconds".
    recover_s: float = Field(default=4.0, gt=0.0, le=20.0, description="balancing after the push")
    foot_spacing_range_m: float = Field(
        default=0.03, ge=0.0, le=0.1, description="stance widened by U[-r, r] m per trial"
    )
    prewalk_cache: bool = Field(
        default=True, description="simulate the genome-independent phase once per trial condition"
    )

    # Floors, payloads and latencies drawn per trial (issue 28: the paper's next step, robustness to
    # floor friction). Each is drawn uniformly from [min, max] by trial_condition() from the trial's
    # seed, after the push and the stance, so residents of a deme share them under common random
    # numbers. At their defaults nothing is drawn into the world and a trial is the one before them
    # (the fields are then left out of the config digest: common/config LEGACY_VALUES).
    friction_min: float | None = Field(
        default=None,
        gt=0.0,
        le=10.0,
        description=(
            "least combined floor friction coefficient mu (ground x foot, as Bullet combines them) drawn per "
            "trial; None (with friction_max): world.ground_friction x world.foot_friction in every trial. "
            "Set as the ground's lateral friction mu / world.foot_friction, so the soles' torsional friction "
            "(world.foot_spinning_friction_m x the ground's) scales with mu too. Bullet caps mu at 10"
        ),
    )
    friction_max: float | None = Field(
        default=None, gt=0.0, le=10.0, description="greatest combined floor friction mu drawn per trial"
    )
    payload_kg_min: float = Field(
        default=0.0,
        ge=-10.0,
        le=50.0,
        description=(
            "least mass (kg) added to the 21 kg torso per trial, negative for a lighter one; spread as the "
            "torso's own mass is (its inertia scales with it). Unknown to the controller and the score, "
            "which read the robot's own masses"
        ),
    )
    payload_kg_max: float = Field(default=0.0, ge=-10.0, le=50.0, description="greatest torso payload (kg)")
    latency_s_min: float = Field(
        default=0.0,
        ge=0.0,
        le=0.2,
        description=(
            "least control latency (s) drawn per trial: a command computed at a control tick reaches the "
            "valves this much later (rounded to whole physics steps), in the balance and the walk alike"
        ),
    )
    latency_s_max: float = Field(default=0.0, ge=0.0, le=0.2, description="greatest control latency (s)")

    # The ladder of deme tests (paper 2.7), derived from the walk by common/deme_tests.py.
    first_control_s: float = Field(default=0.4, gt=0.0, description="neural control in deme 0")
    control_step_s: float = Field(default=0.2, gt=0.0, description="added per deme")
    inhibited_s: float = Field(default=0.6, ge=0.0, description="inhibited tail of a partial test")
    balance_extensions: int = Field(default=3, ge=0, le=50, description="demes after the full walk")
    balance_step_s: float = Field(default=0.6, gt=0.0, description="balancing added per extension")

    @model_validator(mode="after")
    def _ordered(self) -> TrialConfig:
        if self.push_impulse_max_n_s < self.push_impulse_min_n_s:
            raise ValueError("push_impulse_max_n_s must be at least push_impulse_min_n_s")
        if (self.friction_min is None) != (self.friction_max is None):
            raise ValueError("friction_min and friction_max are set together (both None: the world's fixed "
                             "friction)")
        for lo, hi, name in ((self.friction_min, self.friction_max, "friction"),
                             (self.payload_kg_min, self.payload_kg_max, "payload_kg"),
                             (self.latency_s_min, self.latency_s_max, "latency_s")):
            if lo is not None and hi is not None and hi < lo:
                raise ValueError(f"{name}_max={hi} must be at least {name}_min={lo}")
        # The crane must have let go before the push, and the push be over before the walk.
        on_ground_s = self.drop_height_m / self.lower_speed_m_s + self.release_s
        if on_ground_s >= self.push_time_s:
            raise ValueError(
                f"push_time_s={self.push_time_s} comes before the robot stands on its own (lowering "
                f"drop_height_m / lower_speed_m_s + release_s = {on_ground_s:.2f} s)"
            )
        if self.push_duration_s >= self.recover_s:
            raise ValueError(f"recover_s={self.recover_s} must be longer than push_duration_s={self.push_duration_s}")
        return self

    @property
    def walk_start_s(self) -> float:
        return self.push_time_s + self.recover_s

    @property
    def draws_floor(self) -> bool:
        """Whether a trial's floor friction is drawn (else the world's fixed friction holds)."""
        return self.friction_min is not None

    @property
    def draws_payload(self) -> bool:
        """Whether a trial may carry a torso payload."""
        return self.payload_kg_min != 0.0 or self.payload_kg_max != 0.0

    @property
    def draws_latency(self) -> bool:
        """Whether a trial's control may be delayed."""
        return self.latency_s_max > 0.0


ErrorForm = Literal["abs", "square"]


class ScoreConfig(Section):
    """The score of paper 2.6: time survived (positive, predominant) minus weighted error sums.

    Each error term is the sum over 10 ms control steps of |e| or e^2 of its error e; the total is
    time_weight_per_s * time survived - sum(weight * term).

    The defaults keep time predominant (paper 2.6): surviving one more 10 ms step earns 0.1, while
    large errors (0.2 rad of pitch and roll, 0.5 rad of yaw, 0.2 m of COM and support error, 0.1 rad
    on every joint) together cost about 0.02 per step. The suggested walk alone (a zero genome) loses
    5-16 % of its time score to errors on deme tests 0-7, so a deme's threshold (0.8 of the time
    score, see EvolutionConfig) gates on staying up rather than on style. Weights 2.5-4x larger made
    errors 15-48 % of the time score, and the thresholds then selected for small errors: the
    suggested walk survived every trial of demes 0-3 yet failed their thresholds from deme 2 on.
    """

    time_weight_per_s: float = Field(default=10.0, gt=0.0)
    pitch_weight: float = Field(default=0.02, ge=0.0)
    roll_weight: float = Field(default=0.02, ge=0.0)
    yaw_weight: float = Field(default=0.005, ge=0.0)
    com_weight: float = Field(default=0.02, ge=0.0, description="per m of COM off its suggested path")
    joint_weight: float = Field(default=0.002, ge=0.0, description="per rad, summed over joints")
    support_weight: float = Field(default=0.01, ge=0.0, description="torso COM off the feet centre")
    pitch_form: ErrorForm = "abs"
    roll_form: ErrorForm = "abs"
    yaw_form: ErrorForm = "abs"
    com_form: ErrorForm = "abs"
    joint_form: ErrorForm = "abs"
    support_form: ErrorForm = "abs"
