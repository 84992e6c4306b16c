"""The job book's rules, by calling it: no Zenoh session, no thread, time passed in as `now` (s).

Each test drives one rule of master/dispatch/book.py with a clock it sets itself, and checks what
the book hands out, what it acks, what reaches the batch's reader and what it reports.
"""

from __future__ import annotations

import queue

import pytest
from fake_eval import CFG, FakeEvaluator, make_jobs

from common.messages import EvalJob, EvalResult
from common.protocol import JobFailure
from master.dispatch import Batch, DispatchEvent, JobBook, JobFailedError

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
