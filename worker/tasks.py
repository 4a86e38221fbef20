"""The RQ task: run one job and commit its result.

Enqueued by dotted name (``worker.tasks.run_job``) with the job id as its only argument, so the
API process never imports this module. One call is one *attempt*:

1. claim the job record (:meth:`worker.records.Records.start`); a job that already ended, or
   was deleted, is not run again (a retry after a crash whose first run did finish);
2. re-validate the stored description with :func:`meshing.spec.parse_job`;
3. run :func:`meshing.generate` with a progress callback that writes stage, iteration, fraction
   and the current minimum dihedral angle to the record (throttled), and a cancel callback that
   stops between iterations on a cancel request, a lost lease or the job timeout;
4. write every requested format, ``report.json`` and ``surface.json`` (the boundary surface for
   viewers) into the result store under this attempt, then commit the record with the lease;
   an attempt that lost its lease discards its files.

Every failure a job can cause is recorded with a code and a one-line cause, and the task returns
normally, so RQ does not retry it; RQ retries (``Retry``) only runs that never got here: a
killed work horse or a vanished worker. Full tracebacks go to the worker log only.
"""

from __future__ import annotations

import base64
import errno
import hashlib
import hmac
import json
import logging
import shutil
import tempfile
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from redis import Redis
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import TimeoutError as RedisTimeoutError

from worker.records import Records
from worker.settings import Settings
from worker.store import DirectoryStore, ResultStore
from worker.uploads import upload_resolver

__all__ = ["configure", "current_settings", "run_job", "surface_document", "volume_document"]

VOLUME_MAX_TETS = 500_000
"""Jobs with more tets get no ``volume.json`` (the web page then offers no clipping plane)."""

log = logging.getLogger(__name__)

MEDIA_TYPES = {
    "vtu": "application/xml",
    "msh": "text/plain",
    "mesh": "text/plain",
    "xdmf": "application/xml",
    "h5": "application/x-hdf5",
    "inp": "text/plain",
    "ply": "application/octet-stream",
    "stl": "model/stl",
    "json": "application/json",
}
"""Media type by file suffix."""

_settings: Settings | None = None


def configure(settings: Settings | None) -> None:
    """Settings the task uses in this process (the worker sets them; default: environment)."""
    global _settings
    _settings = settings


def current_settings() -> Settings:
    global _settings
    if _settings is None:
        _settings = Settings()
    return _settings


class _Stop(Exception):
    """Raised inside the cancel callback's caller when this attempt must stop."""


