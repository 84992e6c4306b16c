"""Two figures of a cluster on separate hosts (network namespaces, as tests/test_netns_cluster.py builds):

    sudo .venv/bin/python bench/netns_faults.py [--cuts 3] [--repeats 2] [--generations 4] [--delay 0.1]

* reissue: the time from pulling a worker's cable while it evaluates a job to the master issuing
  that job again, with a short job lease (3 s: the lease runs out first) and with the default one
  (120 s: the job comes back when the router has dropped the silent worker and its liveliness
  token is gone, i.e. at zenoh's link lease).
* loss: the wall time of a short run (first job submitted to last result) with clean links, with
  20 % packet loss each way on one worker's link, and on both; the slow-down is the ratio to clean.

The workers evaluate with the fake evaluator (tests/fake_eval.py) taking --delay s per job, so the
figures are of the transport. Ends with one JSON line of every figure. Needs root, ip, tc and nft.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.netns_helpers import Cluster, Hosts, unavailable, wait_for


def reissue_times(lease_s: float, cuts: int) -> list[tuple[float, str]]:
    """(seconds from a cut to the re-issue of the cut worker's job, which path re-issued it), per cut."""
    out = []
    with tempfile.TemporaryDirectory() as tmp, Hosts(["router", "master", "w1", "w2"]) as hosts:
        c = Cluster(hosts, Path(tmp), generations=1000, lease_s=lease_s)
        c.start_router()
        c.start_master()
        c.start_worker("w1", delay_s=1.0)
        c.start_worker("w2")
        for _ in range(cuts):
            n = c.count("leased", c.tag("w1"))
            wait_for(lambda n=n: c.master_alive() and c.count("leased", c.tag("w1")) > n, 120, "a lease to w1")
            hosts.cut("w1")
            t_cut = time.time()
            held: set[str] = set()
            for e in c.ev():
                if e.kind == "leased" and c.tag("w1") in e.worker:
                    held.add(e.job_id)
                elif e.kind == "accepted":
                    held.discard(e.job_id)
            if not held:  # w1 had just delivered: not a cut of a job in flight
                hosts.mend("w1")
                continue

            def reissued(held: set[str] = held, t_cut: float = t_cut) -> bool:
                return any(e.kind == "reissued" and e.job_id in held and e.t >= t_cut for e in c.ev())

            wait_for(reissued, lease_s + 60, "the re-issue")
            first = min((e for e in c.ev() if e.kind == "reissued" and e.job_id in held and e.t >= t_cut),
                        key=lambda e: e.t)
            out.append((first.t - t_cut, first.detail))
            hosts.mend("w1")
            t_mend = time.time()
            wait_for(lambda t=t_mend: c.count("accepted", c.tag("w1"), after=t) > 0, 120, "w1 back at work")
    return out


def run_time(lossy: tuple[str, ...], generations: int, delay_s: float) -> float:
    """Seconds from the first job submitted to the last result of a run with these links lossy."""
    with tempfile.TemporaryDirectory() as tmp, Hosts(["router", "master", "w1", "w2"]) as hosts:
        c = Cluster(hosts, Path(tmp), generations=generations)
        for h in lossy:
            hosts.lose(h, 20)
        c.start_router()
        c.start_master()
        c.start_worker("w1", delay_s=delay_s)
        c.start_worker("w2", delay_s=delay_s)
        c.finish(900)
        ev = c.ev()
        first = min(e.t for e in ev if e.kind == "submitted")
        last = max(e.t for e in ev if e.kind == "accepted")
        return last - first


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cuts", type=int, default=3, help="cuts per lease setting")
    ap.add_argument("--repeats", type=int, default=2, help="runs per loss setting")
    ap.add_argument("--generations", type=int, default=4, help="generations of each timed run (30 jobs each)")
    ap.add_argument("--delay", type=float, default=0.1, help="the fake evaluation's time per job (s)")
    args = ap.parse_args()
    why = unavailable()
    if why is not None:
        print(f"netns_faults: {why}", file=sys.stderr)
        return 2
    figures: dict[str, object] = {"delay_s": args.delay, "generations": args.generations}
    for lease in (3.0, 120.0):
        times = reissue_times(lease, args.cuts)
        print(f"lease {lease:g} s: cut to re-issue " + ", ".join(f"{t:.2f} s ({d})" for t, d in times), flush=True)
        figures[f"reissue_after_cut_s_lease_{lease:g}"] = [round(t, 3) for t, _ in times]
        figures[f"reissue_path_lease_{lease:g}"] = sorted({d for _, d in times})
    runs: dict[str, list[float]] = {}
    for name, lossy in (("clean", ()), ("w1_lossy", ("w1",)), ("both_lossy", ("w1", "w2"))):
        runs[name] = [run_time(lossy, args.generations, args.delay) for _ in range(args.repeats)]
        print(f"{name}: " + ", ".join(f"{t:.2f} s" for t in runs[name]), flush=True)
    clean = statistics.median(runs["clean"])
    for name, ts in runs.items():
        figures[f"run_s_{name}"] = [round(t, 3) for t in ts]
        figures[f"slowdown_{name}"] = round(statistics.median(ts) / clean, 3)
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
