"""The job book's rules, by calling it: no Zenoh session, no thread, time passed in as `now` (s).

Each test drives one rule of master/dispatch/book.py with a clock it sets itself, and checks what
the book hands out, what it acks, what reaches the batch's reader and what it reports.
"""

from __future__ import annotations

import hashlib
import queue
import random

import pytest
from fake_eval import CFG, FakeEvaluator, make_jobs

from demewalk.common.messages import EvalJob, EvalResult
from demewalk.common.protocol import JobFailure
from demewalk.master.dispatch import Batch, DispatchEvent, JobBook, JobFailedError, SpotCheckMismatch
from demewalk.master.dispatch.spot import first_difference, selected

RUN = "book-run"
LEASE_S = 10.0
FAKE = FakeEvaluator(CFG, 0.0)


class Book:
    """A JobBook with its events recorded, and one batch of n jobs submitted at time 0."""

    def __init__(self, n: int, **kw: float) -> None:
        self.events: list[DispatchEvent] = []
        self.book = JobBook(RUN, LEASE_S, notify=self.events.append, **kw)  # type: ignore[arg-type]
        self.jobs = make_jobs(RUN, n)
        self.batch = Batch.of(self.jobs, RUN, CFG.digest())
        self.book.submit(self.batch)

    def ids(self, worker: str, capacity: int, now: float) -> list[str]:
        return [j.job_id for j in self.book.take(worker, capacity, now)]

    def delivered(self) -> list[EvalResult | JobFailedError]:
        out: list[EvalResult | JobFailedError] = []
        while True:
            try:
                out.append(self.batch.out.get_nowait())
            except queue.Empty:
                return out

    def kinds(self, kind: str) -> list[DispatchEvent]:
        return [e for e in self.events if e.kind == kind]


def result(job: EvalJob, worker: str) -> EvalResult:
    return FAKE.evaluate(job, worker)


def test_jobs_are_leased_in_submission_order_at_most_capacity_and_max_batch_a_request() -> None:
    b = Book(10, max_batch=4)
    ids = [j.job_id for j in b.jobs]
    assert b.ids("w1", 3, now=0.0) == ids[0:3]
    assert b.ids("w2", 100, now=0.0) == ids[3:7]  # max_batch caps a large capacity
    assert b.ids("w1", 0, now=0.0) == []
    st = b.book.stats(now=0.0, elapsed_s=1.0)
    assert (st.jobs_total, st.jobs_queued, st.jobs_in_flight, st.jobs_done) == (10, 3, 7, 0)
    assert [(e.job_id, e.worker) for e in b.kinds("leased")] == [(i, "w1") for i in ids[0:3]] + [
        (i, "w2") for i in ids[3:7]]


def test_a_worker_holding_jobs_takes_more_while_it_evaluates_them() -> None:
    b = Book(3)
    first = b.ids("w1", 1, now=0.0)
    second = b.ids("w1", 1, now=0.5)  # the prefetch: asked again before the first result
    assert first != second
    assert b.book.stats(now=0.5, elapsed_s=1.0).jobs_in_flight == 2


def test_a_lease_runs_out_at_now_plus_lease_s_and_the_job_goes_first_out_of_the_queue() -> None:
    b = Book(4)
    ids = [j.job_id for j in b.jobs]
    assert b.ids("w1", 1, now=100.0) == ids[:1]
    assert b.book.next_expiry() == 100.0 + LEASE_S
    b.book.expire(now=100.0 + LEASE_S - 1e-6)
    assert b.kinds("reissued") == []
    b.book.expire(now=100.0 + LEASE_S)
    assert [(e.job_id, e.detail) for e in b.kinds("reissued")] == [(ids[0], "lease-expired")]
    assert b.ids("w2", 2, now=111.0) == [ids[0], ids[1]]  # the re-issued job before the untouched ones
    assert b.book.stats(now=111.0, elapsed_s=111.0).reissued_total == 1


def test_a_new_lease_is_not_ended_by_the_old_one_running_out() -> None:
    b = Book(1)
    (job_id,) = b.ids("w1", 1, now=0.0)
    b.book.worker_left("w1")  # issued again before its lease ran out: that deadline is still pending
    assert b.ids("w2", 1, now=5.0) == [job_id]
    b.book.expire(now=LEASE_S)  # w1's old deadline; w2's lease runs until 5 + LEASE_S
    assert [e.detail for e in b.kinds("reissued")] == ["worker-lost"]
    b.book.expire(now=5.0 + LEASE_S)
    assert [e.detail for e in b.kinds("reissued")] == ["worker-lost", "lease-expired"]