class _Attempt:
    """Progress and cancel callbacks of one attempt, throttled."""

    def __init__(self, records: Records, job_id: str, attempt: int, settings: Settings):
        self.records = records
        self.job_id = job_id
        self.attempt = attempt
        self.interval = settings.progress_interval_s
        self.timeout = settings.job_timeout
        self.t0 = time.monotonic()
        self.last_write = -1e9
        self.last_poll = -1e9
        self.last_stage = ""
        self.cancel_requested = False
        self.lease_lost = False
        self.timed_out = False
        self.latest: dict[str, Any] = {}

    def elapsed(self) -> float:
        return time.monotonic() - self.t0

    def _apply(self, answer: int) -> None:
        if answer < 0:
            self.lease_lost = True
        elif answer > 0:
            self.cancel_requested = True

    def write(self, doc: dict[str, Any], force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self.last_write < self.interval:
            return
        self.last_write = now
        self.last_poll = now
        try:
            self._apply(self.records.progress(self.job_id, self.attempt, doc))
        except (RedisConnectionError, RedisTimeoutError) as exc:  # progress is best effort
            log.warning("job %s: progress not written (Redis unavailable: %s)", self.job_id, exc)

    def on_progress(self, p: Any) -> None:
        extra = p.extra or {}
        doc = {
            "stage": p.stage,
            "iteration": p.iteration,
            "total": p.total,
            "fraction": round(float(p.fraction) * 0.95, 4),  # the export takes the last 5 %
            "min_dihedral": None if p.min_dihedral is None else round(float(p.min_dihedral), 3),
            "vertices": extra.get("vertices"),
            "tets": extra.get("tets"),
            "message": p.message,
            "elapsed_s": round(self.elapsed(), 3),
        }
        self.latest = doc
        self.write(doc, force=p.stage != self.last_stage)
        self.last_stage = p.stage

    def should_stop(self) -> bool:
        now = time.monotonic()
        if now - self.last_poll >= 0.25:
            self.last_poll = now
            try:
                field = self.records.redis.hmget(
                    self.records.key(self.job_id), "lease", "state", "cancel_requested"
                )
            except (RedisConnectionError, RedisTimeoutError):
                field = None  # Redis away: go on; the commit waits for it
            if field is not None:
                lease, state, cancel = (v.decode() if v is not None else None for v in field)
                if lease != str(self.attempt) or state != "running":
                    self.lease_lost = True
                if cancel:
                    self.cancel_requested = True
        if self.elapsed() > self.timeout:
            self.timed_out = True
        return self.cancel_requested or self.lease_lost or self.timed_out


COMMIT_PATIENCE_S = 60.0
"""How long an attempt waits for Redis to come back to commit its result."""


def _patiently(call: Callable[[], Any], what: str, patience: float = COMMIT_PATIENCE_S) -> Any:
    """``call()``, retried every second while Redis is unreachable, for up to ``patience`` s
    (a Redis restart must not cost a finished job its result; RELIABILITY.md R6)."""
    deadline = time.monotonic() + patience
    while True:
        try:
            return call()
        except (RedisConnectionError, RedisTimeoutError) as exc:
            if time.monotonic() > deadline:
                raise
            log.warning("%s: Redis unavailable (%s); retrying", what, exc)
            time.sleep(1.0)


def _error(code: str, message: str, errors: list[tuple[str, str]] | None = None) -> dict:
    doc: dict[str, Any] = {"code": code, "message": message}
    if errors:
        doc["errors"] = [{"path": p, "message": m} for p, m in errors[:20]]
    return doc


def surface_document(result: Any) -> dict[str, Any]:
    """The boundary surface for viewers: positions of the boundary vertices only (reindexed),
    triangles, their tags, and per-face quality (triangle shape ``4 sqrt(3) A / sum(l^2)``, 1
    for an equilateral triangle, and the minimum dihedral angle of the tet each face belongs to).
    """
    from meshing.quality import boundary_faces, dihedral_angles

    points = np.asarray(result.points, dtype=np.float64)
    faces = np.asarray(result.faces, dtype=np.int64).reshape(-1, 3)
    tags = np.asarray(result.face_tags, dtype=np.int64)
    used, inverse = np.unique(faces, return_inverse=True)
    tri = inverse.reshape(-1, 3)
    p = points[faces]
    e = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 1], p[:, 0] - p[:, 2]], axis=1)
    area = 0.5 * np.linalg.norm(np.cross(e[:, 0], -e[:, 2]), axis=1)
    l2 = np.einsum("ijk,ijk->i", e, e)
    shape = np.where(l2 > 0, 4.0 * np.sqrt(3.0) * area / np.maximum(l2, 1e-300), 0.0)
    tet_min = np.full(len(faces), np.nan)
    if len(faces) and len(result.tets):
        bf, owner = boundary_faces(result.tets)
        mins = dihedral_angles(points, result.tets).min(axis=1)
        where = {tuple(sorted(f)): o for f, o in zip(bf.tolist(), owner.tolist(), strict=True)}
        idx = np.array([where.get(tuple(sorted(f)), -1) for f in faces.tolist()], dtype=np.int64)
        ok = idx >= 0
        tet_min[ok] = mins[idx[ok]]
    return {
        "version": 1,
        "positions": np.round(points[used], 7).reshape(-1).tolist(),
        "triangles": tri.reshape(-1).tolist(),
        "tags": tags.tolist(),
        "tag_names": {str(k): v for k, v in sorted(result.tag_names.items())},
        "quality": {
            "triangle_shape": np.round(shape, 4).tolist(),
            "tet_min_dihedral_deg": [None if np.isnan(v) else round(float(v), 3) for v in tet_min],
        },
    }


def volume_document(result: Any) -> dict[str, Any]:
    """All points and tets for the web page's clipping plane: flat ``positions`` (3 per point),
    ``tets`` (4 per tet, positively oriented) and the minimum dihedral angle of each tet."""
    from meshing.quality import dihedral_angles

    points = np.asarray(result.points, dtype=np.float64)
    tets = np.asarray(result.tets, dtype=np.int64).reshape(-1, 4)
    mins = dihedral_angles(points, tets).min(axis=1) if len(tets) else np.zeros(0)
    return {
        "version": 1,
        "positions": np.round(points, 7).reshape(-1).tolist(),
        "tets": tets.reshape(-1).tolist(),
        "tet_min_dihedral_deg": np.round(mins, 2).tolist(),
    }


