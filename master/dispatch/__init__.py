"""Job dispatch over Zenoh: the master's end of the protocol, behind the engine's evaluate_batch.

`Dispatcher(session, run_id, cfg, lease_s)` declares the run's queryables (keys in common/keys.py):

* jobs: a worker sends JobRequest{worker_id, capacity, wait_s, results, failures, prewalks} and gets
  a JobBatch of at most `capacity` jobs, each leased to it. With none waiting the request is parked
  up to wait_s (a long poll), so a worker gets work the moment the engine submits it; a batch that
  comes then is shared out, each parked request taking at most its fair share. Workers pull, so work
  spreads by itself to whoever is free, and a job is with one worker at a time in normal operation.
  The outcomes a request carries are taken as it arrives, as a ResultBatch's would be, and acked in
  the JobBatch (`acks`); with `prewalks`, the JobBatch carries the snapshots the master holds of its
  jobs' trial seeds that this worker was not sent, claimed or offered before (shared pre-walks).
  Each query costs the dispatcher's thread a reply and a drop, so a job costs about one and a half
  queries at scale (its pull, and now and then a pre-walk or result query of its own).
* results: a ResultBatch is answered with a ResultAck (status per job id). The first valid result of
  a job wins; later copies are acked "duplicate" and dropped. The worker retries until acked.
* leases: a leased job is issued again (at the front of the queue) when its worker's liveliness
  token goes (a kill: seen within milliseconds) or when lease_s passes (a hung worker).
* spot checks (`spot_fraction` > 0, `on_mismatch` "warn" or "stop"): a fixed share of the jobs,
  chosen by run and job id alone, is evaluated by a second worker and the two results compared
  bit for bit before either reaches the engine; the rules are in book.py.
* config/<digest>, runs/<run>: the run's canonical config (ConfigReply) and its RunInfo.
* status: a plain `get demewalk/<run>/status` answers JSON (application/json), the StatusReport of
  common/protocol.py: {"protocol", "generation", "demes": [{"deme", "occupancy", "threshold",
  "best", "mean"}], "highest_deme", "run_id", "config_digest", "workers_alive", "workers": [ids],
  "evals_per_s", "jobs_total", "jobs_done", "jobs_queued", "jobs_in_flight", "reissued_total",
  "spot_fraction", "spot_checked", "spot_mismatches", "spot_unchecked", "spot_mismatch_workers",
  "time"}; the engine's part comes from `status_fn`. The spot fields: the fraction of jobs
  spot-checked (0: off), how many jobs had their two results compared, how many of those differed,
  how many chosen jobs went unchecked for want of a second worker, and the ids of the workers on
  either side of any mismatch (sorted; with two workers the odd one cannot be told, so both).
* best/<deme>: BestGenome (msgpack) from `best_fn(deme)`.
* history: a plain `get demewalk/<run>/history?since=G` answers JSON, the HistoryReport of
  common/protocol.py from `history_fn(G)`: {"protocol", "run_id", "since", "generations":
  [{"generation", "evaluations", "demes": [{"deme", "occupancy", "threshold", "best", "mean"}]}],
  "invasions": [{"deme", "generation", "score", "evaluations"}], "next_since"}: the completed
  generations from G on (at most HISTORY_PAGE; next_since, when not null, is where the rest starts).


One dispatcher thread owns all job state; zenoh callbacks only enqueue (a blocking callback stalls
other keys, zenoh.md (g)). The dispatcher moves bytes: it never changes a job or a result, so the
run's outcome does not depend on it. Bad input (malformed bytes, another protocol version, unknown
job or run) is logged and dropped with an error reply; it never stops the dispatcher.

The package (callers import from `master.dispatch` alone):

    book.py    JobBook: the queue, leases, re-issue, acknowledgements, first result wins, spot checks;
               plain code
    spot.py    which jobs are spot-checked, and where two results of a job differ (pure functions)
    server.py  Dispatcher: the book and the queryables above over one Zenoh session, its two threads
    status.py  StatusBoard: the engine's latest status, for the status queryable
    bench.py   measure_dispatch_jobs_per_s: dispatch capacity with no-op workers (benchmarks only)
"""

from demewalk.master.dispatch.bench import measure_dispatch_jobs_per_s
from demewalk.master.dispatch.book import (
    Batch,
    DispatchEvent,
    DispatchStats,
    JobBook,
    JobFailedError,
    SpotCheckMismatch,
)
from demewalk.master.dispatch.options import DispatchOptions
from demewalk.master.dispatch.server import Dispatcher
from demewalk.master.dispatch.split import TRIAL_JOB_MODES, TrialJobs
from demewalk.master.dispatch.spot import POLICIES, MismatchPolicy, check_fraction
from demewalk.master.dispatch.status import StatusBoard

__all__ = [
    "POLICIES",
    "TRIAL_JOB_MODES",
    "Batch",
    "DispatchEvent",
    "DispatchOptions",
    "DispatchStats",
    "Dispatcher",
    "JobBook",
    "JobFailedError",
    "MismatchPolicy",
    "SpotCheckMismatch",
    "StatusBoard",
    "TrialJobs",
    "check_fraction",
    "measure_dispatch_jobs_per_s",
]