def test_the_first_result_is_accepted_and_delivered_once_a_second_copy_is_a_duplicate() -> None:
    b = Book(2)
    b.ids("w1", 2, now=0.0)
    job = b.jobs[0]
    assert b.book.accept(result(job, "w1"), "w1", now=1.0) == "accepted"
    assert b.book.accept(result(job, "w1"), "w1", now=1.5) == "duplicate"
    (got,) = b.delivered()
    assert isinstance(got, EvalResult) and got.job_id == job.job_id and got.score == FAKE.evaluate(job).score
    assert b.batch.remaining == 1
    st = b.book.stats(now=2.0, elapsed_s=2.0)
    assert (st.jobs_done, st.jobs_in_flight, st.accepted_total) == (1, 1, 1)


def test_a_late_result_after_reissue_wins_and_the_reissued_copy_is_dropped() -> None:
    b = Book(1)
    job = b.jobs[0]
    b.ids("w1", 1, now=0.0)
    b.book.expire(now=LEASE_S)  # w1 hung: issued again
    assert b.ids("w2", 1, now=LEASE_S + 1.0) == [job.job_id]
    assert b.book.accept(result(job, "w1"), "w1", now=LEASE_S + 2.0) == "accepted"  # w1 came back
    assert b.book.accept(result(job, "w2"), "w2", now=LEASE_S + 3.0) == "duplicate"
    assert [r.job_id for r in b.delivered()] == [job.job_id]
    b.book.expire(now=10 * LEASE_S)  # w2's lease ended with the result: nothing to issue again
    assert len(b.kinds("reissued")) == 1
    assert b.book.stats(now=10 * LEASE_S, elapsed_s=100.0).jobs_in_flight == 0


def test_a_result_for_a_job_waiting_to_be_issued_again_takes_it_out_of_the_queue() -> None:
    b = Book(2)
    ids = [j.job_id for j in b.jobs]
    b.ids("w1", 1, now=0.0)
    b.book.expire(now=LEASE_S)
    assert b.book.n_queued == 2
    assert b.book.accept(result(b.jobs[0], "w1"), "w1", now=LEASE_S + 1.0) == "accepted"
    assert b.book.n_queued == 1
    assert b.ids("w2", 5, now=LEASE_S + 2.0) == [ids[1]]  # the settled id left in the queue is skipped


def test_results_of_the_batch_before_are_duplicates_unknown_ones_and_other_runs_are_dropped() -> None:
    b = Book(2)
    old = b.jobs[0]
    b.ids("w1", 1, now=0.0)
    new_jobs = make_jobs(RUN, 2, generation=1)
    b.book.submit(Batch.of(new_jobs, RUN, CFG.digest()))
    assert b.book.accept(result(old, "w1"), "w1", now=1.0) == "duplicate"
    stranger = make_jobs(RUN, 1, generation=7)[0]
    assert b.book.accept(result(stranger, "w1"), "w1", now=1.0) == "unknown-job"
    other = make_jobs("other-run", 1, generation=1)[0]
    assert b.book.accept(result(other, "w1"), "w1", now=1.0) == "unknown-run"
    assert b.delivered() == []
    assert [e.detail for e in b.kinds("dropped")] == ["unknown-job", "unknown-run"]
    b.book.expire(now=10 * LEASE_S)  # the old batch's lease went with it
    assert b.kinds("reissued") == []


def test_a_result_with_other_trial_seeds_is_rejected_and_the_job_stays_open() -> None:
    b = Book(1)
    job = b.jobs[0]
    b.ids("w1", 1, now=0.0)
    forged = result(job, "w1").model_copy(update={"trials": result(job, "w1").trials[:1]})
    assert b.book.accept(forged, "w1", now=1.0) == "rejected"
    assert b.delivered() == []
    assert b.book.accept(result(job, "w1"), "w1", now=2.0) == "accepted"


def test_a_worker_that_leaves_has_its_jobs_issued_again_and_others_keep_theirs() -> None:
    b = Book(4)
    ids = [j.job_id for j in b.jobs]
    b.book.worker_joined("w1")
    b.book.worker_joined("w1")  # a second token of the same worker is not a second join
    b.book.worker_joined("w2")
    b.ids("w1", 2, now=0.0)
    b.ids("w2", 1, now=0.0)
    assert b.book.stats(now=0.0, elapsed_s=1.0).workers == ("w1", "w2")
    b.book.worker_left("w1")
    assert [(e.job_id, e.detail) for e in b.kinds("reissued")] == [(ids[0], "worker-lost"), (ids[1], "worker-lost")]
    assert len(b.kinds("worker-joined")) == 2
    st = b.book.stats(now=1.0, elapsed_s=1.0)
    assert (st.workers, st.jobs_in_flight, st.jobs_queued) == (("w2",), 1, 3)
    assert set(b.ids("w3", 3, now=1.0)) == {ids[0], ids[1], ids[3]}


