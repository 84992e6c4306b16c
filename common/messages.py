"""Evaluation job and result: what the master asks of a worker and what comes back.

These are pydantic models so that both ends validate what they receive; on the wire they travel
as msgpack (see common/wire.py). A genome travels as raw little-endian float32 bytes.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

#: 2: jobs carry their individual's id; a job request may carry results, a job batch their acks
#: and the ready pre-walks of its jobs' seeds.
PROTOCOL_VERSION = 2
N_TRIALS = 5
#: The most trial seeds one job carries.
MAX_TRIAL_SEEDS = 64


class Message(BaseModel):
    """Base of every message: frozen, unknown fields refused, carries the protocol version."""

    model_config = ConfigDict(frozen=True, extra="forbid", ser_json_bytes="base64", val_json_bytes="base64")
    protocol: int = PROTOCOL_VERSION


class EvalJob(Message):
    """Evaluate one genome on one deme's test, once per trial seed."""

    run_id: str = Field(min_length=1, max_length=200)
    job_id: str = Field(min_length=1, max_length=200)
    generation: int = Field(ge=0)
    deme: int = Field(ge=0)
    genome: bytes
    trial_seeds: tuple[int, ...] = Field(min_length=1, max_length=MAX_TRIAL_SEEDS)
    config_digest: str = Field(min_length=64, max_length=64)
    #: The engine's individual whose genome this is (the id stored with its evaluation); None for a
    #: job of no individual (benchmarks, checks). A trial job of split.py keeps its parent's.
    individual_id: int | None = Field(default=None, ge=0)


class TrialResult(Message):
    """One trial: how long the robot survived, why it stopped, the score terms and their total."""

    seed: int
    condition: int = 0  # which of the seed's conditions was used (>0: earlier ones fell before the walk)
    time_survived_s: float
    test_length_s: float
    fell: bool
    diverged: bool
    terms: dict[str, float]
    total: float


class EvalResult(Message):
    """The five trials of a job and their mean total, the individual's score."""

    run_id: str
    job_id: str
    score: float
    trials: tuple[TrialResult, ...]
    worker: str = ""
    wall_time_s: float = 0.0


def mean_score(trials: tuple[TrialResult, ...]) -> float:
    """An individual's score: the mean of its trials' totals, in their order (numpy's mean, as every
    stored run was scored; a job split into one job per trial is put back together with this too)."""
    return float(np.mean([tr.total for tr in trials]))
