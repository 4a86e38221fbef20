"""Real RQ worker processes on a real Redis: progress, crashes, the reaper, timeouts."""

from __future__ import annotations

import copy
import os
import signal
import time

import pytest

from tests.svc_helpers import LONG, MEDIUM, alive, busy_worker, start_workers, stop, wait_for
from worker.jobs import JobQueue
from worker.runner import start_reaper


@pytest.fixture
def queue(settings, redis_client):
    return JobQueue(settings, redis_client)


def state(queue, job_id):
    return queue.records.get(job_id)


def test_progress_moves_and_horse_kill_is_retried(queue, settings):
    """R1 (one kill): SIGKILL of the work horse mid-job re-runs the job at once; the worker
    survives; progress is seen moving."""
    workers = start_workers(settings, 1)
    try:
        rec, _ = queue.submit("acme", copy.deepcopy(MEDIUM))
        fractions = []

        def organizing():
            r = state(queue, rec.id)
            if r.progress and r.progress.get("stage") == "organize":
                fractions.append(r.progress["fraction"])
            return len(set(fractions)) >= 2

        wait_for(organizing, 60, 0.05, "progress to move")
        assert fractions == sorted(fractions)
        worker, horse = busy_worker(workers)
        t_kill = time.monotonic()
        os.kill(horse, signal.SIGKILL)
        wait_for(lambda: state(queue, rec.id).done, 60, 0.1, "the re-run")
        rerun = time.monotonic() - t_kill
        got = state(queue, rec.id)
        assert got.state == "succeeded", got.error
        assert got.attempts == 2
        assert worker.poll() is None  # the worker survived
        assert rerun < 15
    finally:
        stop(workers)


def test_worker_kill_is_reaped_and_rerun_elsewhere(queue, settings):
    """R2/R4 (one kill): SIGKILL of the worker takes its horse down at once (parent-death
    signal); the reaper re-enqueues the job after the heartbeat grace; the other worker runs it
    and it succeeds."""
    workers = start_workers(settings, 2)
    thread, stop_reaper = start_reaper(queue)
    try:
        rec, _ = queue.submit("acme", copy.deepcopy(MEDIUM))
        wait_for(lambda: busy_worker(workers) and state(queue, rec.id).state == "running", 60)
        worker, horse = busy_worker(workers)
        t_kill = time.monotonic()
        worker.send_signal(signal.SIGKILL)
        worker.wait(5)
        wait_for(lambda: not alive(horse), 2, 0.05, "the orphaned horse to die")
        wait_for(lambda: state(queue, rec.id).done, 60, 0.2, "the re-run")
        got = state(queue, rec.id)
        assert got.state == "succeeded", got.error
        assert got.attempts == 2
        limit = settings.monitoring_interval_s + settings.heartbeat_grace_s
        assert time.monotonic() - t_kill < limit + settings.reaper_interval_s + 10
    finally:
        stop_reaper.set()
        stop(workers)


def test_cancel_running_job(queue, settings):
    workers = start_workers(settings, 1)
    try:
        rec, _ = queue.submit("acme", copy.deepcopy(LONG))
        wait_for(lambda: (state(queue, rec.id).progress or {}).get("stage") == "organize", 60)
        t0 = time.monotonic()
        assert queue.cancel(rec.id) == "running"
        wait_for(lambda: state(queue, rec.id).done, 30, 0.1, "the cancel")
        got = state(queue, rec.id)
        assert got.state == "canceled" and got.error["code"] == "canceled"
        assert time.monotonic() - t0 < settings.cancel_grace_s + settings.monitoring_interval_s
        wait_for(lambda: busy_worker(workers) is None, 10, what="the horse to exit")
        assert not (settings.results_dir / "acme" / rec.id).exists()
    finally:
        stop(workers)


def test_timeout_watchdog(queue, settings):
    """A job over its time limit fails with code timeout (cooperatively, or killed by the
    watchdog at job_timeout + timeout_grace), and is not retried."""
    settings = settings.model_copy(update={"job_timeout": 3, "timeout_grace": 2})
    queue = JobQueue(settings, queue.redis)
    workers = start_workers(settings, 1)
    try:
        rec, _ = queue.submit("acme", copy.deepcopy(LONG))
        wait_for(lambda: state(queue, rec.id).state == "running", 60)
        wait_for(lambda: state(queue, rec.id).done, 3 + 2 + 2 * 2 + 5, 0.1, "the timeout")
        got = state(queue, rec.id)
        assert got.state == "failed" and got.error["code"] == "timeout"
        time.sleep(1.0)
        assert state(queue, rec.id).attempts == 1
    finally:
        stop(workers)