def test_a_reply_that_never_reached_its_worker_puts_back_the_jobs_it_still_holds() -> None:
    b = Book(3)
    sent = b.book.take("w1", 2, now=0.0)
    assert b.book.accept(result(sent[0], "w1"), "w1", now=0.1) == "accepted"  # settled meanwhile
    b.book.put_back("w1", sent)
    assert [(e.job_id, e.detail) for e in b.kinds("reissued")] == [(sent[1].job_id, "reply-failed")]
    st = b.book.stats(now=0.2, elapsed_s=1.0)
    assert (st.jobs_in_flight, st.jobs_queued) == (0, 2)
    assert b.ids("w2", 1, now=0.3) == [sent[1].job_id]  # first out again


def test_only_the_holder_can_fail_a_job_and_max_failures_give_it_up() -> None:
    b = Book(1, max_failures=2)
    job = b.jobs[0]

    def failure(worker: str) -> JobFailure:
        return JobFailure(run_id=RUN, job_id=job.job_id, error=f"boom on {worker}")

    b.ids("w1", 1, now=0.0)
    assert b.book.fail(failure("w2"), "w2") == "rejected"  # w2 does not hold it
    assert b.book.fail(failure("w1"), "w1") == "accepted"
    assert [e.detail for e in b.kinds("reissued")] == ["failed"]
    assert b.book.fail(failure("w1"), "w1") == "rejected"  # queued again: nobody holds it
    b.ids("w2", 1, now=1.0)
    assert b.book.fail(failure("w2"), "w2") == "accepted"
    (err,) = b.delivered()
    assert isinstance(err, JobFailedError) and err.job_id == job.job_id
    assert err.errors == ("w1: boom on w1", "w2: boom on w2")
    assert b.book.accept(result(job, "w3"), "w3", now=2.0) == "duplicate"  # given up: settled


def test_a_cancelled_batch_is_retired_only_while_it_is_current() -> None:
    b = Book(2)
    b.ids("w1", 1, now=0.0)
    other = Batch.of(make_jobs(RUN, 1, generation=1), RUN, CFG.digest())
    assert not b.book.cancel(other)
    assert b.book.cancel(b.batch)
    assert b.book.batch is None and b.kinds("cancelled") != []
    assert b.ids("w1", 5, now=1.0) == []
    assert b.book.accept(result(b.jobs[0], "w1"), "w1", now=1.0) == "duplicate"


def test_a_batch_refuses_jobs_of_another_run_or_config_and_repeated_ids() -> None:
    jobs = make_jobs(RUN, 2)
    with pytest.raises(ValueError, match="appears twice"):
        Batch.of([jobs[0], jobs[0]], RUN, CFG.digest())
    with pytest.raises(ValueError, match="this dispatcher serves"):
        Batch.of(jobs, "another", CFG.digest())
    with pytest.raises(ValueError, match="this dispatcher serves"):
        Batch.of(jobs, RUN, "0" * 64)
    with pytest.raises(ValueError, match="lease_s"):
        JobBook(RUN, 0.0)


def test_evals_per_s_counts_the_results_of_the_last_rate_window() -> None:
    b = Book(6, rate_window_s=10.0)
    b.ids("w1", 6, now=0.0)
    for k, t in enumerate((1.0, 2.0, 15.0, 16.0, 17.0)):
        assert b.book.accept(result(b.jobs[k], "w1"), "w1", now=t) == "accepted"
    assert b.book.stats(now=20.0, elapsed_s=100.0).evals_per_s == pytest.approx(3 / 10.0)
    assert b.book.stats(now=20.0, elapsed_s=4.0).evals_per_s == pytest.approx(3 / 4.0)  # a young dispatcher


# -- spot checks -------------------------------------------------------------------------------------
def altered(res: EvalResult, trial: int = 0, by: float = 1e-9) -> EvalResult:
    """res with one trial's total moved by `by`: what a worker computing other numbers sends."""
    trials = list(res.trials)
    trials[trial] = trials[trial].model_copy(update={"total": trials[trial].total + by})
    return res.model_copy(update={"trials": tuple(trials)})


