"""`demewalk bench scale`: how well N workers are used, replaying a stored run's generations.

The real router (`demewalk router`), the real master side (Dispatcher, the store and its grouped
commits) and N workers over Zenoh; the workers' evaluation is the stand-in of worker/stand_in.py,
which waits out each job's modelled cost: walk_s_per_sim_s per simulated second each trial survived
(as stored in the archive), plus a pre-walk's cost for each condition it does not have. That cost
per simulated second is fitted to the archive's stored wall times: the median of wall time over
seconds walked, over the jobs that walked at least a second (most jobs pay no pre-walk, so the
median is the walking cost). The stand-ins run many workers per process, on threads.

Each replayed generation submits its individuals as jobs (deme, trial seeds, times survived: as
stored, or modelled from the deme statistics where the archive pruned them; see load_replay),
commits their results into a scratch copy of the store from which those generations' evaluations
were deleted, then waits the life cycle's measured time (the life cycle
itself is not replayed: its outcome is the stored next generation). Efficiency is one process's
work (every trial's walk, and each generation's conditions' pre-walks once) divided by N times the
replay's wall time; `efficiency_today` is the same replay with every option of the cluster work off
(pre-walks simulated by every worker, five-trial jobs, jobs in id order, no look-ahead, a spot
check's second evaluation issued only after its first result).
"""

from __future__ import annotations

import contextlib
import math
import os
import resource
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from demewalk.common.config import ConfigError, RunConfig
from demewalk.common.deme_tests import ladder
from demewalk.common.genome import GenomeLayout
from demewalk.common.messages import EvalJob
from demewalk.common.seeding import trial_seeds
from demewalk.common.zconf import free_port, loopback_endpoint, master_config
from demewalk.master.bench_master import measure_lifecycle_ms
from demewalk.master.dispatch import Dispatcher, DispatchOptions
from demewalk.master.engine import COMMIT_EVERY_S, COMMIT_MAX, individual_of
from demewalk.master.store import Store
from demewalk.worker.stand_in import Costs, encode_times

#: Stand-in workers per process.
WORKERS_PER_PROCESS = 32


@dataclass(frozen=True, slots=True)
class ReplayJob:
    individual_id: int
    deme: int
    seeds: tuple[int, ...]
    survived_s: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class Replay:
    """The generations to replay, from a stored run."""

    run_name: str
    cfg: RunConfig
    generations: tuple[tuple[int, tuple[ReplayJob, ...]], ...]
    walk_s_per_sim_s: float
    db: Path  # the scratch store the results are committed to
    run_id: int


def load_replay(archive: Path, first: int, last: int, every: int, workdir: Path) -> Replay:
    """The generations first..last (every `every`-th) of an archived run, restored into workdir.

    An archive keeps the evaluations of few past individuals (each deme's best, now and then), so a
    generation's jobs are modelled from what it does keep for all: the population (each
    individual's id and deme, hence its trial seeds) and each deme's statistics. The k residents of
    a deme get the scores min, max and, for the rest, the value that gives the deme's mean (within
    [min, max]); each trial of a job survives min(test length, score x s), s the median of seconds
    survived per point of score over the kept evaluations (about 1/9 for ladder-r6). A generation
    whose evaluations were all kept is replayed as stored.
    """
    from demewalk.master.archive import restore_archive

    db = workdir / "replay.db"
    restored = restore_archive(archive, db)
    wanted = list(range(first, last + 1, every))
    gens = []
    ratios: list[float] = []
    per_point: list[float] = []
    with Store(db, create=False) as store:
        run = store.run(restored.run_id)
        cfg = run.config()
        lengths = [t.length_s for t in ladder(cfg)]
        for e in store.evaluations(restored.run_id):
            walked = sum(t.time_survived_s for t in e.trials)
            if walked >= 1.0 and e.wall_time_s > 0:
                ratios.append(e.wall_time_s / walked)
            if e.score > 0 and e.trials:
                per_point.append(walked / len(e.trials) / e.score)
        if not ratios:
            raise ConfigError(f"{archive}: no stored wall times to fit the walking cost to")
        s_per_point = statistics.median(per_point)
        for g in wanted:
            pop = store.population(restored.run_id, g)
            stats = {st.deme: st for st in store.deme_stats(restored.run_id, g)}
            if not pop or not stats:
                raise ConfigError(f"{archive}: generation {g} has no stored population and deme statistics "
                                  f"(the run has {run.generation} generations)")
            evals = store.evaluations(restored.run_id, g)
            if len(evals) == len(pop):
                jobs = tuple(ReplayJob(e.individual_id, e.deme, tuple(t.seed for t in e.trials),
                                       tuple(float(t.time_survived_s) for t in e.trials)) for e in evals)
            else:
                jobs = _modelled_jobs(cfg, run.root_seed, g, pop, stats, lengths, s_per_point)
            gens.append((g, jobs))
        store.forget_evaluations(restored.run_id, wanted)  # a scratch copy: the replay writes them again
    return Replay(restored.run_name, cfg, tuple(gens), statistics.median(ratios), db, restored.run_id)


