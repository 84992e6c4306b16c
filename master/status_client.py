"""The client side of a master's queryables: run discovery, status and best genomes.

`demewalk status` and `demewalk best` are these functions; any Zenoh client can do the same with a
plain get on the keys of common/keys.py (the status is JSON, the best genome msgpack).
"""

from __future__ import annotations

import json
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import zenoh

from demewalk.common import keys, wire
from demewalk.common.protocol import BestGenome, HistoryReport, RunInfo, StatusReport
from demewalk.common.wire import WireError

log = logging.getLogger(__name__)

class QueryError(RuntimeError):
    """A query that got no usable reply."""


def _one_reply(session: zenoh.Session, key: str, timeout_s: float) -> bytes:
    errors: list[str] = []
    for r in session.get(key, timeout=timeout_s):
        if r.ok is not None:
            return bytes(r.ok.payload.to_bytes())
        errors.append(r.err.payload.to_bytes().decode(errors="replace"))
    raise QueryError(f"{key}: " + ("; ".join(errors) if errors else "no master answered"))


def list_runs(session: zenoh.Session, timeout_s: float = 3.0) -> list[RunInfo]:
    """Every run a master announces, by run id."""
    runs: dict[str, RunInfo] = {}
    for r in session.get(keys.runs_all(), timeout=timeout_s):
        if r.ok is None:
            continue
        try:
            info = wire.decode(r.ok.payload, RunInfo)
        except WireError as err:
            log.warning("ignored a run announcement: %s", err)
            continue
        runs[info.run_id] = info
    return [runs[k] for k in sorted(runs)]


def fetch_status(session: zenoh.Session, run_id: str, timeout_s: float = 5.0) -> StatusReport:
    """The run's StatusReport (QueryError if no master answers)."""
    return StatusReport.model_validate_json(_one_reply(session, keys.status(run_id), timeout_s))


def fetch_history(session: zenoh.Session, run_id: str, since: int = 0, timeout_s: float = 5.0) -> HistoryReport:
    """The run's completed generations from `since` on, one page (QueryError if no master answers)."""
    return HistoryReport.model_validate_json(
        _one_reply(session, f"{keys.history(run_id)}?since={int(since)}", timeout_s))


def fetch_best(session: zenoh.Session, run_id: str, deme: int, timeout_s: float = 5.0) -> BestGenome:
    """The best genome of a deme (QueryError if there is none or no master answers)."""
    return wire.decode(_one_reply(session, keys.best(run_id, deme), timeout_s), BestGenome)


def format_status(rep: StatusReport) -> str:
    """A status report as a few lines of text."""

    def num(x: float | None) -> str:
        return f"{'-':>9}" if x is None else f"{x:9.3f}"

    lines = [
        f"run {rep.run_id}  config {rep.config_digest[:12]}  generation {rep.generation}  "
        f"highest deme {'-' if rep.highest_deme is None else rep.highest_deme}",
        f"workers {rep.workers_alive}  evals/s {rep.evals_per_s:.2f}  jobs {rep.jobs_done}/{rep.jobs_total} "
        f"done, {rep.jobs_in_flight} in flight, {rep.jobs_queued} queued, {rep.reissued_total} re-issued",
    ]
    if rep.spot_fraction > 0:
        lines.append(f"spot checks at {rep.spot_fraction:g}: {rep.spot_checked} compared, {rep.spot_mismatches} "
                     f"mismatched, {rep.spot_unchecked} unchecked")
        if rep.spot_mismatch_workers:
            lines.append(f"  workers in mismatches: {', '.join(rep.spot_mismatch_workers)}")
    if rep.demes:
        lines.append(" deme  occupancy  threshold       best       mean")
        for d in rep.demes:
            lines.append(f"{d.deme:5d}  {d.occupancy:9d}  {num(d.threshold)}  {num(d.best)}  {num(d.mean)}")
    return "\n".join(lines)