def spot_book(n: int, fraction: float = 1.0, on_mismatch: str = "warn", workers: tuple[str, ...] = ("wA", "wB"),
              **kw: float) -> Book:
    """A Book with spot checks at `fraction`; `workers` joined, each having asked once for nothing."""
    b = Book(n, spot_fraction=fraction, on_mismatch=on_mismatch, **kw)  # type: ignore[arg-type]
    for w in workers:
        b.book.worker_joined(w)
        b.book.take(w, 0, now=0.0)  # a request with no room: the book now knows it asks for jobs
    return b


def test_spot_selection_is_a_pure_function_of_run_and_job_and_takes_the_fraction() -> None:
    ids = [f"r:{g}:{i}" for g in range(10) for i in range(1000)]
    chosen = [j for j in ids if selected("r", j, 0.1)]
    assert chosen == [j for j in reversed(ids) if selected("r", j, 0.1)][::-1]  # order of asking is irrelevant
    assert 900 < len(chosen) < 1100  # 10,000 draws at 0.1: 1,000 +- 30 (sd)
    # the rule itself: the first 8 bytes of sha256("run:job"), big-endian, over 2**64
    u = int.from_bytes(hashlib.sha256(b"r:r:0:0").digest()[:8], "big") / 2**64
    assert selected("r", "r:0:0", u + 1e-12) and not selected("r", "r:0:0", u)
    assert set(chosen) <= {j for j in ids if selected("r", j, 0.5)}  # a larger fraction checks a superset
    assert not any(selected("r", j, 0.0) for j in ids) and all(selected("r", j, 1.0) for j in ids)
    assert {j for j in ids if selected("r", j, 0.1)} != {j for j in ids if selected("s", j, 0.1)}  # per run
    for bad in (-0.1, 1.5, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="not a number in"):
            JobBook(RUN, LEASE_S, spot_fraction=bad)
    with pytest.raises(ValueError, match="on_mismatch"):
        JobBook(RUN, LEASE_S, on_mismatch="ignore")  # type: ignore[arg-type]


def test_the_jobs_checked_do_not_depend_on_workers_or_arrival_order() -> None:
    def checked(order: list[int], workers: tuple[str, ...]) -> set[str]:
        b = spot_book(20, fraction=0.5, workers=workers)
        jobs = b.book.take(workers[0], 20, now=1.0)
        for k in order:
            b.book.accept(result(jobs[k], workers[0]), workers[0], now=2.0)
        return {e.job_id for e in b.kinds("spot-check-queued")}

    first = checked(list(range(20)), ("wA", "wB"))
    assert first == checked(list(range(19, -1, -1)), ("x1", "x2", "x3"))
    assert first == {j.job_id for j in make_jobs(RUN, 20) if selected(RUN, j.job_id, 0.5)}
    assert 0 < len(first) < 20


def test_a_checked_job_goes_to_two_workers_at_once_and_never_twice_to_one() -> None:
    """Spot checks beside the work: a checked job's two copies are out before either result is in,
    each on another worker; the first result is held until the other comes."""
    b = spot_book(3)
    ids = [j.job_id for j in b.jobs]
    assert b.book.n_queued == 6
    assert b.ids("wA", 5, now=1.0) == ids  # one copy of each; the others keep their places
    assert b.book.n_queued == 3 and not b.book.available_to("wA") and b.book.available_to("wB")
    assert b.ids("wA", 5, now=1.0) == []
    assert b.ids("wB", 5, now=1.5) == ids  # the checks run beside the first copies
    st = b.book.stats(now=1.5, elapsed_s=1.5)
    assert (st.jobs_queued, st.jobs_in_flight, st.jobs_done) == (0, 3, 0)
    job = b.jobs[0]
    assert b.book.accept(result(job, "wA"), "wA", now=2.0) == "accepted"
    assert b.delivered() == [] and b.batch.remaining == 3  # held until the check's result
    assert b.book.accept(result(job, "wB"), "wB", now=2.5) == "accepted"
    assert b.delivered() == [result(job, "wA")]
    assert [(e.job_id, e.worker) for e in b.kinds("spot-check-queued")] == [(job.job_id, "wA")]

    side = spot_book(2, workers=("wA", "wB", "wC"))
    first = [side.ids(w, 1, now=0.0) for w in ("wA", "wB", "wC")]
    assert first == [[ids[0]], [ids[0]], [ids[1]]]  # the two copies side by side in the queue