def _modelled_jobs(cfg: RunConfig, root_seed: int, g: int, pop: Sequence[Any], stats: dict[int, Any],
                   lengths: Sequence[float], s_per_point: float) -> tuple[ReplayJob, ...]:
    """Generation g's jobs from its population and deme statistics (load_replay says how)."""
    by_deme: dict[int, list[Any]] = {}
    for rec in pop:
        by_deme.setdefault(rec.deme, []).append(rec)
    evo = cfg.evolution
    n = int(getattr(cfg.trial, "n_trials", 5))
    jobs = []
    for deme, recs in sorted(by_deme.items()):
        st = stats.get(deme)
        k = len(recs)
        if st is None or k == 1:
            scores = [st.mean if st is not None else 0.0] * k
        else:
            rest = (k * st.mean - st.min - st.max) / (k - 2) if k > 2 else st.mean
            scores = [st.min, st.max] + [min(st.max, max(st.min, rest))] * (k - 2)
        for rec, score in zip(recs, scores, strict=True):
            seeds = trial_seeds(root_seed, g, deme, rec.id, common_random_numbers=evo.common_random_numbers, n=n,
                                condition_pool_size=evo.condition_pool_size)
            survived = min(lengths[deme], max(0.0, score * s_per_point))
            jobs.append(ReplayJob(rec.id, deme, seeds, (survived,) * n))
    return tuple(jobs)


def one_process_s(replay: Replay, costs: Costs) -> float:
    """Wall time (s) one process would take for the replayed work: every walk, and each
    generation's distinct conditions' pre-walks once."""
    total = 0.0
    for _, jobs in replay.generations:
        total += sum(sum(j.survived_s) for j in jobs) * costs.walk_s_per_sim_s
        total += len({s for j in jobs for s in j.seeds}) * costs.prewalk_s
    return total


@contextlib.contextmanager
def _router(port: int) -> Iterator[str]:
    ep = loopback_endpoint(port)
    proc = subprocess.Popen([sys.executable, "-m", "demewalk.master.cli", "router", "--listen", ep],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        end = time.monotonic() + 60.0
        while True:  # until it listens
            with socket.socket() as sock:
                if sock.connect_ex(("127.0.0.1", port)) == 0:
                    break
            if proc.poll() is not None or time.monotonic() > end:
                raise RuntimeError(f"the router on port {port} did not start")
            time.sleep(0.1)
        yield ep
    finally:
        proc.terminate()
        proc.wait(timeout=20)


@contextlib.contextmanager
def _stand_ins(ep: str, n: int, costs: Costs) -> Iterator[None]:
    procs = []
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]))
    per = math.ceil(n / math.ceil(n / WORKERS_PER_PROCESS))
    left = n
    try:
        while left > 0:
            k = min(per, left)
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "demewalk.worker.stand_in", "--connect", ep, "--workers", str(k),
                 "--walk-s-per-sim-s", repr(costs.walk_s_per_sim_s), "--prewalk-s", repr(costs.prewalk_s),
                 "--prewalk-bytes", str(costs.prewalk_bytes)], env=env, stdout=subprocess.DEVNULL))
            left -= k
        yield
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def _jobs(replay: Replay, g: int, jobs: Sequence[ReplayJob], longest_first: bool, n_weights: int) -> list[EvalJob]:
    digest = replay.cfg.digest()
    lengths = [t.length_s for t in ladder(replay.cfg)]
    order = sorted(jobs, key=(lambda j: (-lengths[j.deme], j.individual_id)) if longest_first
                   else (lambda j: j.individual_id))
    return [EvalJob(run_id=replay.run_name, job_id=f"{replay.run_name}:{g}:{j.individual_id}", generation=g,
                    deme=j.deme, genome=encode_times(j.survived_s, n_weights), trial_seeds=j.seeds,
                    config_digest=digest, individual_id=j.individual_id) for j in order]


def _commit_all(store: Store, replay: Replay, g: int, results: Iterator[Any], jobs: list[EvalJob]) -> int:
    """Commit the results as the engine does (groups per COMMIT_EVERY_S or COMMIT_MAX); the commits."""
    by_id = {j.job_id: j for j in jobs}
    buffer: list[tuple[int, int, Any]] = []
    last = time.monotonic()
    commits = 0
    for n, res in enumerate(results, start=1):
        job = by_id[res.job_id]
        buffer.append((individual_of(job), job.deme, res))
        if n == len(jobs) or len(buffer) >= COMMIT_MAX or time.monotonic() - last >= COMMIT_EVERY_S:
            store.add_evaluations(replay.run_id, g, buffer)
            buffer.clear()
            commits += 1
            last = time.monotonic()
        if n == len(jobs):
            break
    return commits