def _store_outputs(
    store: ResultStore, scratch: Path, tenant: str, job_id: str, attempt: str, result: Any
) -> list[dict[str, Any]]:
    from meshing.io import write_mesh

    artifacts = []
    for fmt in result.job.outputs:
        for path in write_mesh(scratch / "mesh", result, fmt):
            media = MEDIA_TYPES.get(path.suffix.lstrip("."), "application/octet-stream")
            art = store.put_file(tenant, job_id, attempt, path.name, path, media)
            artifacts.append({**art.to_dict(), "format": fmt})
    report = json.dumps(result.report, indent=1, allow_nan=False, default=float).encode()
    art = store.put_bytes(tenant, job_id, attempt, "report.json", report, "application/json")
    artifacts.append({**art.to_dict(), "format": "report"})
    surface = json.dumps(surface_document(result), separators=(",", ":")).encode()
    art = store.put_bytes(tenant, job_id, attempt, "surface.json", surface, "application/json")
    artifacts.append({**art.to_dict(), "format": "surface"})
    if len(result.tets) <= VOLUME_MAX_TETS:
        volume = json.dumps(volume_document(result), separators=(",", ":")).encode()
        art = store.put_bytes(tenant, job_id, attempt, "volume.json", volume, "application/json")
        artifacts.append({**art.to_dict(), "format": "volume"})
    return artifacts


def run_job(job_id: str, *, redis: Redis | None = None) -> dict[str, Any]:
    """Run one attempt of job ``job_id`` (see the module docstring); returns a small summary."""
    settings = current_settings()
    if redis is None:
        from rq import get_current_job

        current = get_current_job()
        if current is None:
            raise RuntimeError("run_job outside an RQ worker needs redis=")
        redis = current.connection
    records = Records(redis, settings.key_prefix, settings.retention_s)
    store = DirectoryStore(settings.results_dir)

    attempt, state = records.start(job_id)
    if attempt == 0:
        log.info("job %s: not run (%s)", job_id, state or "deleted")
        return {"job": job_id, "state": state or "deleted", "ran": False}
    rec = records.get(job_id)
    if rec is None:
        return {"job": job_id, "state": "deleted", "ran": False}
    att = _Attempt(records, job_id, attempt, settings)
    name = f"a{attempt}"
    log.info("job %s: attempt %d of tenant %s", job_id, attempt, rec.tenant)
    att.write({"stage": "queued", "fraction": 0.0, "elapsed_s": 0.0}, force=True)

    def end(state: str, error: dict | None = None, artifacts: list | None = None) -> dict:
        progress = dict(att.latest) if att.latest else None
        if state == "succeeded" and progress is not None:
            progress.update(stage="done", fraction=1.0, elapsed_s=round(att.elapsed(), 3))
        ok = _patiently(
            lambda: records.finish(
                job_id,
                state,
                attempt=attempt,
                error=error,
                artifacts=artifacts,
                progress=progress,
                committed_attempt=name if artifacts is not None else None,
            ),
            what=f"job {job_id}: commit",
        )
        if not ok and artifacts is not None and records.field(job_id, "committed_attempt") == name:
            ok = True  # the commit went through before a lost connection took its reply
        if not ok:
            log.warning("job %s: attempt %d lost its lease; discarding its files", job_id, attempt)
            store.discard_attempt(rec.tenant, job_id, name)
            if records.state(job_id) is None:  # deleted while running
                store.delete_job(rec.tenant, job_id)
            return {"job": job_id, "state": records.state(job_id), "ran": True, "committed": False}
        if artifacts is not None:
            store.prune_job(rec.tenant, job_id, keep=name)
        log.info("job %s: %s (attempt %d)", job_id, state, attempt)
        _notify(settings, records, job_id)
        return {"job": job_id, "state": state, "ran": True, "committed": True}

    from rq.timeouts import JobTimeoutException

    from meshing import generate, parse_job
    from meshing.errors import MeshingError, SpecError
    from meshing.reconstruct.readers import use_uploads

    scratch: Path | None = None
    try:
        job = parse_job(rec.spec)
        resolver = upload_resolver(redis, store, settings.key_prefix, rec.tenant)
        with use_uploads(resolver):
            result = generate(
                job,
                progress=att.on_progress,
                max_vertices=settings.max_vertices,
                cancel=att.should_stop,
            )
        att.latest = {
            **att.latest,
            "stage": "export",
            "fraction": 0.95,
            "vertices": int(len(result.points)),
            "tets": int(len(result.tets)),
        }
        att.write(att.latest, force=True)
        if att.should_stop():
            raise MeshingError("the job was canceled", code="canceled")
        settings.scratch_dir.mkdir(parents=True, exist_ok=True)
        scratch = Path(tempfile.mkdtemp(prefix=f"{job_id}-{name}-", dir=settings.scratch_dir))
        artifacts = _store_outputs(store, scratch, rec.tenant, job_id, name, result)
        return end("succeeded", artifacts=artifacts)
    except SpecError as exc:
        return end("failed", _error(exc.code, exc.message, exc.errors))
    except MeshingError as exc:
        if att.lease_lost:
            return end("failed")  # the commit fails and the files are discarded
        if att.cancel_requested:
            return end("canceled", _error("canceled", "canceled on request"))
        if att.timed_out:
            return end("failed", _timeout(settings))
        return end("failed", _error(exc.code, exc.message))
    except JobTimeoutException:
        return end("failed", _timeout(settings))
    except MemoryError:
        log.exception("job %s: out of memory", job_id)
        msg = f"the job needs more memory than the {settings.memory_limit_mb} MiB limit per job"
        return end("failed", _error("memory_limit", msg))
    except Exception as exc:
        if any(isinstance(e, JobTimeoutException) for e in _chain(exc)):
            # RQ's alarm landed while a compiled kernel ran beside a pool thread
            # (meshing.parallel): CPython wraps it in a SystemError caused by it
            return end("failed", _timeout(settings))
        if _out_of_memory(exc):  # native code (qhull, BLAS) reports a failed allocation
            log.exception("job %s: out of memory", job_id)
            msg = f"the job needs more memory than the {settings.memory_limit_mb} MiB limit per job"
            return end("failed", _error("memory_limit", msg))
        log.exception("job %s: internal error", job_id)
        return end("failed", _error("internal_error", "internal error (see the worker log)"))
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)