def test_with_checks_after_the_work_the_check_is_queued_only_once_the_first_result_is_in() -> None:
    """spot_beside off (the dispatch before checks went beside the work, for `bench scale`'s today)."""
    b = spot_book(3, spot_beside=False)
    ids = [j.job_id for j in b.jobs]
    assert b.book.n_queued == 3
    (job,) = b.book.take("wA", 1, now=1.0)
    assert b.ids("wB", 1, now=1.0) == [ids[1]]  # no copy of job 0 beside it
    assert b.book.accept(result(job, "wA"), "wA", now=2.0) == "accepted"
    assert b.delivered() == [] and b.book.n_queued == 2
    assert b.ids("wA", 5, now=3.0) == [ids[2]]  # everything but the check of its own result
    assert b.ids("wB", 5, now=4.0) == [job.job_id]
    assert b.book.accept(result(job, "wB"), "wB", now=5.0) == "accepted"
    assert b.delivered() == [result(job, "wA")]


def test_a_held_results_check_goes_first_and_reissues_before_the_rest() -> None:
    b = spot_book(4, workers=("wA", "wB", "wC"))
    ids = [j.job_id for j in b.jobs]
    assert b.ids("wA", 3, now=1.0) == ids[:3]
    assert b.book.accept(result(b.jobs[2], "wA"), "wA", now=2.0) == "accepted"
    assert b.ids("wB", 4, now=3.0) == [ids[2], ids[0], ids[1], ids[3]]  # the check first, then in order
    b.book.expire(now=1.0 + LEASE_S)  # wA's leases of jobs 0 and 1 run out: their copies go first
    assert [(e.job_id, e.detail) for e in b.kinds("reissued")] == [(ids[0], "lease-expired"),
                                                                    (ids[1], "lease-expired")]
    assert b.ids("wC", 3, now=11.5) == [ids[1], ids[0], ids[3]]


def test_equal_results_are_delivered_once_as_the_first_worker_sent_it() -> None:
    b = spot_book(2)
    job = b.jobs[0]
    b.ids("wA", 1, now=1.0)
    first = result(job, "wA").model_copy(update={"wall_time_s": 1.5})
    assert b.book.accept(first, "wA", now=2.0) == "accepted"
    assert b.ids("wB", 1, now=3.0) == [job.job_id]
    second = result(job, "wB").model_copy(update={"wall_time_s": 9.0})  # who and how long do not count
    assert b.book.accept(second, "wB", now=4.0) == "accepted"
    assert b.delivered() == [first]
    assert b.batch.remaining == 1
    assert [(e.job_id, e.worker, e.detail) for e in b.kinds("spot-check-ok")] == [(job.job_id, "wB", "wA")]
    assert [(e.job_id, e.worker) for e in b.kinds("accepted")] == [(job.job_id, "wA")]
    st = b.book.stats(now=5.0, elapsed_s=5.0)
    assert (st.spot_fraction, st.spot_checked, st.spot_mismatches, st.spot_unchecked) == (1.0, 1, 0, 0)
    assert (st.jobs_done, st.jobs_in_flight, st.accepted_total, st.spot_mismatch_workers) == (1, 0, 1, ())


def test_a_mismatch_under_warn_is_logged_counted_and_the_first_result_delivered(caplog) -> None:
    b = spot_book(1, on_mismatch="warn")
    job = b.jobs[0]
    b.ids("wA", 1, now=1.0)
    b.book.accept(result(job, "wA"), "wA", now=2.0)
    b.ids("wB", 1, now=3.0)
    with caplog.at_level("WARNING", logger="demewalk.master.dispatch.book"):
        assert b.book.accept(altered(result(job, "wB"), trial=1), "wB", now=4.0) == "accepted"
    assert b.delivered() == [result(job, "wA")]
    (ev,) = b.kinds("spot-check-mismatch")
    assert (ev.job_id, ev.worker) == (job.job_id, "wB")
    assert ev.detail.startswith("wA vs wB: trials[1].total (")
    (line,) = [r.getMessage() for r in caplog.records if "mismatch" in r.getMessage()]
    assert all(w in line for w in (job.job_id, "wA", "wB", "trials[1].total"))
    st = b.book.stats(now=5.0, elapsed_s=5.0)
    assert (st.spot_checked, st.spot_mismatches, st.spot_mismatch_workers, st.jobs_done) == (1, 1, ("wA", "wB"), 1)


