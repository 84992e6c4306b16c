"""The transport's own messages, besides EvalJob and EvalResult (common.messages).

Exchanges (keys in common/keys.py; all payloads msgpack via common/wire.py except status):
    worker -> jobs queryable      JobRequest         -> JobBatch (empty when nothing came within wait_s;
                                  (+ its results)       + the results' acks and the jobs' ready pre-walks)
    worker -> results queryable   ResultBatch        -> ResultAck (one status per job id)
    worker -> config queryable    (no payload)       -> ConfigReply
    anyone -> runs/* queryable    (no payload)       -> RunInfo
    anyone -> status queryable    (no payload)       -> StatusReport as JSON
    anyone -> history?since=G     (no payload)       -> HistoryReport as JSON
    anyone -> best/<deme>         (no payload)       -> BestGenome
    worker -> prewalks queryable  PrewalkRequest     -> PrewalkReply (shared pre-walks, worker/shared_prewalks.py)
    worker -> prewalks/offer      PrewalkSnapshot    -> PrewalkAck
"""

from __future__ import annotations

import hashlib
import zlib
from typing import Literal

from pydantic import Field

from demewalk.common.config import RunConfig
from demewalk.common.messages import MAX_TRIAL_SEEDS, EvalJob, EvalResult, Message

_ID = Field(min_length=1, max_length=200)
_DIGEST = Field(min_length=64, max_length=64)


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


# -- shared pre-walks --------------------------------------------------------------------------
#: The largest compressed .bullet file a snapshot may carry (bytes); a real one is about 10 kB.
MAX_SNAPSHOT_BYTES = 4 * 1024 * 1024
#: The largest .bullet file a snapshot may decompress to (bytes); a real one is about 50 kB.
MAX_BULLET_BYTES = 16 * 1024 * 1024


def snapshot_digest(config_digest: str, robot_sha256: str, seed: int, attempt: int, fell: bool,
                    bullet: bytes, extra: bytes) -> str:
    """sha256 (hex) that binds a pre-walk's bytes to its config, robot and condition.

    Over the uncompressed .bullet bytes, so it does not depend on the compressor's version.
    """
    h = hashlib.sha256()
    head = f"demewalk-prewalk-1:{config_digest}:{robot_sha256}:{seed}:{attempt}:{int(fell)}:{len(bullet)}:{len(extra)}:"
    h.update(head.encode())
    h.update(bullet)
    h.update(extra)
    return h.hexdigest()


class PrewalkSnapshot(Message):
    """The end of one trial condition's genome-independent phase (worker/trial.py TrialRunner.prewalk):
    the world's .bullet file, zlib-compressed, and the state beside it (.npy bytes).

    seed is the trial seed; attempt, which of its conditions was used (earlier ones fell before the
    walk); fell, whether every attempt fell. digest is snapshot_digest over the uncompressed bytes:
    a snapshot whose bytes, config, robot or condition differ from what it claims fails check().
    """

    run_id: str = _ID
    config_digest: str = _DIGEST
    robot_sha256: str = _DIGEST
    seed: int = Field(ge=0)
    attempt: int = Field(ge=0)
    fell: bool
    bullet_z: bytes = Field(max_length=MAX_SNAPSHOT_BYTES)
    extra: bytes = Field(max_length=65536)
    digest: str = _DIGEST
    worker_id: str = Field(default="", max_length=200, description="who computed it (not digested)")

    def check(self, config_digest: str, robot_sha256: str) -> bytes:
        """The uncompressed .bullet bytes; ValueError naming what is wrong when the snapshot is not
        one of this config and robot, or its bytes do not match its digest."""
        if self.config_digest != config_digest:
            raise ValueError(f"pre-walk of seed {self.seed} is for config {self.config_digest[:12]}, "
                             f"not {config_digest[:12]}")
        if self.robot_sha256 != robot_sha256:
            raise ValueError(f"pre-walk of seed {self.seed} is of robot {self.robot_sha256[:12]}, "
                             f"not {robot_sha256[:12]}")
        try:
            z = zlib.decompressobj()
            bullet = z.decompress(self.bullet_z, MAX_BULLET_BYTES)
            if z.unconsumed_tail or not z.eof:
                raise zlib.error("truncated, or larger than a pre-walk can be")
        except zlib.error as err:
            raise ValueError(f"pre-walk of seed {self.seed}: its .bullet bytes do not decompress ({err})") from None
        got = snapshot_digest(self.config_digest, self.robot_sha256, self.seed, self.attempt, self.fell,
                              bullet, self.extra)
        if got != self.digest:
            raise ValueError(f"pre-walk of seed {self.seed}: its bytes have digest {got[:12]}, "
                             f"it claims {self.digest[:12]} (damaged, or not this condition's)")
        return bullet


