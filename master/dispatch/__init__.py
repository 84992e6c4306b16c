"""Job dispatch over Zenoh: the master's end of the protocol, behind the engine's evaluate_batch.

`Dispatcher(session, run_id, cfg, lease_s)` declares the run's queryables (keys in common/keys.py):

* jobs: a worker sends JobRequest{worker_id, capacity, wait_s} and gets a JobBatch of at most
  `capacity` jobs, each leased to it. With none waiting the request is parked up to wait_s (a long
  poll), so a worker gets work the moment the engine submits it. Workers pull, so work spreads by
  itself to whoever is free, and a job is with one worker at a time in normal operation.
* results: a ResultBatch is answered with a ResultAck (status per job id). The first valid result of
  a job wins; later copies are acked "duplicate" and dropped. The worker retries until acked.
* leases: a leased job is issued again (at the front of the queue) when its worker's liveliness
  token goes (a kill: seen within milliseconds) or when lease_s passes (a hung worker).
* config/<digest>, runs/<run>: the run's canonical config (ConfigReply) and its RunInfo.
* status: a plain `get demewalk/<run>/status` answers JSON (application/json), the StatusReport of
  common/protocol.py: {"protocol", "generation", "demes": [{"deme", "occupancy", "threshold",
  "best", "mean"}], "highest_deme", "run_id", "config_digest", "workers_alive", "workers": [ids],
  "evals_per_s", "jobs_total", "jobs_done", "jobs_queued", "jobs_in_flight", "reissued_total",
  "time"}; the engine's part comes from `status_fn`.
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

    book.py    JobBook: the queue, leases, re-issue, acknowledgements, first result wins; plain code
    server.py  Dispatcher: the book and the queryables above over one Zenoh session, its two threads
    status.py  StatusBoard: the engine's latest status, for the status queryable
    bench.py   measure_dispatch_jobs_per_s: dispatch capacity with no-op workers (benchmarks only)
"""

from master.dispatch.bench import measure_dispatch_jobs_per_s
from master.dispatch.book import Batch, DispatchEvent, DispatchStats, JobBook, JobFailedError
from master.dispatch.server import Dispatcher
from master.dispatch.status import StatusBoard

__all__ = [
    "Batch",
    "DispatchEvent",
    "DispatchStats",
    "Dispatcher",
    "JobBook",
    "JobFailedError",
    "StatusBoard",
    "measure_dispatch_jobs_per_s",
]