def test_a_mismatch_under_stop_gives_the_reader_an_error_naming_the_job_and_both_workers() -> None:
    b = spot_book(2, on_mismatch="stop")
    job = b.jobs[0]
    b.ids("wA", 1, now=1.0)
    b.book.accept(altered(result(job, "wA")), "wA", now=2.0)  # the odd worker came first
    b.ids("wB", 1, now=3.0)
    assert b.book.accept(result(job, "wB"), "wB", now=4.0) == "accepted"
    (err,) = b.delivered()
    assert isinstance(err, SpotCheckMismatch) and isinstance(err, JobFailedError)
    assert (err.job_id, err.first, err.second, err.field) == (job.job_id, "wA", "wB", "trials[0].total")
    assert all(w in str(err) for w in (job.job_id, "wA", "wB", "trials[0].total"))
    assert b.book.accept(result(job, "wC"), "wC", now=5.0) == "duplicate"  # settled
    assert b.book.stats(now=5.0, elapsed_s=5.0).spot_mismatches == 1


def test_the_score_and_any_trial_field_count_but_not_the_worker_or_its_time() -> None:
    job = make_jobs(RUN, 1)[0]
    a = result(job, "wA")
    assert first_difference(a, a.model_copy(update={"worker": "wB", "wall_time_s": 3.0})) is None
    assert first_difference(a, a.model_copy(update={"score": a.score + 1e-12})).path == "score"  # type: ignore[union-attr]

    def trial_change(**update: object) -> str:
        trials = (a.trials[0], a.trials[1].model_copy(update=update), *a.trials[2:])
        d = first_difference(a, a.model_copy(update={"trials": trials}))
        assert d is not None
        return d.path

    assert trial_change(seed=99) == "trials[1].seed"
    assert trial_change(condition=1) == "trials[1].condition"
    assert trial_change(time_survived_s=a.trials[1].time_survived_s * (1 + 2**-52)) == "trials[1].time_survived_s"
    assert trial_change(fell=not a.trials[1].fell) == "trials[1].fell"
    assert trial_change(diverged=True) == "trials[1].diverged"
    assert trial_change(terms={"time": a.trials[1].terms["time"], "x": 0.0}) == "trials[1].terms keys"
    assert trial_change(terms={"time": -a.trials[1].terms["time"]}) == "trials[1].terms['time']"
    assert trial_change(total=a.trials[1].total + 1e-9) == "trials[1].total"
    assert first_difference(a, a.model_copy(update={"trials": a.trials[:2]})).path == "len(trials)"  # type: ignore[union-attr]
    zero = a.trials[0].model_copy(update={"total": 0.0})
    negzero = a.trials[0].model_copy(update={"total": -0.0})
    assert first_difference(a.model_copy(update={"trials": (zero,)}), a.model_copy(update={"trials": (negzero,)}))
    nan = a.model_copy(update={"score": float("nan")})
    assert first_difference(nan, nan.model_copy()) is None  # the same bits, though nan != nan


def test_with_no_other_worker_a_chosen_result_is_delivered_unchecked_at_once() -> None:
    b = spot_book(2, workers=("wA",))
    b.book.worker_joined("wZ")  # alive, but never asked this book for jobs (it serves another run)
    job = b.jobs[0]
    b.ids("wA", 2, now=1.0)
    assert b.book.accept(result(job, "wA"), "wA", now=2.0) == "accepted"
    assert b.delivered() == [result(job, "wA")]
    assert [(e.job_id, e.worker, e.detail) for e in b.kinds("spot-unchecked")] == [
        (job.job_id, "wA", "no-other-worker")]
    assert b.kinds("spot-check-queued") == []
    st = b.book.stats(now=3.0, elapsed_s=3.0)
    assert (st.spot_checked, st.spot_unchecked, st.jobs_done) == (0, 1, 1)


def test_a_waiting_check_is_given_up_when_the_first_worker_is_left_alone() -> None:
    b = spot_book(2, workers=("wA", "wB", "wC"))
    j0, j1 = b.jobs
    b.ids("wA", 2, now=1.0)
    b.book.accept(result(j0, "wA"), "wA", now=2.0)
    b.book.accept(result(j1, "wA"), "wA", now=2.0)
    assert b.ids("wB", 1, now=3.0) == [j1.job_id]  # the newest check first; j0 waits
    b.book.worker_left("wC")
    assert b.delivered() == []  # wB may still take j0's check
    b.book.worker_left("wB")  # j1's check lease goes with it, and nobody but wA is left
    assert sorted(r.job_id for r in b.delivered()) == sorted([j0.job_id, j1.job_id])  # type: ignore[union-attr]
    assert sorted(e.job_id for e in b.kinds("spot-unchecked")) == sorted([j0.job_id, j1.job_id])
    assert [(e.job_id, e.detail) for e in b.kinds("reissued")] == [(j1.job_id, "worker-lost")]
    st = b.book.stats(now=4.0, elapsed_s=4.0)
    assert (st.jobs_done, st.jobs_queued, st.jobs_in_flight, st.spot_unchecked) == (2, 0, 0, 2)


