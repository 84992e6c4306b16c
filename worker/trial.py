"""One trial of the walking task (paper 2.4) and the worker's evaluate() of a job.

A trial: the robot is placed just above the ground and lowered on a crane, the pre-evolved balancer
holds it, a random horizontal impulse hits it while it balances, its stance width is varied; then
the walk begins under the 22 networks and, for the longest tests, control returns to the balancer.

The phase before the walk does not depend on the genome. It ends with a snapshot written to a
.bullet file, and the walk always starts from a world restored from that file (World.restore_snapshot:
bit for bit a world rebuilt from nothing); the cache keeps the file per trial condition, so the
cached and uncached paths are the same computation (and a test holds them to identical scores).

With shared pre-walks (worker/shared_prewalks.py, the master's rules in master/dispatch/prewalks.py)
a job's snapshots come from the run's master when another worker has computed them, and the ones
computed here are offered to it: the snapshot's bytes are the same wherever they were made, so the
walk from them is too.

The walk's control tick runs in compiled code when nothing needs Python between ticks
(worker/native_binding.NativeTick: a whole trial in one call); the loop in run_trial() is the reference
it reproduces bit for bit, and runs with an on_tick hook, in a GUI, or without a trusted C API.

Why one module of this length: it is one class, TrialRunner, whose parts share its world and its
pre-walk cache (the snapshot files, the shared snapshots, the condition retried after a fall before
the walk), and one trial's story reads top to bottom in run_trial. What stands apart, the trial's
randomised conditions, is worker/conditions.py.
"""

from __future__ import annotations

import logging
import tempfile
import time
import zlib
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt

import demewalk.worker.bullet  # noqa: F401  (first: PyBullet's banner stays off the screen)
from demewalk.common.config import RunConfig
from demewalk.common.deme_tests import DemeTest, ladder
from demewalk.common.genome import GenomeLayout
from demewalk.common.messages import EvalJob, EvalResult, TrialResult, mean_score
from demewalk.common.networks import TOPOLOGY_NAMES
from demewalk.common.protocol import PrewalkSnapshot, snapshot_digest
from demewalk.common.robot import joints_to_actuators
from demewalk.common.schedule import BALANCE, Schedule
from demewalk.common.trajectories import SuggestedWalk
from demewalk.worker.conditions import TrialCondition, noise_seed, push, set_condition, trial_condition
from demewalk.worker.controller import Controller, load_balancer
from demewalk.worker.native_binding import NativeTick, WalkOutcome
from demewalk.worker.native_loop import (
    MAX_PARTS,
    PF_T,
    PF_WEIGHTS,
    PI_NPARTS,
    PI_PARTS,
    PI_ROW,
    W_FELL,
    W_HANDOFF,
)
from demewalk.worker.scoring import ScoreAccumulator
from demewalk.worker.shared_prewalks import PrewalkShare, gather
from demewalk.worker.world import Measurement, World

log = logging.getLogger(__name__)

Vec = npt.NDArray[np.float64]

TickHook = Callable[[float, Measurement, Controller], None]

#: A condition under which the balancer lets the robot fall before the walk tests no genome, and with
#: common random numbers it would zero one trial of a whole deme. Such a condition is replaced by
#: the seed's next one (genome-independent, so deterministic); after this many, the trial counts 0.
PREWALK_ATTEMPTS = 8

#: Pre-walk snapshots kept per runner beyond the run's condition pool: enough for every deme alive
#: in a generation (about 4 x 5) under common random numbers.
PREWALK_CACHE_SIZE = 64

#: The snapshot is taken this long (s) before the walk starts, ahead of the first cross-fade.
PREWALK_MARGIN_S = 0.05

@dataclass(frozen=True, slots=True)
class Prewalk:
    """The saved end of a trial's genome-independent phase."""

    snapshot: Path
    fell: bool  # every attempt fell before the walk
    walk_start_abs_s: float
    cond: TrialCondition


