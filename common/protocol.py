"""The transport's own messages, besides EvalJob and EvalResult (common.messages).

Exchanges (keys in common/keys.py; all payloads msgpack via common/wire.py except status):
    worker -> jobs queryable      JobRequest         -> JobBatch (empty when nothing came within wait_s)
    worker -> results queryable   ResultBatch        -> ResultAck (one status per job id)
    worker -> config queryable    (no payload)       -> ConfigReply
    anyone -> runs/* queryable    (no payload)       -> RunInfo
    anyone -> status queryable    (no payload)       -> StatusReport as JSON
    anyone -> history?since=G     (no payload)       -> HistoryReport as JSON
    anyone -> best/<deme>         (no payload)       -> BestGenome
"""

from __future__ import annotations

import hashlib
from typing import Literal

from pydantic import Field

from demewalk.common.config import RunConfig
from demewalk.common.messages import EvalJob, EvalResult, Message

_ID = Field(min_length=1, max_length=200)
_DIGEST = Field(min_length=64, max_length=64)


class JobRequest(Message):
    """A worker asks for up to `capacity` jobs, and is willing to wait up to wait_s (s) for them."""

    worker_id: str = _ID
    capacity: int = Field(default=1, ge=0, le=4096)
    wait_s: float = Field(default=0.0, ge=0.0, le=60.0)


class JobBatch(Message):
    """The jobs leased to the asking worker; empty means none are waiting."""

    run_id: str = _ID
    jobs: tuple[EvalJob, ...] = ()


class JobFailure(Message):
    """A job the worker could not evaluate (an exception, or a config it cannot build)."""

    run_id: str = _ID
    job_id: str = _ID
    error: str = Field(max_length=4000)


class ResultBatch(Message):
    """Results (and failures) a worker delivers in one query; results are keyed by their job id."""

    worker_id: str = _ID
    results: tuple[EvalResult, ...] = ()
    failures: tuple[JobFailure, ...] = ()


#: accepted: this copy was taken; duplicate: the job already had a result; unknown-job/unknown-run:
#: not a job of the current batch or of this run; rejected: the result does not match its job.
AckStatus = Literal["accepted", "duplicate", "unknown-job", "unknown-run", "rejected"]


class ResultAck(Message):
    """The master's answer to a ResultBatch: any ack ends the worker's retries for those jobs."""

    run_id: str = _ID
    acks: dict[str, AckStatus] = Field(default_factory=dict)


class ConfigReply(Message):
    """The run's config in canonical JSON, as digested: the worker checks the digest on receipt."""

    run_id: str = _ID
    digest: str = _DIGEST
    config_json: str

    @classmethod
    def of(cls, run_id: str, cfg: RunConfig) -> ConfigReply:
        return cls(run_id=run_id, digest=cfg.digest(), config_json=cfg.canonical_json())

    def config(self) -> RunConfig:
        """The validated RunConfig; ValueError when the text does not match its digest."""
        got = hashlib.sha256(self.config_json.encode()).hexdigest()
        if got != self.digest:
            raise ValueError(f"config text has digest {got[:12]}, announced {self.digest[:12]}")
        cfg = RunConfig.from_stored(self.config_json, f"config {self.digest[:12]} of run {self.run_id}")
        if cfg.digest() != self.digest:
            # The same text re-validated on this side must give the same canonical form.
            raise ValueError(f"config {self.digest[:12]} re-digests to {cfg.digest()[:12]} on this worker")
        return cfg


class RunInfo(Message):
    """A run being served by a master, for discovery."""

    run_id: str = _ID
    config_digest: str = _DIGEST
    started_at: float = Field(description="unix time (s) the dispatcher started")


class DemeStatus(Message):
    """One deme in a status report; None where there is nothing to report yet."""

    deme: int = Field(ge=0)
    occupancy: int = Field(ge=0)
    threshold: float | None = None
    best: float | None = None
    mean: float | None = None


class EngineStatus(Message):
    """The master's part of a status report (from the engine's callback)."""

    generation: int = Field(default=0, ge=0)
    demes: tuple[DemeStatus, ...] = ()
    highest_deme: int | None = Field(default=None, description="highest occupied deme")


class StatusReport(EngineStatus):
    """The status queryable's answer: the engine's part plus the dispatcher's (rates per second)."""

    run_id: str = _ID
    config_digest: str = _DIGEST
    workers_alive: int = 0
    workers: tuple[str, ...] = ()
    evals_per_s: float = 0.0
    jobs_total: int = 0
    jobs_done: int = 0
    jobs_queued: int = 0
    jobs_in_flight: int = 0
    reissued_total: int = 0
    spot_fraction: float = Field(default=0.0, description="fraction of jobs evaluated twice and compared")
    spot_checked: int = Field(default=0, description="jobs whose two results were compared")
    spot_mismatches: int = Field(default=0, description="compared jobs whose two results differed")
    spot_unchecked: int = Field(default=0, description="jobs chosen for a check, used unchecked: no second worker")
    spot_mismatch_workers: tuple[str, ...] = Field(default=(), description="workers on either side of a mismatch")
    time: float = Field(default=0.0, description="unix time (s) of the report")


class BestGenome(Message):
    """The best individual of a deme: its raw float32 genome and score, and the seeds it was scored on."""

    run_id: str = _ID
    deme: int = Field(ge=0)
    generation: int = Field(ge=0)
    score: float
    genome: bytes
    individual: str = ""
    trial_seeds: tuple[int, ...] = ()


class GenerationStats(Message):
    """One completed generation in a history: its occupied demes and the evaluations up to its end."""

    generation: int = Field(ge=0)
    evaluations: int = Field(ge=0, description="evaluations of the run up to and including this generation")
    demes: tuple[DemeStatus, ...] = Field(default=(), description="the demes with residents, by deme")


class InvasionStats(Message):
    """A deme's first invasion: the generation it first reproduced, and the founder's score."""

    deme: int = Field(ge=0)
    generation: int = Field(ge=0)
    score: float
    evaluations: int = Field(ge=0, description="evaluations of the run before the invasion")


#: The most generations one history reply carries; a client asks again from `next_since`.
HISTORY_PAGE = 500


class HistoryReport(Message):
    """The history queryable's answer: completed generations `since` onwards (at most HISTORY_PAGE),
    the first invasions of those generations, and where to ask next (None: nothing more yet)."""

    run_id: str = _ID
    since: int = Field(ge=0)
    generations: tuple[GenerationStats, ...] = ()
    invasions: tuple[InvasionStats, ...] = ()
    next_since: int | None = None
