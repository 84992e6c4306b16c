"""Every Zenoh key expression of demewalk; no other module spells a key.

Layout, all under PREFIX = "demewalk":

    demewalk/<run>/jobs              master queryable: a worker's JobRequest -> JobBatch (long poll)
    demewalk/<run>/results           master queryable: a worker's ResultBatch -> ResultAck
    demewalk/<run>/config/<digest>   master queryable: ConfigReply, the run's canonical config JSON
    demewalk/<run>/status            master queryable: StatusReport as JSON (application/json)
    demewalk/<run>/history?since=G   master queryable: HistoryReport as JSON, generations G onwards
    demewalk/<run>/best/<deme>       master queryable: BestGenome of that deme
    demewalk/<run>/prewalks          master queryable: a worker's PrewalkRequest -> PrewalkReply
    demewalk/<run>/prewalks/offer    master queryable: a worker's PrewalkSnapshot -> PrewalkAck
    demewalk/runs/<run>              master queryable: RunInfo, for discovery (get demewalk/runs/*)
    demewalk/workers/<worker-id>     liveliness token of one evaluating process

A run id or worker id is one key chunk (letters, digits and _ . : @ + = , -), and the chunks that name
the discovery and worker trees ("runs", "workers") are not valid run ids.
"""

from __future__ import annotations

import os
import re
import secrets
import socket

PREFIX = "demewalk"
RUNS = "runs"
WORKERS = "workers"
RESERVED = frozenset({RUNS, WORKERS})

_CHUNK = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.:@+=,\-]{0,199}")


class KeyExprError(ValueError):
    """An id that cannot be one chunk of a key expression."""


def check_id(value: str, what: str = "id") -> str:
    """Return value if it can be a single key chunk, else raise KeyExprError naming it."""
    if not _CHUNK.fullmatch(value):
        raise KeyExprError(
            f"{what} {value!r} is not a valid key chunk: use 1-200 letters, digits and _ . : @ + = , - "
            "(starting with a letter, digit or _)"
        )
    return value


def check_run_id(run_id: str) -> str:
    """Return run_id if it is a valid, non-reserved key chunk."""
    check_id(run_id, "run id")
    if run_id in RESERVED:
        raise KeyExprError(f"run id {run_id!r} is reserved (it names a key tree: {sorted(RESERVED)})")
    return run_id


def make_worker_id() -> str:
    """A fresh worker id, unique per process: host, pid and a random suffix."""
    host = re.sub(r"[^A-Za-z0-9_\-]", "-", socket.gethostname())[:60].strip("-.") or "host"
    return f"{host}-{os.getpid()}-{secrets.token_hex(3)}"


# -- per-run keys ----------------------------------------------------------------------------
def run_root(run_id: str) -> str:
    return f"{PREFIX}/{check_run_id(run_id)}"


def jobs(run_id: str) -> str:
    """Queryable on the master; workers pull job batches from it."""
    return f"{run_root(run_id)}/jobs"


def results(run_id: str) -> str:
    """Queryable on the master; workers deliver results to it and get an ack."""
    return f"{run_root(run_id)}/results"


def config(run_id: str, digest: str) -> str:
    """Queryable on the master serving the run's config with this digest."""
    return f"{run_root(run_id)}/config/{check_id(digest, 'config digest')}"


def status(run_id: str) -> str:
    """Queryable on the master answering JSON status."""
    return f"{run_root(run_id)}/status"


def history(run_id: str) -> str:
    """Queryable on the master answering per-generation statistics as JSON (parameter since=G)."""
    return f"{run_root(run_id)}/history"


def prewalks(run_id: str) -> str:
    """Queryable on the master; workers ask it for shared pre-walk snapshots."""
    return f"{run_root(run_id)}/prewalks"


def prewalk_offer(run_id: str) -> str:
    """Queryable on the master; workers offer it the pre-walk snapshots they computed."""
    return f"{run_root(run_id)}/prewalks/offer"


def best(run_id: str, deme: int) -> str:
    """The best genome of one deme."""
    if deme < 0:
        raise KeyExprError(f"deme {deme} is negative")
    return f"{run_root(run_id)}/best/{deme}"


def best_all(run_id: str) -> str:
    """What the master declares: the best genome of any deme."""
    return f"{run_root(run_id)}/best/*"


# -- discovery and liveliness -----------------------------------------------------------------
def run_info(run_id: str) -> str:
    """Queryable on the master announcing the run (RunInfo)."""
    return f"{PREFIX}/{RUNS}/{check_run_id(run_id)}"


def runs_all() -> str:
    """Get this to discover every run on the network."""
    return f"{PREFIX}/{RUNS}/*"


def worker_token(worker_id: str) -> str:
    """Liveliness token of one evaluating process."""
    return f"{PREFIX}/{WORKERS}/{check_id(worker_id, 'worker id')}"


def workers_all() -> str:
    """Liveliness subscription on every worker's token."""
    return f"{PREFIX}/{WORKERS}/*"


# -- parsing (None when the key is not of that form) -----------------------------------------
def _chunks(key: str) -> list[str]:
    return str(key).split("/")


def worker_of(key: str) -> str | None:
    """The worker id of a liveliness token key, or None."""
    c = _chunks(key)
    if len(c) == 3 and c[0] == PREFIX and c[1] == WORKERS and _CHUNK.fullmatch(c[2]):
        return c[2]
    return None


def run_of(key: str) -> str | None:
    """The run id of a per-run key (demewalk/<run>/...) or of a discovery key, or None."""
    c = _chunks(key)
    if len(c) < 2 or c[0] != PREFIX:
        return None
    run = c[2] if c[1] == RUNS and len(c) == 3 else c[1]
    return run if _CHUNK.fullmatch(run) and run not in RESERVED else None


def deme_of(key: str) -> int | None:
    """The deme number of a best-genome key, or None if that chunk is not a number."""
    c = _chunks(key)
    # ASCII only: str.isdigit() also holds for "²", which int() refuses.
    if len(c) == 4 and c[0] == PREFIX and c[2] == "best" and c[3].isascii() and c[3].isdigit():
        return int(c[3])
    return None