class TrialRunner:
    """Runs trials in one world, reused between them; caches the pre-walk phase per condition."""

    def __init__(self, cfg: RunConfig, cache_dir: str | Path | None = None, gui: bool = False) -> None:
        self.cfg = cfg
        self.layout = GenomeLayout.from_config(cfg.trajectory, cfg.network)
        self.tests = ladder(cfg)
        self.balancer = load_balancer(cfg)
        self.world = World(cfg.world, cfg.pneumatics, gui=gui)
        self._tmp = tempfile.TemporaryDirectory(prefix="demewalk-prewalk-")
        self.cache_dir = Path(cache_dir) if cache_dir else Path(self._tmp.name)
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        # Without a pool, conditions change every generation, so the cache keeps the most recent ones
        # only and deletes the files of those it forgets; with one, it keeps the whole pool.
        self._cache: OrderedDict[int, Prewalk] = OrderedDict()
        self.cache_size = PREWALK_CACHE_SIZE + cfg.evolution.condition_pool_size
        self._walks: dict[float, SuggestedWalk] = {}
        self.schedule = Schedule(cfg.trajectory)
        self.prewalk_sims = 0
        #: Wall time (s) spent per phase, for benchmarks: the pre-walk simulation, the restore from
        #: its snapshot, and the walk itself (the deme's test).
        self.timing = {"prewalk_s": 0.0, "restore_s": 0.0, "walk_s": 0.0}
        #: Whether a trial's walk may run its whole control tick in compiled code when nothing needs
        #: Python between ticks (no on_tick hook, a trusted C API); False keeps the Python tick. Both
        #: give bit-identical results.
        self.native_tick = True
        self._tick: NativeTick | Literal[False] | None = None
        self._plans: dict[tuple[float, int, int], tuple[npt.NDArray[np.int64], Vec] | None] = {}
        #: Walks that started in the compiled tick (it may have handed over to Python later on).
        self.native_walks = 0
        #: Of those, the walks the compiled tick took to their end or their fall with no hand-over:
        #: tests tell a tick that really ran from one that handed over at once.
        self.native_whole_walks = 0
        self._digest = cfg.digest()
        #: Shared pre-walks (share_prewalks); None: every pre-walk is computed here.
        self.share: PrewalkShare | None = None
        #: Snapshots taken from the share, and those refused (damaged, or not this condition's).
        self.shared_used = 0
        self.shared_refused = 0

    def close(self) -> None:
        self.world.close()
        self._tmp.cleanup()

    def __enter__(self) -> TrialRunner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _controller(self, genome: npt.NDArray[np.float32], width_offset_m: float) -> Controller:
        """A controller for this genome, reusing the walk of this stance width."""
        walk = self._walks.get(width_offset_m)
        if walk is None:
            if len(self._walks) > self.cache_size:  # conditions may change every generation
                self._walks.clear()
            walk = self._walks[width_offset_m] = SuggestedWalk(self.cfg.trajectory, width_offset_m=width_offset_m)
        return Controller(self.cfg, genome, self.layout, self.balancer, width_offset_m, walk=walk,
                          schedule=self.schedule)

    # -- the genome-independent phase ---------------------------------------------------------
    def prewalk(self, seed: int, use_cache: bool = True) -> Prewalk:
        """The genome-independent phase of the trial with this seed, ending in a snapshot file.

        Conditions in which the robot falls before the walk are replaced (PREWALK_ATTEMPTS).
        """
        if use_cache and seed in self._cache:
            self._cache.move_to_end(seed)
            return self._cache[seed]
        t_start = time.perf_counter()
        for attempt in range(PREWALK_ATTEMPTS):
            cond = trial_condition(self.cfg, seed, attempt)
            fell = self._simulate_prewalk(cond)
            if not fell:
                break
        path = self._snapshot_path(seed, use_cache)
        self.world.save_snapshot(path)
        pre = Prewalk(path, fell, self.cfg.trial.walk_start_s, cond)
        if use_cache:
            self._remember(seed, pre)
        self.timing["prewalk_s"] += time.perf_counter() - t_start
        return pre

    def _snapshot_path(self, seed: int, use_cache: bool) -> Path:
        return self.cache_dir / f"prewalk-{seed}-{'c' if use_cache else 'u'}.bullet"

    def _remember(self, seed: int, pre: Prewalk) -> None:
        self._cache[seed] = pre
        while len(self._cache) > self.cache_size:
            _, old = self._cache.popitem(last=False)
            old.snapshot.unlink(missing_ok=True)
            old.snapshot.with_suffix(".npy").unlink(missing_ok=True)

    # -- shared pre-walks ---------------------------------------------------------------------
    def share_prewalks(self, share: PrewalkShare | None) -> None:
        """Get pre-walks from `share` and offer it those computed here (None: compute every one here)."""
        self.share = share

    def snapshot(self, seed: int) -> PrewalkSnapshot:
        """The cached pre-walk of this seed as a message (computing it first if need be)."""
        pre = self.prewalk(seed)
        bullet = pre.snapshot.read_bytes()
        extra = pre.snapshot.with_suffix(".npy").read_bytes()
        robot = self.cfg.world.urdf_sha256
        return PrewalkSnapshot(
            run_id="-", config_digest=self._digest, robot_sha256=robot, seed=seed, attempt=pre.cond.attempt,
            fell=pre.fell, bullet_z=zlib.compress(bullet, 6), extra=extra,
            digest=snapshot_digest(self._digest, robot, seed, pre.cond.attempt, pre.fell, bullet, extra),
        )

    def install(self, snap: PrewalkSnapshot) -> bool:
        """Cache a pre-walk computed elsewhere; False (and nothing kept) when it is not one of this
        config and robot or its bytes do not match its digest."""
        try:
            bullet = snap.check(self._digest, self.cfg.world.urdf_sha256)
            cond = trial_condition(self.cfg, snap.seed, snap.attempt)
            if snap.attempt >= PREWALK_ATTEMPTS:
                raise ValueError(f"pre-walk of seed {snap.seed} claims attempt {snap.attempt}")
        except ValueError as err:
            self.shared_refused += 1
            log.warning("refused a shared pre-walk: %s; computing it here", err)
            return False
        path = self._snapshot_path(snap.seed, True)
        path.write_bytes(bullet)
        path.with_suffix(".npy").write_bytes(snap.extra)
        self._remember(snap.seed, Prewalk(path, snap.fell, self.cfg.trial.walk_start_s, cond))
        self.shared_used += 1
        return True

    def gather(self, seeds: Sequence[int]) -> None:
        """Have the pre-walks of these seeds cached before their trials, from the share where it can
        (worker/shared_prewalks.gather); what is still missing, the trials compute here."""
        if self.share is not None:
            gather(self.share, self._digest, seeds, have=self._cache.__contains__, install=self.install,
                   make=self.snapshot)

    def precompute(self, seeds: Sequence[int]) -> None:
        """Compute (or take from the cache) these seeds' pre-walks and offer them to the share."""
        for seed in seeds:
            snap = self.snapshot(seed)
            if self.share is not None:
                self.share.offer(snap)

    def _simulate_prewalk(self, cond: TrialCondition) -> bool:
        """Lower, balance and push under one condition; True if the robot fell before the walk."""
        cfg, world = self.cfg, self.world
        ctrl = self._controller(self.layout.zeros(), cond.width_offset_m)
        set_condition(world, cond)
        world.rebuild()
        world.seed_noise(noise_seed(cond.seed, cond.attempt, 1))
        world.place(ctrl.walk.joints(-1.0), height_m=cfg.trial.drop_height_m)
        world.set_command(joints_to_actuators(ctrl.walk.joints(-1.0)))
        world.lower(cfg.trial.lower_speed_m_s, cfg.trial.release_s)
        walk_start = cfg.trial.walk_start_s
        dt = cfg.world.control_dt_s
        n_ticks = round((walk_start - PREWALK_MARGIN_S) / dt)
        push_tick = round(cfg.trial.push_time_s / dt)
        fell = False
        for i in range(n_ticks):
            if i == push_tick:
                push(world, cfg, cond)
            m = world.measure()
            if m.fallen and not world.lowering:
                fell = True
                break
            world.set_command(ctrl.command(i * dt - walk_start, m.inputs, inhibit=False))
            world.step_control()
        self.prewalk_sims += 1
        if world.lowering:
            raise RuntimeError("the robot still hangs on the crane when the walk should start")
        return fell

    # -- one trial ----------------------------------------------------------------------------
    def run_trial(
        self,
        genome: npt.NDArray[np.float32],
        test: DemeTest,
        seed: int,
        use_cache: bool = True,
        on_tick: TickHook | None = None,
    ) -> TrialResult:
        """One trial of a genome on a deme test from the condition of this seed.

        on_tick, if given, is called at every control tick from the walk's start with
        (walk time s, the measurement, the controller); renderers use it, scoring does not.
        """
        cfg, world = self.cfg, self.world
        pre = self.prewalk(seed, use_cache=use_cache and cfg.trial.prewalk_cache)
        cond = pre.cond
        score = ScoreAccumulator(cfg.score)
        if pre.fell:
            terms, total = score.finish(0.0)
            return TrialResult(seed=seed, condition=cond.attempt, time_survived_s=0.0, test_length_s=test.end_s,
                               fell=True, diverged=False, terms=terms, total=total)
        t0 = time.perf_counter()
        set_condition(world, cond)
        world.restore_snapshot(pre.snapshot)
        world.seed_noise(noise_seed(seed, cond.attempt, 2))
        ctrl = self._controller(genome, cond.width_offset_m)
        t1 = time.perf_counter()
        dt = cfg.world.control_dt_s
        start_abs = world.time_s
        n_ticks = round((pre.walk_start_abs_s + test.end_s - start_abs) / dt)
        first_walk_tick = round((pre.walk_start_abs_s - start_abs) / dt)
        com0: Vec | None = None
        survived, fell, diverged = test.end_s, False, False
        # The compiled tick runs the same loop (worker/native_loop.py); it hands over to the loop
        # below at its tick if it cannot go on, and a hook or a missing C API keeps all of it here.
        first = 0
        walked = self._walk_native(ctrl, genome, test, first_walk_tick, n_ticks) if on_tick is None else None
        if walked is not None:
            self.native_walks += 1
            if walked.status != W_HANDOFF:
                self.native_whole_walks += 1
            plan = self._plans[(test.control_end_s, first_walk_tick, n_ticks)]
            assert plan is not None
            score.load(walked.sums, int(np.count_nonzero(plan[1][:walked.tick, PF_T] >= -1e-9)))
            com0 = walked.com0 if walked.have_com0 else None
            first = walked.tick if walked.status == W_HANDOFF else n_ticks + 1
            if walked.status == W_FELL:
                t = (walked.tick - first_walk_tick) * dt
                survived, fell, diverged = max(0.0, t), True, walked.diverged
        for i in range(first, n_ticks + 1):
            t = (i - first_walk_tick) * dt
            m = world.measure()
            if t >= -1e-9:
                if on_tick is not None:
                    on_tick(t, m, ctrl)
                if com0 is None:
                    com0 = m.com - ctrl.walk.com(0.0)
                if m.fallen:
                    survived, fell, diverged = max(0.0, t), True, m.diverged
                    break
                if i == n_ticks:
                    break
                score.add_tick(m.torso_rpy, m.com, com0, ctrl.walk.com(t), m.torso_pos, m.feet_centre, m.q,
                               ctrl.walk.joints(t))
            world.set_command(ctrl.command(t, m.inputs, inhibit=t >= test.control_end_s - 1e-9))
            world.step_control()
        terms, total = score.finish(round(survived, 9))
        t2 = time.perf_counter()
        self.timing["restore_s"] += t1 - t0
        self.timing["walk_s"] += t2 - t1
        return TrialResult(seed=seed, condition=cond.attempt, time_survived_s=round(survived, 9),
                           test_length_s=test.end_s,
                           fell=fell, diverged=diverged, terms=terms, total=total)

    # -- the compiled tick ---------------------------------------------------------------------
    def _walk_native(self, ctrl: Controller, genome: npt.NDArray[np.float32], test: DemeTest, first_walk_tick: int,
                     n_ticks: int) -> WalkOutcome | None:
        """The walk loop of run_trial() in compiled code, or None if it must run in Python."""
        if not self.native_tick:
            return None
        if self._tick is None:
            cfg, layout = self.cfg, self.layout
            c = cfg.score
            forms = (c.pitch_form, c.roll_form, c.yaw_form, c.com_form, c.joint_form, c.support_form)
            self._tick = self.world.native_tick(
                [layout.topologies[name] for name in TOPOLOGY_NAMES], [*layout.offsets, layout.n_weights],
                self.balancer, tuple(f == "square" for f in forms)) or False
        if self._tick is False:
            return None
        plan = self._tick_plan(ctrl, test, first_walk_tick, n_ticks)
        if plan is None:
            return None
        return self.world.walk_native(self._tick, ctrl.genome, ctrl.walk.control_tables(), plan[0], plan[1], 0,
                                      n_ticks)

    def _tick_plan(self, ctrl: Controller, test: DemeTest, first_walk_tick: int,
                   n_ticks: int) -> tuple[npt.NDArray[np.int64], Vec] | None:
        """Per tick of run_trial()'s loop what depends on the time alone: the walk-table row, the
        blend's networks and weights after inhibition (int and float PI_* / PF_* columns), taken
        from the Python functions themselves; None if a tick is off the walk's 10 ms table."""
        key = (test.control_end_s, first_walk_tick, n_ticks)
        if key in self._plans:
            return self._plans[key]
        if len(self._plans) > 4 * len(self.tests):
            self._plans.clear()
        self._plans[key] = None
        dt = self.cfg.world.control_dt_s
        plan_i = np.zeros((n_ticks + 1, PI_PARTS + 2 * MAX_PARTS), dtype=np.int64)
        plan_f = np.zeros((n_ticks + 1, PF_WEIGHTS + MAX_PARTS))
        for i in range(n_ticks + 1):
            t = (i - first_walk_tick) * dt
            row = ctrl.walk.table_row(t)
            if row is None:
                return None
            parts = self.schedule.blend(t)
            if t >= test.control_end_s - 1e-9:
                parts = tuple(p for p in parts if p.chromosome == BALANCE)
            plan_i[i, PI_ROW], plan_i[i, PI_NPARTS], plan_f[i, PF_T] = row, len(parts), t
            for k, part in enumerate(parts):
                plan_i[i, PI_PARTS + 2 * k] = part.chromosome
                plan_i[i, PI_PARTS + 2 * k + 1] = TOPOLOGY_NAMES.index(part.topology)
                plan_f[i, PF_WEIGHTS + k] = part.weight
        self._plans[key] = (plan_i, plan_f)
        return plan_i, plan_f

    # -- a job --------------------------------------------------------------------------------
    def evaluate(self, job: EvalJob, worker: str = "", use_cache: bool = True) -> EvalResult:
        """All trials of a job; the score is the mean of the trial totals."""
        t0 = time.perf_counter()
        if job.config_digest != self.cfg.digest():
            raise ValueError(f"job {job.job_id} is for config {job.config_digest[:12]}, "
                             f"this runner holds {self.cfg.digest()[:12]}")
        if not 0 <= job.deme < len(self.tests):
            raise ValueError(f"job {job.job_id}: deme {job.deme} outside the ladder 0..{len(self.tests) - 1}")
        genome = self.layout.from_bytes(job.genome)
        test = self.tests[job.deme]
        if self.share is not None and use_cache and self.cfg.trial.prewalk_cache:
            self.gather(job.trial_seeds)
        trials = tuple(self.run_trial(genome, test, s, use_cache) for s in job.trial_seeds)
        score = mean_score(trials)
        return EvalResult(run_id=job.run_id, job_id=job.job_id, score=score, trials=trials,
                          worker=worker, wall_time_s=time.perf_counter() - t0)
