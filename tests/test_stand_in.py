"""The stand-in evaluator of `demewalk bench scale`: its trials are the stored ones, its pre-walks
are had once, and its snapshots pass the master's checks."""

from __future__ import annotations

from collections.abc import Sequence

from demewalk.common.config import RunConfig
from demewalk.common.messages import EvalJob
from demewalk.common.protocol import PrewalkReply, PrewalkSnapshot
from demewalk.master.dispatch.prewalks import PrewalkBook
from demewalk.master.dispatch.split import split
from demewalk.worker.stand_in import Costs, StandInEvaluator, encode_times

CFG = RunConfig()
COSTS = Costs(walk_s_per_sim_s=1e-4, prewalk_s=1e-3, prewalk_bytes=2000)


def _job(times: Sequence[float], seeds: Sequence[int]) -> EvalJob:
    return EvalJob(run_id="r", job_id="r:3:9", generation=3, deme=4, genome=encode_times(times, 64),
                   trial_seeds=tuple(seeds), config_digest=CFG.digest())


class BookShare:
    """The master's book in-process, for one worker."""

    def __init__(self, book: PrewalkBook, worker: str) -> None:
        self.book, self.worker = book, worker

    def ask(self, config_digest: str, seeds: Sequence[int], wait_s: float = 0.0) -> PrewalkReply:
        a = self.book.ask(self.worker, seeds, 0.0)
        return PrewalkReply(run_id="r", ready=a.ready, compute=a.compute, pending=a.pending)

    def offer(self, snap: PrewalkSnapshot) -> None:
        assert self.book.offer(self.worker, snap)[0] in ("stored", "known")


def test_a_stand_in_job_reports_its_stored_times_and_a_trial_job_its_own_trial() -> None:
    ev = StandInEvaluator(CFG, COSTS)
    job = _job([1.5, 0.25, 3.0], [11, 12, 13])
    res = ev.evaluate(job)
    assert [t.time_survived_s for t in res.trials] == [1.5, 0.25, 3.0]
    assert [t.seed for t in res.trials] == [11, 12, 13]
    assert ev.prewalks_made == 3
    parts = [ev.evaluate(p) for p in split([job])]
    assert [p.trials[0].time_survived_s for p in parts] == [1.5, 0.25, 3.0]
    assert ev.prewalks_made == 3, "a pre-walk is had once per worker"


def test_stand_ins_sharing_a_book_make_each_pre_walk_once_and_their_snapshots_are_accepted() -> None:
    book = PrewalkBook(CFG.digest(), CFG.world.urdf_sha256)
    book.expect({21, 22, 23})
    a, b = StandInEvaluator(CFG, COSTS), StandInEvaluator(CFG, COSTS)
    a.share_prewalks(BookShare(book, "a"))
    b.share_prewalks(BookShare(book, "b"))
    job = _job([0.1, 0.1, 0.1], [21, 22, 23])
    a.evaluate(job)
    b.evaluate(job)
    assert a.prewalks_made == 3 and b.prewalks_made == 0
    assert book.stats.stored == 3 and book.stats.served == 3 and book.stats.rejected == 0
    assert book.stats.bytes_in >= 3 * COSTS.prewalk_bytes * 0.9, "the snapshots carry the modelled bytes"


def test_a_pruned_generation_is_modelled_from_its_population_and_deme_statistics() -> None:
    """bench scale's jobs where an archive kept few evaluations: one per resident, on the engine's
    trial seeds, scores that keep each deme's min, max and mean, trials capped at the test's length."""
    from types import SimpleNamespace

    from demewalk.common.deme_tests import ladder
    from demewalk.common.seeding import trial_seeds
    from demewalk.master.bench_scale import _modelled_jobs

    cfg = RunConfig()
    lengths = [t.length_s for t in ladder(cfg)]
    pop = [SimpleNamespace(id=i, deme=d) for i, d in [(10, 17), (11, 17), (12, 17), (13, 17), (14, 18)]]
    stats = {17: SimpleNamespace(mean=40.0, min=20.0, max=50.0), 18: SimpleNamespace(mean=90.0, min=90.0, max=90.0)}
    jobs = _modelled_jobs(cfg, 7, 600, pop, stats, lengths, s_per_point=0.1)
    assert [(j.individual_id, j.deme) for j in jobs] == [(10, 17), (11, 17), (12, 17), (13, 17), (14, 18)]
    deme17 = [j.survived_s[0] * 10 for j in jobs if j.deme == 17]  # back to scores
    assert abs(sum(deme17) / 4 - 40.0) < 1e-9 and min(deme17) == 20.0 and max(deme17) == 50.0
    assert jobs[-1].survived_s == (lengths[18],) * 5  # 9 s of score-seconds, capped at deme 18's test
    assert jobs[0].seeds == trial_seeds(7, 600, 17, 10, common_random_numbers=cfg.evolution.common_random_numbers,
                                        n=5, condition_pool_size=cfg.evolution.condition_pool_size)
    assert all(len(set(j.survived_s)) == 1 and len(j.seeds) == 5 for j in jobs)