def test_a_check_whose_lease_runs_out_is_issued_again_and_still_not_to_the_first_worker() -> None:
    b = spot_book(1, workers=("wA", "wB", "wC"))
    job = b.jobs[0]
    b.ids("wA", 1, now=0.0)
    b.book.accept(result(job, "wA"), "wA", now=1.0)
    assert b.ids("wB", 1, now=2.0) == [job.job_id]
    b.book.expire(now=1.0 + LEASE_S)  # the check's wait for a taker ended when wB took it
    assert b.kinds("spot-unchecked") == [] and b.kinds("reissued") == []
    b.book.expire(now=2.0 + LEASE_S)  # wB hung
    assert [(e.job_id, e.detail) for e in b.kinds("reissued")] == [(job.job_id, "lease-expired")]
    assert b.ids("wA", 1, now=13.0) == []
    assert b.ids("wC", 1, now=13.0) == [job.job_id]
    assert b.book.accept(result(job, "wC"), "wC", now=14.0) == "accepted"
    assert b.book.accept(result(job, "wB"), "wB", now=15.0) == "duplicate"  # the hung one came back
    assert b.delivered() == [result(job, "wA")]
    assert b.kinds("spot-unchecked") == []


def test_a_check_nobody_takes_within_the_lease_is_given_up() -> None:
    b = spot_book(1)  # wB is alive and asked once, then hangs with its token still there
    job = b.jobs[0]
    b.ids("wA", 1, now=0.0)
    b.book.accept(result(job, "wA"), "wA", now=1.0)
    b.book.expire(now=1.0 + LEASE_S - 1e-6)
    assert b.book.next_expiry() == 1.0 + LEASE_S  # wA's lease ended with its result; the wait remains
    assert b.delivered() == []
    b.book.expire(now=1.0 + LEASE_S)
    assert b.delivered() == [result(job, "wA")]
    assert [(e.job_id, e.detail) for e in b.kinds("spot-unchecked")] == [(job.job_id, "no-taker")]


def test_copies_of_either_result_are_duplicates() -> None:
    b = spot_book(1)
    job = b.jobs[0]
    b.ids("wA", 1, now=0.0)
    assert b.book.accept(result(job, "wA"), "wA", now=1.0) == "accepted"
    assert b.book.accept(result(job, "wA"), "wA", now=1.5) == "duplicate"  # its retry: not a check
    assert b.book.accept(altered(result(job, "wA")), "wA", now=1.6) == "duplicate"  # nor a second opinion
    b.ids("wB", 1, now=2.0)
    assert b.book.accept(result(job, "wB"), "wB", now=3.0) == "accepted"
    assert b.book.accept(result(job, "wB"), "wB", now=3.5) == "duplicate"
    assert b.book.accept(result(job, "wA"), "wA", now=3.6) == "duplicate"
    assert b.delivered() == [result(job, "wA")]
    assert len(b.kinds("spot-check-ok")) == 1 and b.kinds("spot-check-mismatch") == []
    assert len(b.kinds("duplicate")) == 4


def test_a_late_first_copy_makes_the_running_reissue_the_check() -> None:
    b = spot_book(1, workers=("wA", "wB"))
    job = b.jobs[0]
    b.ids("wA", 1, now=0.0)
    b.book.expire(now=LEASE_S)  # wA hung: issued again
    assert b.ids("wB", 1, now=11.0) == [job.job_id]
    assert b.book.accept(result(job, "wA"), "wA", now=12.0) == "accepted"  # wA came back first
    assert b.book.n_queued == 0 and b.ids("wA", 1, now=12.5) == []  # wB's lease is the check
    assert b.book.accept(result(job, "wB"), "wB", now=13.0) == "accepted"
    assert b.delivered() == [result(job, "wA")]
    assert len(b.kinds("spot-check-ok")) == 1