def replay_once(replay: Replay, n_workers: int, costs: Costs, opts: DispatchOptions, longest_first: bool,
                foresee: bool, lifecycle_s: float) -> dict[str, Any]:
    """One replay with N stand-in workers; its figures."""
    layout = GenomeLayout.from_config(replay.cfg.trajectory, replay.cfg.network)
    db = replay.db.with_name(f"replay-{n_workers}-{time.monotonic_ns()}.db")
    shutil.copyfile(replay.db, db)
    walls: list[float] = []
    commits = 0
    job_bytes = 0
    with _router(free_port()) as ep, zenoh.open(master_config(connect=[ep])) as session, \
            Store(db, create=False) as store, \
            Dispatcher(session, replay.run_name, replay.cfg, 120.0, **opts.dispatcher_kwargs()) as disp, \
            _stand_ins(ep, n_workers, costs):  # type: ignore[arg-type]
        end = time.monotonic() + 120.0
        while len(disp.stats().workers) < n_workers:
            if time.monotonic() > end:
                raise RuntimeError(f"only {len(disp.stats().workers)} of {n_workers} stand-in workers joined")
            time.sleep(0.1)
        cpu0 = _cpu_s()
        t_start = time.perf_counter()
        gens = replay.generations
        for i, (g, rjobs) in enumerate(gens):
            jobs = _jobs(replay, g, rjobs, longest_first, layout.n_weights)
            job_bytes += sum(len(j.genome) + 64 for j in jobs)
            t0 = time.perf_counter()
            results = disp.evaluate_batch(jobs)
            if foresee and i + 1 < len(gens):
                disp.foresee(tuple(dict.fromkeys(s for j in gens[i + 1][1] for s in j.seeds)))
            commits += _commit_all(store, replay, g, iter(results), jobs)
            time.sleep(lifecycle_s)
            walls.append(time.perf_counter() - t0)
        total = time.perf_counter() - t_start
        cpu = _cpu_s() - cpu0
        pw = disp.prewalk_stats()
        stats = disp.stats()
        queries = dict(disp.queries)
    db.unlink(missing_ok=True)
    work = one_process_s(replay, costs)
    n_jobs = sum(len(j) for _, j in replay.generations)
    jobs_done = stats.accepted_total if stats.accepted_total else n_jobs
    return {
        "efficiency": round(work / (n_workers * total), 3),
        "wall_s": round(total, 2),
        "ideal_wall_s": round(work / n_workers, 2),
        "generation_wall_s_median": round(statistics.median(walls), 3),
        "generation_ideal_s_median": round(statistics.median(
            one_process_s(Replay(replay.run_name, replay.cfg, (gj,), replay.walk_s_per_sim_s, replay.db, 0), costs)
            for gj in replay.generations) / n_workers, 3),
        "jobs_per_s": round(jobs_done / total, 1),
        "master_cpu_share": round(cpu / total, 3),
        # CPU (s) of the master's process per generation and queries per job done: what the master
        # pays, less dependent on the machine's load than the shares of wall time
        "master_cpu_s_per_generation": round(cpu / len(walls), 3),
        "queries_per_job": round(sum(queries.values()) / jobs_done, 2),
        "queries_by_kind": queries,
        "commits_per_generation": round(commits / len(walls), 1),
        "bytes_per_generation": round((job_bytes + (pw.bytes_out + pw.bytes_in if pw else 0)) / len(walls)),
        "prewalk_bytes_per_generation": round((pw.bytes_out + pw.bytes_in) / len(walls)) if pw else 0,
    }


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def bench_scale(archive: Path, workers: Sequence[int], first: int = 600, last: int = 750, every: int = 10,
                prewalk_s: float = 0.267, today: bool = True) -> dict[str, Any]:
    """Efficiency and its parts for each N in `workers`, with the new options on and (today) off."""
    if not archive.is_file():
        raise ConfigError(f"--from-archive {archive}: no such file")
    with tempfile.TemporaryDirectory(prefix="demewalk-scale-") as tmp:
        replay = load_replay(archive, first, last, every, Path(tmp))
        costs = Costs(walk_s_per_sim_s=replay.walk_s_per_sim_s, prewalk_s=prewalk_s)
        with tempfile.TemporaryDirectory() as lc:
            lifecycle_s = measure_lifecycle_ms(GenomeLayout.from_config(replay.cfg.trajectory, replay.cfg.network),
                                               n_individuals=120, deme_size=30, directory=lc)["lifecycle_ms"] / 1000
        out: dict[str, Any] = {
            "archive": str(archive), "generations": [g for g, _ in replay.generations],
            "walk_s_per_sim_s": round(costs.walk_s_per_sim_s, 5), "prewalk_s": prewalk_s,
            "lifecycle_s": round(lifecycle_s, 4), "by_workers": {},
        }
        new = DispatchOptions(spot_fraction=0.02, share_prewalks=True, trial_jobs="auto")
        old = DispatchOptions(spot_fraction=0.02, spot_beside=False, share_prewalks=False, trial_jobs="off")
        for n in workers:
            row = replay_once(replay, n, costs, new, longest_first=True, foresee=True, lifecycle_s=lifecycle_s)
            if today:
                then = replay_once(replay, n, costs, old, longest_first=False, foresee=False, lifecycle_s=lifecycle_s)
                row["efficiency_today"] = then["efficiency"]
                row["today"] = then
            out["by_workers"][str(n)] = row
    return out
