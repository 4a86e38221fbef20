"""Worker processes: RQ's forking worker with the service's liveness and resource rules.

:class:`MeshWorker` changes five things of ``rq.Worker`` (``shared/RELIABILITY.md`` section 5):

- the heartbeat grace is ``heartbeat_grace_s`` instead of RQ's hard-coded 60 s, so with the
  reaper a crashed worker's job is re-run within about grace + reaper interval;
- the work horse asks the kernel to SIGKILL it when its parent dies (``PR_SET_PDEATHSIG``), so
  no orphaned horse goes on running after its worker was killed;
- the horse runs under an address-space cap (``RLIMIT_AS``: the size at fork plus
  ``memory_limit_mb``), a backstop that turns a runaway allocation into a ``MemoryError``; a
  horse that dies in native code with its address space at the cap (a thread in the horse
  keeps the peak in memory shared with the worker) fails its job with ``memory_limit``, not
  retried;
- a watchdog, run with every heartbeat (``monitoring_interval_s``), SIGKILLs a horse that
  would exceed ``job_timeout + timeout_grace`` by the next check (SIGALRM cannot stop compiled
  code), whose cancel request is older than ``cancel_grace_s``, or whose job ended meanwhile,
  and records why; a horse killed for such a reason is not retried;
- a Redis outage does not end a busy worker (RQ lets the failed heartbeat quit it), and an
  idle one retries the connection every 2 s at most.

:func:`run_workers` supervises N such processes (``meshgen worker``, ``meshgen serve``),
restarts any that exit (a worker quits when Redis goes away) and runs the reaper.
"""

from __future__ import annotations

import ctypes
import logging
import mmap
import os
import resource
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable

from redis import Redis
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import TimeoutError as RedisTimeoutError
from rq import Worker
from rq.job import Job, JobStatus
from rq.serializers import JSONSerializer

from worker import tasks
from worker.jobs import JobQueue, lost_error
from worker.records import Records
from worker.settings import Settings

__all__ = ["MeshWorker", "main", "reaper_loop", "run_workers"]

log = logging.getLogger(__name__)

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        log.debug("PR_SET_PDEATHSIG is not available")


def _address_space() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")


MEMORY_MARGIN = 16 * 2**20
"""A horse that died within this much (or 2 %) of its address-space cap died of the cap."""


def _limit_memory(extra_mb: int, shared: mmap.mmap | None = None) -> None:
    if extra_mb <= 0:
        return
    try:
        limit = _address_space() + extra_mb * 2**20
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
        if shared is not None:
            struct.pack_into("q", shared, 0, limit)
    except (OSError, ValueError) as exc:  # pragma: no cover - platform without /proc
        log.warning("could not set the memory limit: %s", exc)


def _watch_address_space(shared: mmap.mmap, period: float = 0.02) -> None:
    """In the horse: a thread that keeps the peak address space in ``shared[8:16]``, so the
    parent can tell a death at the memory cap from other crashes."""

    def watch() -> None:
        peak = 0
        while True:
            try:
                size = _address_space()
            except OSError:  # pragma: no cover - no /proc
                return
            if size > peak:
                peak = size
                struct.pack_into("q", shared, 8, peak)
            time.sleep(period)

    threading.Thread(target=watch, name="address-space", daemon=True).start()