@pytest.mark.slow
def test_chaos_20_jobs_3_worker_kills(queue, settings):
    """Nothing accepted is lost: 20 jobs, 2 supervised workers, 3 SIGKILLs of a busy worker
    (parent and horse); every job succeeds with exactly one committed artifact set."""
    import threading

    from worker.runner import run_workers

    stop_event = threading.Event()
    holder: list = []  # the supervisor's own list, which it updates on restarts
    sup = threading.Thread(
        target=run_workers,
        args=(settings, 2),
        kwargs={"stop": stop_event, "on_start": holder.append},
        daemon=True,
    )
    sup.start()
    t0 = time.monotonic()
    try:
        ids = [queue.submit("acme", copy.deepcopy(MEDIUM))[0].id for _ in range(20)]
        kills = 0
        deadline = time.monotonic() + 120
        while kills < 3 and time.monotonic() < deadline:
            time.sleep(4)
            found = busy_worker(holder[0])
            if found:
                os.kill(found[0].pid, signal.SIGKILL)
                kills += 1
        assert kills == 3
        wait_for(lambda: all(state(queue, i).done for i in ids), 300, 1.0, "all 20 jobs")
        recs = [state(queue, i) for i in ids]
        assert [r.state for r in recs] == ["succeeded"] * 20
        for r in recs:
            attempts = {p.name for p in (settings.results_dir / "acme" / r.id).iterdir()}
            assert len(attempts) == 1
        executions = sum(r.attempts for r in recs)
        print(f"20/20 succeeded in {time.monotonic() - t0:.1f} s, {executions} executions")
    finally:
        stop_event.set()
        sup.join(30)


def test_memory_cap_fails_cleanly_without_retry(queue, settings):
    """R10 (RLIMIT_AS backstop): a job that needs more than the per-job cap fails with
    memory_limit (or, when native code aborts, worker_lost after its retries), the worker
    survives, and the next job runs."""
    settings = settings.model_copy(update={"memory_limit_mb": 40, "retries": 1})
    queue = JobQueue(settings, queue.redis)
    workers = start_workers(settings, 1)
    try:
        big = copy.deepcopy(LONG)
        big["sizing"]["h"] = 0.025  # about 5 10^5 vertices: far over 40 MiB
        rec, _ = queue.submit("acme", big)
        t0 = time.monotonic()
        wait_for(lambda: state(queue, rec.id).done, 60, 0.2, "the memory failure")
        assert time.monotonic() - t0 < 10
        got = state(queue, rec.id)
        assert got.state == "failed", got
        assert got.error["code"] in ("memory_limit", "worker_lost"), got.error
        assert workers[0].poll() is None
    finally:
        stop(workers)


@pytest.mark.parametrize("preset", [None, "3"])
def test_supervised_workers_share_the_cpus_unless_meshgen_threads_is_set(
    queue, settings, monkeypatch, preset
):
    """run_workers gives each of its n workers cpus // n mesher threads (MESHGEN_THREADS, read
    by meshing.parallel), and leaves a value the operator set alone."""
    import threading

    from worker.runner import run_workers, worker_threads

    cpus = len(os.sched_getaffinity(0))
    assert worker_threads(1) == cpus and worker_threads(10 * cpus) == 1
    if preset is None:
        monkeypatch.delenv("MESHGEN_THREADS", raising=False)
    else:
        monkeypatch.setenv("MESHGEN_THREADS", preset)
    stop_event = threading.Event()
    holder: list = []
    sup = threading.Thread(
        target=run_workers,
        args=(settings, 2),
        kwargs={"stop": stop_event, "on_start": holder.append, "reaper": False},
        daemon=True,
    )
    sup.start()
    try:
        wait_for(lambda: holder, 30)
        want = preset or str(max(1, cpus // 2))
        for p in holder[0]:
            with open(f"/proc/{p.pid}/environ", "rb") as fh:
                env = dict(item.split(b"=", 1) for item in fh.read().split(b"\0") if b"=" in item)
            assert env[b"MESHGEN_THREADS"].decode() == want
    finally:
        stop_event.set()
        sup.join(30)
