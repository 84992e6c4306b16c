"""The options for resetting a trial's world to its condition's pre-walk snapshot, timed and checked.

Each option replaces World.restore_snapshot for one runner that plays the same sequence of trials
(demes, genome sizes and conditions mixed, so that falls leave contacts behind); its trials are
compared bit for bit with those of the reference, a world rebuilt from nothing and restored from
the .bullet file. Prints one line per option: ms per restore and identical trials, or the error.

    python bench/restore.py [--trials N]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from demewalk.common.config import RunConfig
from demewalk.worker.world import World
from tests.tick_cases import SCALES, as_record, genome

Restore = Callable[[World, Path], None]
_STATES: dict[str, int] = {}  # snapshot path -> in-memory saveState id of the same moment


def _extra(world: World, path: Path) -> None:
    """What restore_snapshot() restores besides the rigid bodies."""
    world._bodies_clean = False  # each option decides itself whether to rebuild
    world._forget_readings()
    world._lowering = None
    world._torques = np.zeros(12)
    extra = np.load(path.with_suffix(".npy"))
    world.time_s = float(extra[0])
    world._last_vel, world._accel, world._push_force = extra[1:4].copy(), extra[4:7].copy(), extra[7:10].copy()
    world._push_steps_left = int(extra[10])
    world.actuators.set_state(extra[11:])


def _drop_pairs(world: World) -> None:
    """Lift the robot far away and run collision detection, so that its contact pairs are removed."""
    world.client.resetBasePositionAndOrientation(world.robot, [0.0, 0.0, 50.0], [0.0, 0.0, 0.0, 1.0])
    world.client.performCollisionDetection()


OPTIONS: dict[str, Restore] = {
    "rebuild + file (before)": lambda w, p: (w.rebuild(), w.client.restoreState(fileName=str(p)), _extra(w, p)),
    "kept bodies + file (kept)": lambda w, p: (w.client.restoreState(fileName=str(p)), _extra(w, p)),
    "kept bodies + memory": lambda w, p: (w.client.restoreState(stateId=_STATES[str(p)]), _extra(w, p)),
    "rebuild + memory": lambda w, p: (w.rebuild(), w.client.restoreState(stateId=_STATES[str(p)]), _extra(w, p)),
    "kept bodies, pairs dropped + memory": lambda w, p: (_drop_pairs(w), w.client.restoreState(stateId=_STATES[str(p)]),
                                                         _extra(w, p)),
}


def _play(option: Restore, n_trials: int) -> tuple[list[dict[str, object]], float]:
    """The sequence's trial records and the mean wall time (s) of one restore under an option."""
    from demewalk.worker.trial import TrialRunner

    rng = np.random.default_rng(7)
    seq = [(int(rng.choice([101, 202, 303])), float(rng.choice(SCALES)), int(rng.integers(0, 19)))
           for _ in range(n_trials)]
    original_save = World.save_snapshot

    def save(world: World, path: str | Path) -> None:
        original_save(world, path)
        _STATES[str(path)] = world.client.saveState()

    with TrialRunner(RunConfig()) as runner:
        World.save_snapshot = save  # type: ignore[method-assign]
        try:
            for s in (101, 202, 303):
                runner.prewalk(s)
        finally:
            World.save_snapshot = original_save  # type: ignore[method-assign]
        runner.world.restore_snapshot = lambda p: option(runner.world, Path(p))  # type: ignore[method-assign]
        out = [as_record(runner.run_trial(genome(runner.layout, sc, seed=3), runner.tests[d], s)) for s, sc, d in seq]
        return out, runner.timing["restore_s"] / n_trials


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=40, help="trials per option (default 40)")
    args = ap.parse_args()
    reference: list[dict[str, object]] | None = None
    for name, option in OPTIONS.items():
        t = time.perf_counter()
        try:
            out, per = _play(option, args.trials)
        except Exception as err:  # an option the client refuses is a result, not a crash
            print(f"{name:38s} fails: {err}")
            continue
        if reference is None:
            reference = out
        same = sum(a == b for a, b in zip(reference, out, strict=True))
        print(f"{name:38s} {1e3 * per:6.2f} ms per restore   identical {same}/{len(out)}   "
              f"({time.perf_counter() - t:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