class MeshWorker(Worker):
    """``rq.Worker`` with the service's grace, watchdog and per-job limits (module docstring)."""

    max_connection_wait_time = 2.0
    """An idle worker retries a lost Redis every 1-2 s (RQ: up to 60 s), so it is back within
    seconds of a Redis restart."""

    def __init__(self, *args, settings: Settings | None = None, **kwargs):
        self.settings = settings or tasks.current_settings()
        kwargs.setdefault("serializer", JSONSerializer)
        kwargs.setdefault("job_monitoring_interval", self.settings.monitoring_interval_s)
        kwargs.setdefault("worker_ttl", self.settings.worker_ttl_s)
        kwargs.setdefault("default_result_ttl", self.settings.rq_result_ttl_s)
        super().__init__(*args, **kwargs)
        self.records = Records(self.connection, self.settings.key_prefix, self.settings.retention_s)

    @property
    def kill_after(self) -> float:
        """Seconds after its start at which the watchdog kills a horse still running: the
        first check past ``job_timeout + timeout_grace - monitoring_interval``, so the kill
        lands within ``job_timeout + timeout_grace`` whatever the phase of the checks."""
        s = self.settings
        return s.job_timeout + max(s.timeout_grace - float(self.job_monitoring_interval), 0.0)

    def get_heartbeat_ttl(self, job: Job, working_time: float = 0.0) -> int:
        period = float(self.job_monitoring_interval)
        if job.timeout and job.timeout > 0:
            period = min(job.timeout - working_time, period)
        return int(max(period, 1.0)) + self.settings.heartbeat_grace_s

    def fork_work_horse(self, job: Job, queue) -> None:
        # shared with the horse: its address-space cap and the peak it reached (bytes)
        self._vm = mmap.mmap(-1, 16)
        super().fork_work_horse(job, queue)

    def main_work_horse(self, job: Job, queue) -> None:
        _die_with_parent()
        _watch_address_space(self._vm)
        _limit_memory(self.settings.memory_limit_mb, self._vm)
        super().main_work_horse(job, queue)

    def handle_work_horse_killed(self, job: Job, retpid, ret_val, rusage) -> None:
        """A horse that died on its own (a signal, or exit without a result) with its address
        space at the cap ran out of memory in native code (glibc's "free(): invalid pointer"
        abort, OpenBLAS's exit): fail the job with memory_limit, so it is not retried."""
        super().handle_work_horse_killed(job, retpid, ret_val, rusage)
        vm = getattr(self, "_vm", None)
        if vm is None:
            return
        limit, peak = struct.unpack_from("qq", vm, 0)
        if limit > 0 and peak >= limit - max(MEMORY_MARGIN, limit // 50):
            mb = self.settings.memory_limit_mb
            log.warning(
                "job %s: work horse died at its memory cap (%s, %.0f of %.0f MiB)",
                job.id,
                ret_val,
                peak / 2**20,
                limit / 2**20,
            )
            self.records.finish(
                job.id,
                "failed",
                attempt=None,
                error={
                    "code": "memory_limit",
                    "message": f"the job needs more memory than the {mb} MiB limit per job",
                },
            )

    def maintain_heartbeats(self, job: Job, execution) -> None:
        try:
            self._watchdog(job)
        except (RedisConnectionError, RedisTimeoutError) as exc:
            log.warning("watchdog of job %s: Redis unavailable: %s", job.id, exc)
        except Exception:  # the heartbeat must go on
            log.exception("watchdog of job %s", job.id)
        try:
            super().maintain_heartbeats(job, execution)
        except (RedisConnectionError, RedisTimeoutError) as exc:
            # RQ would let this end the worker (RELIABILITY.md: both workers exited on a 3 s
            # outage); ride it out instead: the horse goes on, the next beat tries again
            log.warning("heartbeat of job %s: Redis unavailable: %s", job.id, exc)

    def _watchdog(self, job: Job) -> None:
        s = self.settings
        if not self.horse_pid:
            return
        fields = self.connection.hmget(
            self.records.key(job.id), "state", "cancel_requested", "finished_at"
        )
        state, cancel, finished = (v.decode() if v is not None else None for v in fields)
        now = time.time()
        started = job.started_at.timestamp() if job.started_at else now
        reason = None
        if state is None or state in ("succeeded", "failed", "canceled"):
            if finished is None or now - float(finished) > s.cancel_grace_s:
                reason = "its job ended or was deleted"
        elif cancel is not None and now - float(cancel) > s.cancel_grace_s:
            self.records.finish(
                job.id,
                "canceled",
                attempt=None,
                error={"code": "canceled", "message": "canceled on request (stopped by force)"},
            )
            reason = "it did not stop within the cancel grace"
        elif now - started > self.kill_after:
            self.records.finish(
                job.id,
                "failed",
                attempt=None,
                error={
                    "code": "timeout",
                    "message": f"the job ran longer than the {s.job_timeout} s limit",
                },
            )
            reason = "it exceeded the job timeout"
        if reason:
            log.warning("job %s: killing work horse %s: %s", job.id, self.horse_pid, reason)
            self.kill_horse(signal.SIGKILL)

    def handle_job_failure(
        self, job: Job, queue, started_job_registry=None, exc_string="", execution=None
    ):
        state = self.records.state(job.id)
        if state is None or state in ("succeeded", "failed", "canceled"):
            job.retries_left = 0  # nothing left to run: do not retry
        super().handle_job_failure(
            job,
            queue,
            started_job_registry=started_job_registry,
            exc_string=exc_string,
            execution=execution,
        )
        if job.get_status(refresh=False) == JobStatus.FAILED and state in ("queued", "running"):
            detail = exc_string.strip().split(";")[0] if exc_string else ""
            rec = self.records.get(job.id)
            self.records.finish(
                job.id,
                "failed",
                attempt=None,
                error=lost_error(rec.attempts if rec else 1, detail),
            )


WARM_UP_JOB = {
    "version": 1,
    "domain": {"type": "sphere", "center": [0, 0, 0], "radius": 1.0},
    "sizing": {"h": 0.5},
    "options": {"max_iterations": 2},
}


WARM_UP_MODULES = (
    "meshing.io",
    "meshing.quality",
    "meshing.reconstruct.readers",
    "rq.timeouts",
    "worker.uploads",
)
"""Modules the task imports lazily; loaded before any horse is forked."""


def warm_up() -> None:
    """Mesh a tiny job once, so every forked horse starts with the mesher's modules, shared
    libraries and compiled kernels loaded (before its memory cap, and without the delay)."""
    t0 = time.monotonic()
    try:
        import importlib

        from meshing import generate

        for name in WARM_UP_MODULES:
            importlib.import_module(name)
        from llvmlite import binding

        binding.ffi.lib  # noqa: B018 - maps libllvmlite.so now, not under the cap
        generate(WARM_UP_JOB)
    except Exception:  # a broken mesher must not keep the worker from serving
        log.exception("worker warm-up failed")
    log.info("worker warm-up took %.1f s", time.monotonic() - t0)


def wait_for_redis(redis: Redis, timeout: float = 60.0) -> None:
    """Wait until Redis answers (``meshgen serve`` starts the workers before its embedded Redis,
    so their warm-up overlaps its start); after ``timeout`` the worker starts anyway and RQ's
    own retries take over."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            redis.ping()
            return
        except (RedisConnectionError, RedisTimeoutError):
            if time.monotonic() > deadline:
                log.warning("Redis did not answer within %.0f s", timeout)
                return
            time.sleep(0.05)


def connect(settings: Settings) -> Redis:
    if not settings.redis_url:
        raise SystemExit("meshgen worker: MESHGEN_REDIS_URL is not set")
    return Redis.from_url(settings.redis_url, health_check_interval=30)


def main(argv: list[str] | None = None) -> None:
    """One worker process on ``MESHGEN_REDIS_URL`` (``python -m worker``)."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m worker")
    ap.add_argument("--burst", action="store_true", help="quit when the queue is empty")
    ap.add_argument("--name", default=None)
    args = ap.parse_args(argv)
    settings = Settings()
    tasks.configure(settings)
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(process)d %(name)s %(levelname)s %(message)s"
    )
    redis = connect(settings)
    warm_up()
    wait_for_redis(redis)
    w = MeshWorker([settings.queue], connection=redis, settings=settings, name=args.name)
    w.work(burst=args.burst, logging_level="INFO", with_scheduler=False)


