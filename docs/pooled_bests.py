"""Pooled whole-test survival of a deme's stored bests over a span of generations, on held-out conditions.

Each sampled generation's best meets the same held-out conditions on its deme's test; the pooled
share is how robust the deme's bests are as a whole, which no choice among them has biased.
`--set` replaces config fields of every best (for example a trial protocol they were not evolved
under). Used for the figures of docs/results.md, "The pushes capped at 13.5 N s":

    python docs/pooled_bests.py DB --since 620 --until 664 --every 4 --conditions 40 \\
        [--set trial.push_impulse_max_n_s=13.5]
"""

from __future__ import annotations

import argparse
import dataclasses

from demewalk.common.config import apply_overrides
from demewalk.master.export import open_store, pick_best, pick_run
from demewalk.master.selection import DEFAULT_SEED, selection_seeds, try_candidates


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("db", help="the run's SQLite database (a copy, if the run is live)")
    ap.add_argument("--run", default=None, help="run name inside the file (default: its first run)")
    ap.add_argument("--deme", type=int, default=18)
    ap.add_argument("--since", type=int, required=True, help="first generation")
    ap.add_argument("--until", type=int, required=True, help="last generation")
    ap.add_argument("--every", type=int, default=1, help="sample every this many generations")
    ap.add_argument("--conditions", type=int, default=40)
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED, help="held-out conditions' seed (default 777)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config field to replace in every best's config (repeatable)")
    ap.add_argument("--processes", type=int, default=2)
    args = ap.parse_args()

    store = open_store(args.db)
    run = pick_run(store, args.run)
    bests = [pick_best(store, run, args.deme, g) for g in range(args.since, args.until + 1, args.every)]
    bests = [dataclasses.replace(b, config=apply_overrides(b.config, args.set)) for b in bests]
    outcomes = try_candidates(bests, selection_seeds(args.conditions, args.seed), args.processes)
    for o in outcomes:
        print(f"generation {o.generation}: survived {o.n_survived} of {len(o.times_s)}, "
              f"mean {o.mean_time_s:.2f} s of {o.test_length_s:.1f} s")
    survived, trials = sum(o.n_survived for o in outcomes), sum(len(o.times_s) for o in outcomes)
    print(f"pooled: {survived} of {trials} ({survived / trials:.0%}) over {len(outcomes)} bests; "
          f"range {min(o.n_survived for o in outcomes)}-{max(o.n_survived for o in outcomes)} "
          f"of {args.conditions}")


if __name__ == "__main__":
    main()
