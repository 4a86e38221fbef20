"""R9 and R10 in real worker processes: a job stuck in compiled code is killed by the watchdog
within its timeout + 15 s; a job over its memory cap fails within 5 s with memory_limit, is
not retried, and the worker goes on serving."""

from __future__ import annotations

import copy
import time

from rq import Retry

from tests.conftest import SAMPLE
from tests.svc_helpers import alive, busy_worker, start_workers, stop, wait_for
from worker.jobs import JobQueue


def submit_task(queue: JobQueue, func: str, timeout: int) -> str:
    """A job record plus an RQ job that runs ``func`` instead of the mesher (same options as
    :meth:`JobQueue.submit`)."""
    rec = queue.records.create("acme", copy.deepcopy(SAMPLE))
    queue.queue.enqueue_call(
        func,
        args=(rec.id,),
        job_id=rec.id,
        timeout=timeout,
        retry=Retry(max=queue.settings.retries),
    )
    return rec.id


def stuck_job_is_killed(settings, redis_client, timeout: int = 5) -> dict:
    """R9 scenario; returns its figures."""
    s = settings.model_copy(update={"job_timeout": timeout, "timeout_grace": 15})
    queue = JobQueue(s, redis_client)
    workers = start_workers(s, 1)
    try:
        job_id = submit_task(queue, "tests.reliability.native.stuck_in_native", timeout)
        wait_for(lambda: busy_worker(workers), 60, 0.05, "the horse")
        _, horse = busy_worker(workers)
        wait_for(lambda: queue.records.get(job_id).state == "running", 30, 0.05)
        started = queue.records.get(job_id).started_at
        wait_for(lambda: not alive(horse), timeout + 15 + 30, 0.05, "the watchdog's kill")
        killed_after = time.time() - started
        wait_for(lambda: queue.records.get(job_id).done, 10, 0.05, "the record")
        rec = queue.records.get(job_id)
        time.sleep(2 * s.monitoring_interval_s)  # a retry would have started by now
        rec = queue.records.get(job_id)
        assert workers[0].poll() is None  # the worker survived
        follow, _ = queue.submit("acme", copy.deepcopy(SAMPLE))
        wait_for(lambda: queue.records.get(follow.id).done, 60, 0.1, "the next job")
        return {
            "killed_after_s": killed_after,
            "limit_s": timeout + 15,
            "state": rec.state,
            "code": (rec.error or {}).get("code"),
            "attempts": rec.attempts,
            "next_job": queue.records.get(follow.id).state,
        }
    finally:
        stop(workers)


def test_r9_job_stuck_in_compiled_code_is_killed(settings, redis_client):
    got = stuck_job_is_killed(settings, redis_client)
    assert got["killed_after_s"] <= got["limit_s"] + 1.0, got  # + the 50 ms polling here
    assert got["state"] == "failed" and got["code"] == "timeout", got
    assert got["attempts"] == 1 and got["next_job"] == "succeeded", got
    print(
        f"R9: stuck in compiled code with a 5 s timeout: killed {got['killed_after_s']:.1f} s "
        f"after its start (limit {got['limit_s']} s), failed/timeout, not retried, the worker "
        "ran the next job"
    )


def memory_job_fails(settings, redis_client, cap_mb: int = 120) -> dict:
    """R10 scenario: a sphere whose mesh needs about 600 MiB (5x ``cap_mb``: far over it, so
    the failure comes early in the run); returns its figures."""
    s = settings.model_copy(update={"memory_limit_mb": cap_mb, "retries": 2})
    queue = JobQueue(s, redis_client)
    workers = start_workers(s, 1)
    try:
        big = copy.deepcopy(SAMPLE)
        big["sizing"]["h"] = 0.03  # about 2 10^5 vertices: some 600 MiB at 3 KiB a vertex
        rec, _ = queue.submit("acme", big)
        wait_for(lambda: queue.records.get(rec.id).state == "running", 60, 0.05)
        started = queue.records.get(rec.id).started_at
        wait_for(lambda: queue.records.get(rec.id).done, 60, 0.05, "the memory failure")
        got = queue.records.get(rec.id)
        failed_after = got.finished_at - started
        time.sleep(2 * s.monitoring_interval_s)
        got = queue.records.get(rec.id)
        alive_after = workers[0].poll() is None
        follow, _ = queue.submit("acme", copy.deepcopy(SAMPLE))
        wait_for(lambda: queue.records.get(follow.id).done, 60, 0.1, "the next job")
        return {
            "failed_after_s": failed_after,
            "state": got.state,
            "code": (got.error or {}).get("code"),
            "attempts": got.attempts,
            "worker_alive": alive_after,
            "next_job": queue.records.get(follow.id).state,
            "cap_mb": cap_mb,
        }
    finally:
        stop(workers)


def test_r10_memory_cap_fails_fast_with_cause(settings, redis_client):
    got = memory_job_fails(settings, redis_client)
    assert got["state"] == "failed" and got["code"] == "memory_limit", got
    assert got["failed_after_s"] <= 5.0, got
    assert got["attempts"] == 1 and got["worker_alive"] and got["next_job"] == "succeeded", got
    print(
        f"R10: a job needing about 600 MiB under a {got['cap_mb']} MiB cap failed after "
        f"{got['failed_after_s']:.1f} s with memory_limit, 1 attempt, the worker alive and the "
        "next job succeeded"
    )
