"""R13: a job whose RQ step failed, was abandoned, or waits for a dependency that failed never
stays queued or running: its record fails within the reaper period + 5 s."""

from __future__ import annotations

import copy
import signal
import time

from rq import Retry

from tests.conftest import SAMPLE
from tests.svc_helpers import MEDIUM, busy_worker, start_workers, stop, wait_for
from worker.jobs import JobQueue
from worker.runner import start_reaper


def test_r13_failed_dependency_fails_the_job(settings, redis_client):
    queue = JobQueue(settings, redis_client)
    workers = start_workers(settings, 1)
    _, stop_reaper = start_reaper(queue)
    try:
        rec = queue.records.create("acme", copy.deepcopy(SAMPLE))
        parent = queue.queue.enqueue_call(
            "tests.reliability.native.boom", args=(rec.id,), job_id=f"{rec.id}-step"
        )
        queue.queue.enqueue_call(
            "worker.tasks.run_job",
            args=(rec.id,),
            job_id=rec.id,
            depends_on=parent,
            retry=Retry(max=1),
        )
        wait_for(lambda: parent.get_status(refresh=True) == "failed", 60, 0.05, "the step")
        t_failed = time.monotonic()
        wait_for(lambda: queue.records.get(rec.id).done, 60, 0.05, "the dependent job")
        took = time.monotonic() - t_failed
        got = queue.records.get(rec.id)
        assert got.state == "failed" and got.error["code"] == "dependency_failed", got
        assert got.attempts == 0
        assert took <= settings.reaper_interval_s + 5, took
        print(
            f"R13: the dependent of a failed step failed {took:.1f} s after it "
            f"(reaper period {settings.reaper_interval_s:g} s), never deferred for ever"
        )
    finally:
        stop_reaper.set()
        stop(workers)


def test_r13_abandoned_without_retries_fails_the_job(settings, redis_client):
    """A worker SIGKILLed mid-job with no retries left: the job fails (worker_lost) within
    heartbeat grace + monitoring interval + reaper period + 5 s, not left running."""
    settings = settings.model_copy(update={"retries": 0})
    queue = JobQueue(settings, redis_client)
    workers = start_workers(settings, 1)
    _, stop_reaper = start_reaper(queue)
    try:
        rec, _ = queue.submit("acme", copy.deepcopy(MEDIUM))
        wait_for(lambda: queue.records.get(rec.id).state == "running" and busy_worker(workers), 60)
        worker, _ = busy_worker(workers)
        t_kill = time.monotonic()
        worker.send_signal(signal.SIGKILL)
        wait_for(lambda: queue.records.get(rec.id).done, 90, 0.1, "the abandoned job")
        took = time.monotonic() - t_kill
        got = queue.records.get(rec.id)
        assert got.state == "failed" and got.error["code"] == "worker_lost", got
        limit = (
            settings.heartbeat_grace_s + settings.monitoring_interval_s + settings.reaper_interval_s
        )
        assert took <= limit + 5, (took, limit)
        print(f"R13: abandoned without retries: failed (worker_lost) {took:.1f} s after the kill")
    finally:
        stop_reaper.set()
        stop(workers)
