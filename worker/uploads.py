"""Uploaded data files for ``file`` nodes: an upload id of a tenant -> the stored file.

The API stores an upload with :meth:`worker.store.ResultStore.put_bytes` and a Redis record
``<prefix>:upload:<tenant>:<id>`` holding its store key. A job may name only its own tenant's
uploads: the record key includes the tenant, so another tenant's id resolves to nothing.

An upload counts against its tenant's stored-bytes quota from its admission on
(:meth:`worker.limits.Limits.admit_upload`) until it expires: :func:`register_upload` puts it
into ``<prefix>:uploads:expires`` (sorted by deletion time, the retention period after the
upload), and :func:`expire_uploads`, run by the reaper, deletes the files and the record of the
uploads that are due and takes their bytes off the tenant's usage, once each.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

from redis import Redis

from worker.store import ResultStore

__all__ = ["expire_uploads", "register_upload", "upload_key", "upload_resolver", "uploads_key"]


def upload_key(prefix: str, tenant: str, upload_id: str) -> str:
    """The Redis key of an upload record."""
    return f"{prefix}:upload:{tenant}:{upload_id}"


def uploads_key(prefix: str) -> str:
    """The sorted set of uploads by deletion time (members ``[tenant, id, size]`` as JSON)."""
    return f"{prefix}:uploads:expires"


def register_upload(
    redis: Redis, prefix: str, tenant: str, upload_id: str, doc: dict, retention_s: float
) -> None:
    """Store the record of an upload and schedule its deletion after ``retention_s``."""
    member = json.dumps([tenant, upload_id, int(doc["size"])])
    pipe = redis.pipeline(transaction=True)
    pipe.set(upload_key(prefix, tenant, upload_id), json.dumps(doc), ex=int(retention_s))
    pipe.zadd(uploads_key(prefix), {member: time.time() + retention_s})
    pipe.execute()


def expire_uploads(
    redis: Redis, store: ResultStore, prefix: str, now: float | None = None, limit: int = 100
) -> list[tuple[str, str]]:
    """Delete the uploads past their retention: ``(tenant, id)`` of those removed here (a
    concurrent reaper that removed one first does not free its bytes again)."""
    now = time.time() if now is None else now
    out = []
    for raw in redis.zrangebyscore(uploads_key(prefix), "-inf", now, start=0, num=limit):
        if not redis.zrem(uploads_key(prefix), raw):
            continue  # another reaper took it
        tenant, upload_id, size = json.loads(raw)
        redis.delete(upload_key(prefix, tenant, upload_id))
        store.delete_job(tenant, upload_id)
        if size > 0:
            redis.hincrby(f"{prefix}:usage", tenant, -int(size))
        out.append((tenant, upload_id))
    return out


def upload_resolver(
    redis: Redis, store: ResultStore, prefix: str, tenant: str
) -> Callable[[str], Path | None]:
    """``resolve(upload_id) -> local path`` (None for an id this tenant has not uploaded)."""

    def resolve(upload_id: str) -> Path | None:
        raw = redis.get(upload_key(prefix, tenant, upload_id))
        if raw is None:
            return None
        doc = json.loads(raw)
        path = store.local_path(doc["key"])
        if path is None or not path.is_file():
            return None
        # keep the extension: the reader picks the format from it
        return path if path.suffix else None

    return resolve
