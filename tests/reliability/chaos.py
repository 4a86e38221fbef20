"""Fault scenarios on real Redis servers and real worker processes, shared by the CI tests
(``tests/reliability/test_chaos.py``) and the full profile (``bench/reliability.py``). Each
returns its figures as a dict; the callers assert on them or print them.

- :func:`kill_storm` (R1, R2): jobs on two supervised workers while work horses and whole
  workers are SIGKILLed; per kill, the time until the job's next attempt started;
- :func:`redis_restart` (R6): a Redis server of our own (append-only) SIGKILLed and restarted
  with jobs queued and running;
- :func:`serve_restart` (R8): ``meshgen serve`` on its embedded Redis killed (with its Redis)
  and started again.
"""

from __future__ import annotations

import copy
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import httpx
from redis import Redis

from tests.conftest import SAMPLE
from tests.svc_helpers import alive, children, sphere_job, wait_for
from worker.jobs import JobQueue

RUNNING_JOB = sphere_job(0.14, 100)
"""A job of several seconds, to be running when a fault hits."""


STORM_JOB = sphere_job(0.3, 40)
"""A job of about a second (the storm's 50)."""


class Supervised:
    """``run_workers`` (N workers restarted when they exit, plus the reaper) in a thread."""

    def __init__(self, settings, n: int = 2) -> None:
        from worker.runner import run_workers

        self.stop = threading.Event()
        self.holder: list[list[subprocess.Popen]] = []
        self.thread = threading.Thread(
            target=run_workers,
            args=(settings, n),
            kwargs={"stop": self.stop, "on_start": self.holder.append},
            daemon=True,
        )
        self.thread.start()
        wait_for(lambda: self.holder, 30, 0.05, "the workers")

    @property
    def procs(self) -> list[subprocess.Popen]:
        return self.holder[0]

    def close(self) -> None:
        self.stop.set()
        self.thread.join(30)


def _current_job(redis: Redis, queue, pid: int) -> str | None:
    from rq import Worker

    for w in Worker.all(connection=redis, queue=queue):
        if w.pid == pid:
            return w.get_current_job_id()
    return None


def _result_sets(settings, tenant: str, job_id: str) -> list[str]:
    root = settings.results_dir / tenant / job_id
    return sorted(p.name for p in root.iterdir()) if root.is_dir() else []


