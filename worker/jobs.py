"""The job queue as the API sees it: submit, cancel, delete, idempotency, and the reaper.

Submission writes our job record and the RQ job in one Redis transaction, with
``Retry(max=retries)``, so an accepted job always has both. The task is enqueued by its dotted
name, so this module does not import :mod:`worker.tasks` (nor numpy or the mesher).

The reaper (:meth:`JobQueue.reap`, run every ``reaper_interval_s`` by the API and by
``meshgen worker``; a Redis lock lets one process at a time do it) closes the gaps RQ leaves
(``shared/RELIABILITY.md`` section 5):

- ``StartedJobRegistry.cleanup()``, so a job whose worker died is re-enqueued (or, without
  retries left, failed) about ``heartbeat_grace_s`` after the last heartbeat instead of after
  RQ's 90 to 810 s;
- every record not yet ended is checked against RQ: a job RQ gave up on is failed with the cause,
  a job RQ lost is enqueued again, a record whose attempt went silent far beyond the job timeout
  is failed, and a job RQ keeps deferred behind a dependency that failed or vanished is failed
  with ``dependency_failed``;
- records past retention are deleted with their files, and so are uploads past retention
  (:func:`worker.uploads.expire_uploads`, which also frees their stored bytes).
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from typing import Any

from redis import Redis
from rq import Queue, Retry, Worker
from rq.exceptions import NoSuchJobError
from rq.job import Job, JobStatus
from rq.registry import StartedJobRegistry
from rq.serializers import JSONSerializer

from worker.limits import Limits, Refused
from worker.records import JobRecord, Records, new_job_id
from worker.settings import Settings
from worker.store import DirectoryStore, ResultStore
from worker.uploads import expire_uploads

__all__ = ["TASK", "IdempotencyConflict", "IdempotencyPending", "JobQueue", "Refused"]

log = logging.getLogger(__name__)

TASK = "worker.tasks.run_job"
"""The RQ task, by dotted name."""


class IdempotencyConflict(Exception):
    """The ``Idempotency-Key`` was used before with a different request body."""


class IdempotencyPending(Exception):
    """A request with the same ``Idempotency-Key`` is still being processed."""


def body_digest(data: Any) -> str:
    """SHA-256 of a JSON document in canonical form (sorted keys, no spaces)."""
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


class JobQueue:
    """Records, store and RQ queue of one deployment."""

    def __init__(self, settings: Settings, redis: Redis, store: ResultStore | None = None):
        self.settings = settings
        self.redis = redis
        self.records = Records(redis, settings.key_prefix, settings.retention_s)
        self.store = store or DirectoryStore(settings.results_dir)
        self.queue = Queue(settings.queue, connection=redis, serializer=JSONSerializer)
        self.limits = Limits(settings, redis)

    # submission -----------------------------------------------------------------------------

    def submit(
        self,
        tenant: str,
        spec: dict[str, Any],
        *,
        estimate: dict[str, Any] | None = None,
        webhook: str | None = None,
        idempotency_key: str | None = None,
    ) -> tuple[JobRecord, bool]:
        """Create and enqueue a job; returns ``(record, created)``. With an idempotency key, a
        repeated identical request returns the first job (``created`` False). A new job must
        pass the tenant's limits (:mod:`worker.limits`), else :class:`Refused` is raised."""
        if idempotency_key is None:
            return self._create(tenant, spec, estimate, webhook), True
        digest = body_digest({"spec": spec, "webhook": webhook})
        key = self.records.idem_key(tenant, hashlib.sha256(idempotency_key.encode()).hexdigest())
        ttl = self.settings.idempotency_ttl_s
        claim = json.dumps({"digest": digest, "job": None})
        deadline = time.monotonic() + 5.0
        while not self.redis.set(key, claim, nx=True, ex=ttl):
            raw = self.redis.get(key)
            if raw is None:
                continue  # expired between the two calls: claim again
            seen = json.loads(raw)
            if seen["digest"] != digest:
                raise IdempotencyConflict()
            if seen["job"] is not None:
                rec = self.records.get(seen["job"], tenant)
                if rec is not None:
                    return rec, False
                self.redis.delete(key)  # the job was deleted since: start anew
                continue
            if time.monotonic() > deadline:
                raise IdempotencyPending()
            time.sleep(0.02)
        try:
            rec = self._create(tenant, spec, estimate, webhook)
        except BaseException:
            self.redis.delete(key)
            raise
        self.redis.set(key, json.dumps({"digest": digest, "job": rec.id}), ex=ttl)
        return rec, True

    def _create(
        self, tenant: str, spec: dict[str, Any], estimate: dict | None, webhook: str | None
    ) -> JobRecord:
        job_id = new_job_id()
        self.limits.admit(tenant, job_id)  # raises Refused: 429 at the API
        try:
            with self.redis.pipeline() as pipe:
                self._enqueue(job_id, pipe)  # RQ starts the MULTI block, so it goes first
                rec = self.records.create(
                    tenant, spec, job_id=job_id, estimate=estimate, webhook=webhook, pipeline=pipe
                )
                pipe.execute()
        except BaseException:
            self.limits.release(tenant, job_id)
            raise
        return rec

    def _enqueue(self, job_id: str, pipeline: Any = None) -> None:
        s = self.settings
        self.queue.enqueue_call(
            TASK,
            args=(job_id,),
            job_id=job_id,
            timeout=s.job_timeout,
            result_ttl=s.rq_result_ttl_s,
            failure_ttl=int(s.retention_s),
            # a re-run after a crash goes to the head of the queue (R1: within seconds, not
            # behind every job queued since)
            retry=Retry(max=s.retries, enqueue_at_front=True) if s.retries > 0 else None,
            description=f"mesh job {job_id}",
            pipeline=pipeline,
        )

    # control --------------------------------------------------------------------------------

    def cancel(self, job_id: str) -> str:
        """Cancel a job: a queued one at once, a running one cooperatively (its worker kills it
        after ``cancel_grace_s`` if it does not stop). Returns the state after the request."""
        state = self.records.request_cancel(job_id)
        if state == "canceled":
            try:
                job = Job.fetch(job_id, connection=self.redis, serializer=JSONSerializer)
                if job.get_status() in (JobStatus.QUEUED, JobStatus.DEFERRED, JobStatus.SCHEDULED):
                    job.cancel()
            except (NoSuchJobError, Exception) as exc:  # the record is the truth
                log.debug("job %s: RQ cancel: %s", job_id, exc)
        return state

    def delete(self, rec: JobRecord) -> None:
        """Remove a job's record and files (a running job is canceled first)."""
        if not rec.done:
            self.cancel(rec.id)
        self.records.delete(rec.id)
        self.store.delete_job(rec.tenant, rec.id)
        try:
            Job.fetch(rec.id, connection=self.redis, serializer=JSONSerializer).delete()
        except Exception as exc:  # noqa: BLE001 - RQ's copy is optional
            log.debug("job %s: RQ delete: %s", rec.id, exc)

    # health ---------------------------------------------------------------------------------

    def workers_alive(self) -> int:
        return Worker.count(connection=self.redis, queue=self.queue)

    def queue_length(self) -> int:
        return self.queue.count

    # the reaper -----------------------------------------------------------------------------

    def _dependency_failed(self, job_id: str) -> bool:
        """Whether a deferred RQ job waits for a dependency that failed, was stopped or
        canceled, or is gone (RQ would leave it deferred for ever; RELIABILITY.md R13)."""
        try:
            job = Job.fetch(job_id, connection=self.redis, serializer=JSONSerializer)
        except NoSuchJobError:
            return False
        for dep_id in job.dependency_ids:
            dep_id = dep_id.decode() if isinstance(dep_id, bytes) else str(dep_id)
            try:
                dep = Job.fetch(dep_id, connection=self.redis, serializer=JSONSerializer)
            except NoSuchJobError:
                return True
            if dep.get_status() in (JobStatus.FAILED, JobStatus.STOPPED, JobStatus.CANCELED):
                return True
        return False

    def _drop_rq_job(self, job_id: str) -> None:
        try:
            Job.fetch(job_id, connection=self.redis, serializer=JSONSerializer).cancel()
        except Exception as exc:  # noqa: BLE001 - the record is the truth
            log.debug("job %s: RQ cancel: %s", job_id, exc)

    def reap(self) -> dict[str, int]:
        """One reaper pass (see the module docstring); returns what it did. Only one process
        at a time does the work; the others return an empty summary."""
        lock = f"{self.settings.key_prefix}:reaper-lock"
        ttl_ms = int(max(self.settings.reaper_interval_s * 2, 5) * 1000)
        if not self.redis.set(lock, "1", nx=True, px=ttl_ms):
            return {}
        try:
            return self._reap()
        finally:
            self.redis.delete(lock)

    def _reap(self) -> dict[str, int]:
        s = self.settings
        did = {"requeued": 0, "failed": 0, "expired": 0, "expired_uploads": 0}
        StartedJobRegistry(queue=self.queue, serializer=JSONSerializer).cleanup()
        now = time.time()
        silent_limit = s.job_timeout + s.timeout_grace + s.heartbeat_grace_s + 60
        for job_id in self.records.active_ids():
            rec = self.records.get(job_id)
            if rec is None:
                self.redis.srem(self.records.active_key, job_id)
                continue
            if rec.done:
                continue
            try:
                status = Job.fetch(job_id, connection=self.redis, serializer=JSONSerializer)
                status = status.get_status(refresh=False)
            except NoSuchJobError:
                status = None
            if status is None:
                if now - rec.updated_at > 30:  # not a submission still in flight
                    log.warning("job %s: missing from the queue; enqueued again", job_id)
                    self._enqueue(job_id)
                    did["requeued"] += 1
                continue
            if status == JobStatus.DEFERRED and self._dependency_failed(job_id):
                ok = self.records.finish(
                    job_id,
                    "failed",
                    attempt=None,
                    error={
                        "code": "dependency_failed",
                        "message": "a step this job waited for failed or vanished",
                    },
                )
                if ok:
                    self._drop_rq_job(job_id)
                did["failed"] += int(ok)
            elif status in (JobStatus.FAILED, JobStatus.STOPPED, JobStatus.CANCELED):
                if rec.cancel_requested:
                    ok = self.records.finish(
                        job_id,
                        "canceled",
                        attempt=None,
                        error={"code": "canceled", "message": "canceled on request"},
                    )
                else:
                    ok = self.records.finish(
                        job_id, "failed", attempt=None, error=lost_error(rec.attempts)
                    )
                did["failed"] += int(ok)
            elif rec.state == "running" and now - rec.updated_at > silent_limit:
                ok = self.records.finish(
                    job_id, "failed", attempt=None, error=lost_error(rec.attempts)
                )
                did["failed"] += int(ok)
        for tenant, job_id in self.records.expire_due(now):
            self.store.delete_job(tenant, job_id)
            did["expired"] += 1
        did["expired_uploads"] = len(expire_uploads(self.redis, self.store, s.key_prefix, now))
        if any(did.values()):
            log.info("reaper: %s", did)
        return did


def lost_error(attempts: int, detail: str = "") -> dict[str, str]:
    """The error of a job whose worker processes died on every attempt."""
    times = "once" if attempts == 1 else f"{attempts} times"
    message = f"the worker process running the job died {times}"
    if detail:
        message += f" ({detail})"
    return {"code": "worker_lost", "message": message}
