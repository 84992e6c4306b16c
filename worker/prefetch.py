"""How many jobs an evaluating process holds beyond the one it evaluates: its prefetch.

worker/job_loop.WorkerLoop sends its next pull as an evaluation starts; the jobs it then holds
must outlast that pull's round trip, so their number follows the process's measured speed.
"""

from __future__ import annotations

import math

#: A pull for the next jobs goes out when an evaluation starts; the held jobs must last at least this
#: long (s) so that its reply is in before they run out. A get over loopback, Python at both ends,
#: took 0.09-2.7 ms on the project's machine under load: 50 ms leaves room for a LAN, costs a slow
#: evaluation nothing (it holds one job) and lets a fast one hold enough to keep the pull rate down.
COVER_S = 0.05
#: The most jobs a process holds beyond the one it evaluates (the master grants up to its max_batch).
MAX_PREFETCH = 255
#: Weight of the newest evaluation's wall time in the running mean that sizes the prefetch.
SPEED_WEIGHT = 0.2


def prefetch_for(eval_s: float | None, cover_s: float = COVER_S, most: int = MAX_PREFETCH) -> int:
    """Jobs to hold beyond the one being evaluated, for evaluations of eval_s seconds each.

    Enough that the held jobs last cover_s (the time a pull needs to come back), and never fewer
    than one, so the next job is at hand when the current one ends; one before any evaluation is
    timed. Holding no more than that keeps a job's wait behind others short against its lease, and
    leaves the jobs still queued to whichever worker is free.
    """
    if eval_s is None or not math.isfinite(eval_s):
        return 1
    return max(1, min(most, math.ceil(cover_s / max(eval_s, 1e-6))))


class EvalSpeed:
    """Running mean (s) of this process's evaluation wall times (the evaluator's call only)."""

    def __init__(self) -> None:
        self.eval_s: float | None = None

    def note(self, seconds: float) -> None:
        self.eval_s = seconds if self.eval_s is None else self.eval_s + SPEED_WEIGHT * (seconds - self.eval_s)
