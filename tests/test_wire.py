"""The msgpack wire form of the messages, and the key expressions."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
import zenoh

from demewalk.common import keys, wire
from demewalk.common.messages import PROTOCOL_VERSION, EvalJob, EvalResult, TrialResult
from demewalk.common.protocol import ConfigReply, JobBatch, JobRequest, ResultAck, ResultBatch, StatusReport
from demewalk.common.wire import VersionError, WireError

DIGEST = "ab" * 32


def job(i: int = 0) -> EvalJob:
    genome = np.arange(100, dtype="<f4") * (i + 1)
    return EvalJob(run_id="r1", job_id=f"r1:0:{i}", generation=0, deme=2, genome=genome.tobytes(),
                   trial_seeds=(11, 12, 13), config_digest=DIGEST, individual_id=i)


def result(score: float = 1.5) -> EvalResult:
    t = TrialResult(seed=11, time_survived_s=1.0, test_length_s=2.0, fell=True, diverged=False,
                    terms={"time": 10.0, "pitch": -0.5}, total=9.5)
    return EvalResult(run_id="r1", job_id="r1:0:0", score=score, trials=(t,), worker="w", wall_time_s=0.1)


def test_job_round_trip_keeps_genome_as_raw_float32_bin() -> None:
    j = job(3)
    data = wire.encode(j)
    assert wire.decode(data, EvalJob) == j
    raw = msgpack.unpackb(data, raw=False)
    assert isinstance(raw["genome"], bytes)  # msgpack bin, not a list of numbers or base64 text
    assert np.array_equal(np.frombuffer(raw["genome"], "<f4"), np.arange(100, dtype="<f4") * 4)
    assert raw["protocol"] == PROTOCOL_VERSION
    assert raw["individual_id"] == 3 and wire.decode(wire.encode(j.model_copy(update={"individual_id": None})),
                                                     EvalJob).individual_id is None


def test_result_round_trip_including_nan_score() -> None:
    r = result()
    assert wire.decode(wire.encode(r), EvalResult) == r
    back = wire.decode(wire.encode(result(float("nan"))), EvalResult)
    assert math.isnan(back.score)


def test_protocol_messages_round_trip() -> None:
    batch = JobBatch(run_id="r1", jobs=(job(0), job(1)))
    assert wire.decode(wire.encode(batch), JobBatch) == batch
    rb = ResultBatch(worker_id="w1", results=(result(),))
    assert wire.decode(wire.encode(rb), ResultBatch) == rb
    ack = ResultAck(run_id="r1", acks={"a": "accepted", "b": "duplicate"})
    assert wire.decode(wire.encode(ack), ResultAck) == ack
    req = JobRequest(worker_id="w1", capacity=4, wait_s=2.5)
    assert wire.decode(zenoh.ZBytes(wire.encode(req)), JobRequest) == req  # a zenoh payload as is


@pytest.mark.parametrize("data", [b"", b"\xc1", b"\x92\x01", b"\x85\xa1a", bytes(range(40)), b"\x81\xa1a\x01\x02"])
def test_malformed_bytes_raise_wire_error(data: bytes) -> None:
    with pytest.raises(WireError):
        wire.decode(data, EvalJob)


def test_none_and_non_map_payloads_raise_wire_error() -> None:
    with pytest.raises(WireError, match="no payload"):
        wire.decode(None, JobRequest)
    with pytest.raises(WireError, match="map"):
        wire.decode(msgpack.packb([1, 2, 3]), JobRequest)


def test_other_protocol_version_raises_version_error() -> None:
    obj = msgpack.unpackb(wire.encode(JobRequest(worker_id="w")), raw=False)
    for version in (PROTOCOL_VERSION + 1, None, "1"):
        obj["protocol"] = version
        with pytest.raises(VersionError, match="protocol version"):
            wire.decode(msgpack.packb(obj, use_bin_type=True), JobRequest)
    del obj["protocol"]
    with pytest.raises(VersionError):
        wire.decode(msgpack.packb(obj, use_bin_type=True), JobRequest)


def test_validation_failures_name_the_field() -> None:
    obj = msgpack.unpackb(wire.encode(job()), raw=False)
    bad = dict(obj, generation=-1)
    with pytest.raises(WireError, match="generation"):
        wire.decode(msgpack.packb(bad, use_bin_type=True), EvalJob)
    extra = dict(obj, surprise=1)
    with pytest.raises(WireError, match="surprise"):
        wire.decode(msgpack.packb(extra, use_bin_type=True), EvalJob)
    missing = {k: v for k, v in obj.items() if k != "trial_seeds"}
    with pytest.raises(WireError, match="trial_seeds"):
        wire.decode(msgpack.packb(missing, use_bin_type=True), EvalJob)
    # a valid message of the wrong model
    with pytest.raises(WireError, match="invalid JobRequest"):
        wire.decode(wire.encode(job()), JobRequest)


def test_config_reply_checks_its_digest() -> None:
    from demewalk.common.config import RunConfig

    cfg = RunConfig()
    reply = wire.decode(wire.encode(ConfigReply.of("r1", cfg)), ConfigReply)
    assert reply.config() == cfg
    tampered = ConfigReply(run_id="r1", digest=cfg.digest(), config_json=cfg.canonical_json().replace("0", "1", 1))
    with pytest.raises(ValueError, match="digest"):
        tampered.config()


def test_status_report_is_plain_json() -> None:
    import json

    rep = StatusReport(run_id="r1", config_digest=DIGEST, generation=3, workers_alive=2, evals_per_s=1.5)
    data = json.loads(rep.model_dump_json())
    assert data["generation"] == 3 and data["workers_alive"] == 2 and data["run_id"] == "r1"


def test_keys_spell_the_layout_and_parse_back() -> None:
    assert keys.jobs("r1") == "demewalk/r1/jobs"
    assert keys.results("r1") == "demewalk/r1/results"
    assert keys.config("r1", DIGEST) == f"demewalk/r1/config/{DIGEST}"
    assert keys.status("r1") == "demewalk/r1/status"
    assert keys.best("r1", 4) == "demewalk/r1/best/4"
    assert keys.worker_token("h-1-ab") == "demewalk/workers/h-1-ab"
    assert keys.run_info("r1") == "demewalk/runs/r1"
    assert keys.worker_of("demewalk/workers/h-1-ab") == "h-1-ab"
    assert keys.worker_of("demewalk/r1/jobs") is None
    assert keys.run_of("demewalk/r1/status") == "r1"
    assert keys.run_of("demewalk/runs/r1") == "r1"
    assert keys.deme_of("demewalk/r1/best/12") == 12
    assert keys.deme_of("demewalk/r1/best/*") is None
    assert keys.worker_of(keys.worker_token(keys.make_worker_id())) is not None
    for k in (keys.jobs("main"), keys.best_all("main"), keys.runs_all(), keys.workers_all()):
        zenoh.KeyExpr(k)  # valid key expressions


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "$x", "runs", "workers", "a b", "-x", "x\n", "x" * 201])
def test_bad_run_ids_are_refused(bad: str) -> None:
    with pytest.raises(keys.KeyExprError):
        keys.jobs(bad)