def format_runs(reps: Sequence[StatusReport]) -> str:
    """Several runs' status side by side, a line each: generation, highest deme invaded, the best
    score in the highest occupied deme (which deme, in parentheses), evaluations per second, the
    workers alive (a pool the runs share, so each run sees all of them), and its jobs."""
    lines = [f"{'run':<20} {'generation':>10} {'highest':>7} {'best (deme)':>14} {'evals/s':>8} {'workers':>7} "
             f"{'jobs done':>11} {'in flight':>9} {'queued':>6}"]
    for r in reps:
        top = max(r.demes, key=lambda d: d.deme) if r.demes else None
        best = "-" if top is None or top.best is None else f"{top.best:.3f} ({top.deme})"
        highest = "-" if r.highest_deme is None else str(r.highest_deme)
        lines.append(f"{r.run_id:<20} {r.generation:>10d} {highest:>7} {best:>14} {r.evals_per_s:>8.2f} "
                     f"{r.workers_alive:>7d} {f'{r.jobs_done}/{r.jobs_total}':>11} {r.jobs_in_flight:>9d} "
                     f"{r.jobs_queued:>6d}")
    return "\n".join(lines)


def _resolve_runs(session: zenoh.Session, run_id: str | None) -> list[str]:
    """The runs to show: the one named, else every run on the network (QueryError if none)."""
    if run_id:
        return [run_id]
    runs = list_runs(session)
    if not runs:
        raise QueryError("no run found on the network; is a master running there?")
    return [r.run_id for r in runs]


def _fetch_all(session: zenoh.Session, runs: Sequence[str]) -> list[StatusReport]:
    """The status of each run; of several, a run gone since it was found (its budget reached) is
    left out; QueryError when none answers."""
    reps, errors = [], []
    for run in runs:
        try:
            reps.append(fetch_status(session, run))
        except QueryError as err:
            errors.append(err)
    if errors and (len(runs) == 1 or not reps):
        raise errors[0]
    return reps


def _resolve_run(session: zenoh.Session, run_id: str | None) -> str:
    if run_id:
        return run_id
    runs = list_runs(session)
    if len(runs) != 1:
        found = ", ".join(r.run_id for r in runs) or "none"
        raise QueryError(f"give --run: {len(runs)} runs found ({found})")
    return runs[0].run_id


def status_main(
    connect: Sequence[str], run_id: str | None = None, as_json: bool = False, watch_s: float = 0.0,
    config_file: str | Path | None = None,
) -> int:
    """`demewalk status`: print the status of run_id, or of the network's only run, or of its runs
    side by side (format_runs; with as_json a JSON list), every watch_s seconds if > 0, until Ctrl-C."""
    from demewalk.common.zconf import DEFAULT_CONNECT, make_config

    endpoints = list(connect) or ([] if config_file else list(DEFAULT_CONNECT))
    with zenoh.open(make_config("client", connect=endpoints, config_file=config_file)) as s:
        try:
            while True:
                # found again each time: a campaign's runs leave the network as they reach their budgets
                reps = _fetch_all(s, _resolve_runs(s, run_id))
                if len(reps) == 1:
                    print(reps[0].model_dump_json() if as_json else format_status(reps[0]), flush=True)
                elif as_json:
                    print(json.dumps([r.model_dump(mode="json") for r in reps]), flush=True)
                else:
                    print(format_runs(reps), flush=True)
                if watch_s <= 0:
                    return 0
                time.sleep(watch_s)  # the watch period, not synchronisation
        except QueryError as err:
            print(f"demewalk status: {err}", file=sys.stderr)
            return 1


def best_main(
    connect: Sequence[str], deme: int, out: str | Path, run_id: str | None = None,
    config_file: str | Path | None = None,
) -> int:
    """`demewalk best`: write a deme's best genome (raw float32 bytes; .npy if out ends so)."""
    from demewalk.common.zconf import DEFAULT_CONNECT, make_config

    endpoints = list(connect) or ([] if config_file else list(DEFAULT_CONNECT))
    with zenoh.open(make_config("client", connect=endpoints, config_file=config_file)) as s:
        try:
            best = fetch_best(s, _resolve_run(s, run_id), deme)
        except QueryError as err:
            print(f"demewalk best: {err}", file=sys.stderr)
            return 1
    path = Path(out)
    if path.suffix == ".npy":
        import numpy as np

        np.save(path, np.frombuffer(best.genome, dtype="<f4"))
    else:
        path.write_bytes(best.genome)
    print(json.dumps({"run_id": best.run_id, "deme": best.deme, "generation": best.generation,
                      "score": best.score, "individual": best.individual, "out": str(path)}))
    return 0


# -- dispatch capacity --------------------------------------------------------------------------
