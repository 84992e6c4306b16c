"""More evaluating processes than cores: evaluations per second of a restored run's next generation.

    .venv/bin/python bench/processes.py [--archive runs/ladder-r6.dwa] [--run ladder-r6]
        [--processes 2 6] [--order ABBA]

Restores the archive into a scratch file once per side and runs `demewalk run --processes P
--spot-check 0` to the end of the generation after the archived one, in the order given (ABBA:
2, 6, 6, 2, so that a drift in the machine's load falls on both sides). Each side's figure is the
measured generation's individuals over its wall time as the store has it (its population's
creation to its life cycle's commit); the histories of the sides are compared (they must be
equal). Ends with one JSON line: per side the rates, and the ratio of the second side's median to
the first's. Target (issue 26): 6 processes reach at least 0.95 of 2's on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def run_side(archive: Path, run: str, processes: int, workdir: Path, tag: str) -> tuple[float, int, Path]:
    """One side: (evaluations/s of the measured generation, that generation, the run's file)."""
    from demewalk.master.archive import describe_archive

    g = describe_archive(archive).generation
    db = workdir / f"{tag}.db"
    cmd = [sys.executable, "-m", "demewalk.master.cli", "run", "--db", str(db), "--from-archive", str(archive),
           "--run", run, "--generations", str(g + 2), "--spot-check", "0", "--processes", str(processes)]
    subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=True)
    from demewalk.master.store import Store

    with Store(db, create=False) as store:
        run_id = store.run_by_name(run).id
        (row,) = [r for r in store.generations(run_id) if r.generation == g + 1]
        n = row.n_individuals
    assert row.completed_at is not None
    # From its population's creation to its life cycle's commit: the generation's whole wall time.
    return n / (row.completed_at - row.created_at), g + 1, db


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--archive", type=Path, default=ROOT / "runs" / "ladder-r6.dwa")
    ap.add_argument("--run", default="ladder-r6")
    ap.add_argument("--processes", type=int, nargs=2, default=[2, 6], metavar=("A", "B"))
    ap.add_argument("--order", default="ABBA", help="the sides' order, a string of A and B")
    a = ap.parse_args()
    from tests.cluster_helpers import history

    rates: dict[str, list[float]] = {"A": [], "B": []}
    histories = []
    with tempfile.TemporaryDirectory(prefix="demewalk-processes-") as tmp:
        for i, side in enumerate(a.order):
            p = a.processes[0 if side == "A" else 1]
            rate, g, db = run_side(a.archive, a.run, p, Path(tmp), f"{i}-{side}")
            rates[side].append(rate)
            histories.append(history(db, a.run))
            print(f"{side} ({p} processes): generation {g}, {rate:.2f} evaluations/s", flush=True)
    same = all(h == histories[0] for h in histories)
    ratio = statistics.median(rates["B"]) / statistics.median(rates["A"])
    print(f"{a.processes[1]} over {a.processes[0]} processes: {ratio:.3f}; histories identical: {same}")
    print(json.dumps({"processes": a.processes, "order": a.order, "rates_a": rates["A"], "rates_b": rates["B"],
                      "ratio_b_over_a": round(ratio, 3), "histories_identical": same, "generation": g}))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