class JobFailure(Message):
    """A job the worker could not evaluate: the job failed (an exception in its evaluation), or, with
    incompatible, this worker cannot evaluate any job of the run (it cannot build the run's config:
    another robot, genome layout or demewalk version), which says nothing about the job."""

    run_id: str = _ID
    job_id: str = _ID
    error: str = Field(max_length=4000)
    incompatible: bool = False


class ResultBatch(Message):
    """Results (and failures) a worker delivers in one query; results are keyed by their job id."""

    worker_id: str = _ID
    results: tuple[EvalResult, ...] = ()
    failures: tuple[JobFailure, ...] = ()


class JobRequest(Message):
    """A worker asks for up to `capacity` jobs, and is willing to wait up to wait_s (s) for them.

    results, failures: outcomes of this run delivered with the request (as a ResultBatch would
    carry them), taken as it arrives and acked in the JobBatch that answers it, which saves a
    query per delivery. prewalks: this worker's evaluator takes shared pre-walks, so the master
    may send the snapshots it holds for the seeds of the jobs it leases.
    """

    worker_id: str = _ID
    capacity: int = Field(default=1, ge=0, le=4096)
    wait_s: float = Field(default=0.0, ge=0.0, le=60.0)
    results: tuple[EvalResult, ...] = Field(default=(), max_length=4096)
    failures: tuple[JobFailure, ...] = Field(default=(), max_length=4096)
    prewalks: bool = False

    def outcomes(self) -> ResultBatch:
        """The outcomes it carries, as the ResultBatch they would otherwise travel in."""
        return ResultBatch(worker_id=self.worker_id, results=self.results, failures=self.failures)


class JobBatch(Message):
    """The jobs leased to the asking worker; empty means none are waiting.

    precompute: trial seeds (under the run's config, config_digest) whose pre-walks this worker is
    asked to compute and offer while it has no job, claimed for it at the master: the conditions
    of the next generation, done in this one's idle tail. acks: one status per outcome the request
    carried (none for those the master did not take: they are sent again). prewalks: snapshots of
    the leased jobs' seeds that the master holds and has not sent this worker before.
    """

    run_id: str = _ID
    jobs: tuple[EvalJob, ...] = ()
    precompute: tuple[int, ...] = Field(default=(), max_length=MAX_TRIAL_SEEDS)
    config_digest: str = Field(default="", max_length=64)
    acks: dict[str, AckStatus] = Field(default_factory=dict)
    prewalks: tuple[PrewalkSnapshot, ...] = Field(default=(), max_length=4096)


class PrewalkRequest(Message):
    """A worker asks for the pre-walks of these trial seeds of the run's config config_digest.

    With wait_s > 0 the master may hold the request until one of the seeds that another worker is
    computing arrives (or that worker is lost), up to wait_s (s).
    """

    worker_id: str = _ID
    config_digest: str = _DIGEST
    seeds: tuple[int, ...] = Field(min_length=1, max_length=MAX_TRIAL_SEEDS)
    wait_s: float = Field(default=0.0, ge=0.0, le=60.0)


class PrewalkReply(Message):
    """The master's answer: the snapshots it holds (ready), the seeds now claimed for the asker to
    compute and offer (compute), and those another worker is computing (pending: ask again)."""

    run_id: str = _ID
    ready: tuple[PrewalkSnapshot, ...] = ()
    compute: tuple[int, ...] = ()
    pending: tuple[int, ...] = ()


#: stored: kept and served from now on; known: the master already had it; late: sound, but of a batch
#: that has ended, so dropped; rejected: refused (reason).
PrewalkStatus = Literal["stored", "known", "late", "rejected"]


class PrewalkAck(Message):
    """The master's answer to an offered snapshot."""

    run_id: str = _ID
    seed: int = 0
    status: PrewalkStatus
    reason: str = Field(default="", max_length=1000)