OUT_OF_MEMORY_WORDS = (
    "insufficient memory",
    "out of memory",
    "cannot allocate memory",
    "failed to map segment",  # dlopen of a library under the address-space cap
)


def _chain(exc: BaseException | None, limit: int = 5):
    """``exc`` and up to ``limit - 1`` of the exceptions that caused it."""
    seen = 0
    while exc is not None and seen < limit:
        yield exc
        exc = exc.__cause__ or exc.__context__
        seen += 1


def _out_of_memory(exc: BaseException) -> bool:
    """A failed allocation under another name (an error whose message says so, or a cause
    that is a MemoryError)."""
    return any(
        isinstance(e, MemoryError)
        or (isinstance(e, OSError) and e.errno == errno.ENOMEM)
        or any(words in str(e).lower() for words in OUT_OF_MEMORY_WORDS)
        for e in _chain(exc)
    )


def _timeout(settings: Settings) -> dict:
    return _error("timeout", f"the job ran longer than the {settings.job_timeout} s limit")


def _notify(settings: Settings, records: Records, job_id: str) -> None:
    """POST a signed completion event (Standard Webhooks headers) to the job's webhook, if any;
    only to allow-listed hosts and only with a secret configured. Never raises."""
    rec = records.get(job_id)
    if rec is None or not rec.webhook or not settings.webhook_secret:
        return
    host = (urllib.parse.urlsplit(rec.webhook).hostname or "").lower()
    if host not in settings.webhook_allow:
        log.warning("job %s: webhook host %r is not allowed; not sent", job_id, host)
        return
    body = json.dumps(
        {
            "type": f"job.{rec.state}",
            "timestamp": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "data": {"id": rec.id, "state": rec.state, "error": rec.error},
        },
        separators=(",", ":"),
    )
    msg_id = f"msg_{rec.id}_{rec.state}"
    for delay in (0.0, 1.0, 3.0):
        time.sleep(delay)
        ts = str(int(time.time()))
        req = urllib.request.Request(
            rec.webhook,
            data=body.encode(),
            method="POST",
            headers={
                "content-type": "application/json",
                "webhook-id": msg_id,
                "webhook-timestamp": ts,
                "webhook-signature": signature(settings.webhook_secret, msg_id, ts, body.encode()),
            },
        )
        try:
            with urllib.request.urlopen(req, timeout=5) as resp:  # noqa: S310 - allow-listed
                if resp.status < 300:
                    return
        except (urllib.error.URLError, OSError) as exc:
            log.warning("job %s: webhook delivery failed: %s", job_id, exc)
    log.warning("job %s: webhook not delivered", job_id)


def signature(secret: str, msg_id: str, timestamp: str, body: bytes) -> str:
    """The ``webhook-signature`` value a receiver should compute to verify an event."""
    mac = hmac.new(secret.encode(), f"{msg_id}.{timestamp}.".encode() + body, hashlib.sha256)
    return "v1," + base64.b64encode(mac.digest()).decode()