def reaper_loop(queue: JobQueue, stop: threading.Event) -> None:
    """Call :meth:`JobQueue.reap` every ``reaper_interval_s`` until ``stop`` is set."""
    while not stop.wait(queue.settings.reaper_interval_s):
        try:
            queue.reap()
        except Exception as exc:  # Redis away: try again next period
            log.warning("reaper: %s", exc)


def start_reaper(queue: JobQueue) -> tuple[threading.Thread, threading.Event]:
    stop = threading.Event()
    thread = threading.Thread(target=reaper_loop, args=(queue, stop), name="reaper", daemon=True)
    thread.start()
    return thread, stop


def worker_command() -> list[str]:
    return [sys.executable, "-m", "worker"]


def _kill_with_parent() -> None:  # in the child, between fork and exec
    try:
        ctypes.CDLL(None).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        pass


def _spawn(env: dict[str, str]) -> subprocess.Popen:
    """A worker process that is SIGKILLed if its supervisor dies (its horse dies with it).

    A supervisor that dies without stopping its workers crashed (a clean stop is
    :func:`stop_processes`): the reaper re-runs their jobs once the service is back. With
    SIGTERM (a warm shutdown) an orphaned worker went on meshing its job to the end, unable to
    commit it (an embedded Redis comes back on another port) but taking the CPU the restart
    needs: after ``meshgen serve`` was SIGKILLed, two such horses held both cores for 5 s and
    the restarted service answered 5 s later than it does without them."""
    return subprocess.Popen(worker_command(), env=env, preexec_fn=_kill_with_parent)


def worker_threads(n: int) -> int:
    """Threads per worker process when ``n`` share this machine's usable CPUs (at least 1)."""
    from meshing.parallel import usable_cpus

    return max(1, usable_cpus() // max(n, 1))


def run_workers(
    settings: Settings,
    n: int,
    *,
    stop: threading.Event,
    reaper: bool = True,
    on_start: Callable[[list[subprocess.Popen]], None] | None = None,
) -> None:
    """Run ``n`` worker processes until ``stop`` is set, restarting any that exit; then stop
    them (SIGTERM: a warm shutdown that lets the current job finish for up to 5 s, then
    SIGKILL; a job cut short is re-run by the reaper later)."""
    env = {**os.environ, **settings.environ(), "OPENBLAS_NUM_THREADS": "1"}
    # the cores shared out among the workers (meshing.parallel): one worker meshes on all of
    # them, n workers on n cores get one each instead of n threads fighting for every core
    env.setdefault("MESHGEN_THREADS", str(worker_threads(n)))
    procs: list[subprocess.Popen] = []
    backoff = [0.0] * n
    for _ in range(n):
        procs.append(_spawn(env))
    if on_start is not None:
        on_start(procs)
    reaper_stop = None
    if reaper:
        _, reaper_stop = start_reaper(JobQueue(settings, connect(settings)))
    try:
        while not stop.wait(0.5):
            for i, p in enumerate(procs):
                if p.poll() is not None and time.monotonic() >= backoff[i]:
                    log.warning("worker %d exited with %s; restarting", p.pid, p.returncode)
                    procs[i] = _spawn(env)
                    backoff[i] = time.monotonic() + 2.0
    finally:
        if reaper_stop is not None:
            reaper_stop.set()
        stop_processes(procs)


def stop_processes(procs: list[subprocess.Popen], timeout: float = 5.0) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout
    for p in procs:
        try:
            p.wait(max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