def test_a_check_that_fails_is_issued_again_like_any_job() -> None:
    b = spot_book(1, workers=("wA", "wB", "wC"))
    job = b.jobs[0]
    b.ids("wA", 1, now=0.0)
    b.book.accept(result(job, "wA"), "wA", now=1.0)
    b.ids("wB", 1, now=2.0)
    assert b.book.fail(JobFailure(run_id=RUN, job_id=job.job_id, error="boom"), "wB") == "accepted"
    assert [e.detail for e in b.kinds("reissued")] == ["failed"]
    assert b.ids("wA", 1, now=3.0) == [] and b.ids("wC", 1, now=3.0) == [job.job_id]


@pytest.mark.parametrize("seed", range(12))
def test_random_traffic_with_spot_checks_keeps_the_books_and_delivers_every_job_once(seed: int) -> None:
    """Leases, results (late ones too), expiry, workers coming and going, in a random order: every
    job open is queued or in flight, no worker gets the check of its own result, and in the end
    every job reaches the reader exactly once, as the fake computes it."""
    rng = random.Random(seed)
    workers = ["w0", "w1", "w2"]
    b = spot_book(30, fraction=0.5, workers=tuple(workers))
    by_id = {j.job_id: j for j in b.jobs}
    firsts: dict[str, str] = {}  # job -> the worker whose copy was held
    holding: dict[str, set[str]] = {w: set() for w in workers}  # what each worker was given
    now = 1.0
    for _ in range(400):
        now += rng.uniform(0.0, 2.0)
        w = rng.choice(workers)
        op = rng.random()
        if op < 0.35:
            for job in b.book.take(w, rng.randint(1, 3), now):
                assert firsts.get(job.job_id) != w, "a check went to the worker it checks"
                holding[w].add(job.job_id)
        elif op < 0.75 and holding[w]:
            job_id = rng.choice(sorted(holding[w]))
            holding[w].discard(job_id)
            b.book.accept(result(by_id[job_id], w), w, now)
        elif op < 0.8:
            b.book.worker_left(w)
            b.book.worker_joined(w)
            b.book.take(w, 0, now)
        else:
            b.book.expire(now)
        firsts.update({e.job_id: e.worker for e in b.kinds("spot-check-queued")})
        st = b.book.stats(now, now)
        assert st.jobs_queued + st.jobs_in_flight + st.jobs_done == st.jobs_total
    while b.batch.remaining:  # honest, quick workers finish the batch
        now += 1.0
        b.book.expire(now)
        for w in workers:
            for job in b.book.take(w, 30, now):
                assert firsts.get(job.job_id) != w
                b.book.accept(result(job, w), w, now)
        firsts.update({e.job_id: e.worker for e in b.kinds("spot-check-queued")})
    got = b.delivered()
    assert sorted(r.job_id for r in got) == sorted(by_id)  # type: ignore[union-attr]
    assert all(r == result(by_id[r.job_id], r.worker) for r in got)  # type: ignore[union-attr]
    st = b.book.stats(now, now)
    assert st.spot_mismatches == 0 and st.spot_checked + st.spot_unchecked == len(
        {j for j in by_id if selected(RUN, j, 0.5)})


def test_a_worker_that_cannot_build_the_config_is_excluded_and_its_failure_does_not_count_once_others_can() -> None:
    """A worker of another robot or version reports its jobs as incompatible: it gets no more jobs of
    the run (one event, one reason), and once another worker has delivered a result its reports
    requeue the job without counting; before that they count, so that a config nobody can build
    still ends the run."""
    b = Book(3, max_failures=2)
    [j0] = b.book.take("good", 1, now=0.0)
    assert b.book.accept(result(j0, "good"), "good", now=0.1) == "accepted"
    [j1] = b.book.take("odd", 1, now=0.2)
    why = "config 1234: the robot file differs"
    assert b.book.fail(JobFailure(run_id=RUN, job_id=j1.job_id, error=why, incompatible=True), "odd") == "accepted"
    assert b.book.excluded("odd") == why and b.book.excluded("good") is None
    assert [e.worker for e in b.kinds("worker-excluded")] == ["odd"]
    assert b.ids("odd", 5, now=0.3) == [] and not b.book.available_to("odd")
    assert b.ids("good", 5, now=0.3) == [j1.job_id, b.jobs[2].job_id], "the job is queued again, first"
    assert not any(isinstance(x, JobFailedError) for x in b.delivered())

    early = Book(1, max_failures=2)
    for w in ("odd1", "odd2"):
        [j] = early.book.take(w, 1, now=0.0)
        early.book.fail(JobFailure(run_id=RUN, job_id=j.job_id, error=why, incompatible=True), w)
    [failed] = early.delivered()
    assert isinstance(failed, JobFailedError) and len(failed.errors) == 2