def kill_storm(settings, redis: Redis, n_jobs: int = 50, kills: int = 5) -> dict:
    """R1/R2: ``n_jobs`` jobs, ``kills`` SIGKILLs of different jobs' processes, alternating
    between a work horse (R1) and its whole worker (R2) every few seconds; returns per-kill
    re-run delays and the outcome."""
    settings = settings.model_copy(update={"rate_limit_per_min": 0, "max_active_jobs": 0})
    queue = JobQueue(settings, redis)
    sup = Supervised(settings, 2)
    t0 = time.monotonic()
    rerun: dict[str, list[float]] = {"horse": [], "worker": []}
    try:
        ids = [queue.submit("acme", copy.deepcopy(STORM_JOB))[0].id for _ in range(n_jobs)]
        done = 0
        hit: set[str] = set()
        deadline = time.monotonic() + 60 * max(1, n_jobs // 10)
        while done < kills and time.monotonic() < deadline:
            time.sleep(2.5)
            kind = "horse" if done % 2 == 0 else "worker"
            target = None
            for p in sup.procs:
                kids = children(p.pid) if p.poll() is None else []
                job_id = _current_job(redis, queue.queue, p.pid) if kids else None
                if kids and job_id and job_id not in hit:  # 5 kills of 5 different jobs
                    rec = queue.records.get(job_id)
                    if rec is not None and rec.state == "running" and rec.attempts > 0:
                        target = (p, kids[0], job_id, rec.attempts)
                        break
            if target is None:
                continue
            worker, horse, job_id, attempts = target
            hit.add(job_id)
            t_kill = time.monotonic()
            os.kill(horse if kind == "horse" else worker.pid, signal.SIGKILL)
            if kind == "worker":
                wait_for(lambda h=horse: not alive(h), 5, 0.02, "the orphaned horse to die")

            def rerun_started(job_id=job_id, attempts=attempts):
                rec = queue.records.get(job_id)
                return rec is not None and (rec.attempts > attempts or rec.done)

            wait_for(rerun_started, 120, 0.05, f"the re-run of {job_id}")
            rerun[kind].append(time.monotonic() - t_kill)
            done += 1
        wait_for(
            lambda: all(queue.records.get(i).done for i in ids),
            120 + 10 * n_jobs,
            0.5,
            f"all {n_jobs} jobs",
        )
        recs = [queue.records.get(i) for i in ids]
        sets = [_result_sets(settings, "acme", i) for i in ids]
        temp = [p for p in settings.results_dir.rglob("*") if p.name.startswith(".")]
        return {
            "jobs": n_jobs,
            "kills": done,
            "succeeded": sum(r.state == "succeeded" for r in recs),
            "one_result_set": sum(
                len(s) == 1 and s[0] == f"a{r.attempts}" for s, r in zip(sets, recs, strict=True)
            ),
            "executions": sum(r.attempts for r in recs),
            "mismatched": [
                (r.id, r.state, r.attempts, s)
                for s, r in zip(sets, recs, strict=True)
                if not (len(s) == 1 and s[0] == f"a{r.attempts}")
            ],
            "rerun_horse_s": rerun["horse"],
            "rerun_worker_s": rerun["worker"],
            "temp_files": len(temp),
            "seconds": time.monotonic() - t0,
        }
    finally:
        sup.close()


def redis_restart(
    settings,
    workdir: Path,
    n_queued: int = 100,
    n_running: int = 2,
    down_s: float = 3.0,
    finish: bool = True,
) -> dict:
    """R6: our own append-only Redis with ``n_running`` jobs running and ``n_queued`` queued is
    SIGKILLed, left down ``down_s``, restarted on the same port and files; returns how many
    accepted jobs survived, when the workers resumed and how the jobs ended. Without
    ``finish``, the queued jobs still queued once :data:`SAMPLED` of them succeeded after the
    restart are canceled (the CI profile; the running ones always run to their end)."""
    from worker.embedded import EmbeddedRedis

    server = EmbeddedRedis(workdir / "redis").start()
    settings = settings.model_copy(
        update={"redis_url": server.url, "rate_limit_per_min": 0, "max_active_jobs": 0}
    )
    redis = Redis.from_url(server.url)
    queue = JobQueue(settings, redis)
    sup = Supervised(settings, n_running)
    try:
        running = [queue.submit("acme", copy.deepcopy(RUNNING_JOB))[0].id for _ in range(n_running)]
        wait_for(
            lambda: all(queue.records.get(i).state == "running" for i in running),
            60,
            0.05,
            "the running jobs",
        )
        queued = [queue.submit("acme", copy.deepcopy(SAMPLE))[0].id for _ in range(n_queued)]
        time.sleep(1.5)  # appendfsync everysec: what was acknowledged a second ago is on disk
        server.kill()
        time.sleep(down_s)
        server.start()
        t_up = time.time()
        redis = Redis.from_url(server.url)
        queue = JobQueue(settings, redis)
        recs = [queue.records.get(i) for i in running + queued]
        survived = sum(r is not None for r in recs[n_running:])
        in_rq = queue.queue_length()

        def resumed():  # a worker wrote to Redis again: progress, a start or a commit
            seen = [
                r.updated_at
                for r in (queue.records.get(i) for i in running + queued)
                if r is not None and r.updated_at > t_up
            ]
            return min(seen) if seen else None

        first = wait_for(resumed, 60, 0.05, "a worker to write to Redis again")
        _drain(queue, running, queued, finish)
        recs = [queue.records.get(i) for i in running + queued]
        return {
            "queued": n_queued,
            "running": n_running,
            "survived": survived,
            "in_queue_after_restart": in_rq,
            "resumed_after_s": first - t_up,
            "succeeded": sum(r.state == "succeeded" for r in recs),
            "canceled": sum(r.state == "canceled" for r in recs),
            "running_attempts": [r.attempts for r in recs[:n_running]],
        }
    finally:
        sup.close()
        server.stop()


SAMPLED = 6
"""Queued jobs that must succeed after a restart before the CI profile cancels the rest."""


def _drain(queue: JobQueue, running: list[str], queued: list[str], finish: bool) -> None:
    """Wait for every job to end, or (without ``finish``) for the running ones and
    :data:`SAMPLED` queued ones, then cancel the queued rest."""
    if not finish:

        def sampled():
            return sum(queue.records.get(i).state == "succeeded" for i in queued) >= SAMPLED

        wait_for(sampled, 120, 0.2, f"{SAMPLED} queued jobs to succeed")
        for i in queued:
            if queue.records.get(i).state == "queued":
                queue.cancel(i)
    wait_for(
        lambda: all(queue.records.get(i).done for i in running + queued),
        60 + 2 * len(queued),
        0.5,
        "every job",
    )


def serve_restart(
    workdir: Path, n_queued: int = 100, n_running: int = 2, finish: bool = True
) -> dict:
    """R8: ``meshgen serve`` on its embedded Redis (append-only, in the data directory) with
    jobs running and queued: the service and its Redis are SIGKILLed, the service is started
    again; returns how many accepted jobs survived and when the workers resumed."""
    from tests.service.conftest import serve_env, start_serve, wait_ready
    from worker.embedded import free_port

    env = serve_env(
        workdir / "data", None, MESHGEN_RATE_LIMIT_PER_MIN="0", MESHGEN_MAX_ACTIVE_JOBS="0"
    )
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    proc = start_serve(env, port, workers=n_running)
    try:
        wait_ready(url, proc)
        with httpx.Client(base_url=url, timeout=30) as c:
            running = [c.post("/v1/jobs", json=RUNNING_JOB).json()["id"] for _ in range(n_running)]
            wait_for(
                lambda: all(c.get(f"/v1/jobs/{i}").json()["state"] == "running" for i in running),
                60,
                0.1,
                "the running jobs",
            )
            queued = []
            for _ in range(n_queued):
                r = c.post("/v1/jobs", json=SAMPLE)
                assert r.status_code == 202, r.text
                queued.append(r.json()["id"])
        time.sleep(1.5)  # appendfsync everysec
        redis_pid = next(p for p in children(proc.pid) if b"redis-server" in _cmdline(p))
        os.kill(redis_pid, signal.SIGKILL)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        wait_for(lambda: not alive(redis_pid), 5, 0.05, "the embedded Redis to be gone")
        t_start = time.time()  # the restart: from here the workers must resume within 10 s
        proc = start_serve(env, port, workers=n_running)
        wait_ready(url, proc, workers=False)
        t_api = time.time()  # the API answers: its embedded Redis is back
        from datetime import datetime

        def at(doc: dict, key: str) -> float | None:
            if not doc.get(key):
                return None
            return datetime.fromisoformat(doc[key].replace("Z", "+00:00")).timestamp()

        with httpx.Client(base_url=url, timeout=30) as c:
            states = [c.get(f"/v1/jobs/{i}") for i in running + queued]
            survived = sum(r.status_code == 200 for r in states[n_running:])

            def resumed():
                # the first attempt started after the restart: a queued job, or a re-run of
                # one that was running (its started_at is that of its latest attempt)
                starts = [at(c.get(f"/v1/jobs/{i}").json(), "started_at") for i in running + queued]
                starts = [t for t in starts if t is not None and t > t_start]
                return min(starts) if starts else None

            first_t = wait_for(resumed, 60, 0.1, "a worker to start a job after the restart")

            if not finish:

                def sampled():
                    docs = [c.get(f"/v1/jobs/{i}").json() for i in queued]
                    return sum(d["state"] == "succeeded" for d in docs) >= SAMPLED

                wait_for(sampled, 120, 0.5, f"{SAMPLED} queued jobs to succeed")
                for i in queued:
                    if c.get(f"/v1/jobs/{i}").json()["state"] == "queued":
                        c.post(f"/v1/jobs/{i}:cancel")

            def all_done():
                docs = [c.get(f"/v1/jobs/{i}").json() for i in running + queued]
                return docs if all(d["done"] for d in docs) else None

            docs = wait_for(all_done, 60 + 2 * n_queued, 1.0, "every job")
        redis_child = next(p for p in children(proc.pid) if b"redis-server" in _cmdline(p))
        proc.send_signal(signal.SIGINT)
        proc.wait(30)
        return {
            "queued": n_queued,
            "running": n_running,
            "survived": survived,
            "resumed_after_s": first_t - t_start,
            "restart_s": t_api - t_start,
            "succeeded": sum(d["state"] == "succeeded" for d in docs),
            "canceled": sum(d["state"] == "canceled" for d in docs),
            "orphan_redis": alive(redis_child),
        }
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""
