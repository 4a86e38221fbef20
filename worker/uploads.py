"""Uploaded data files for ``file`` nodes: an upload id of a tenant -> the stored file.

The API stores an upload with :meth:`worker.store.ResultStore.put_bytes` and a Redis record
``<prefix>:upload:<tenant>:<id>`` holding its store key. A job may name only its own tenant's
uploads: the record key includes the tenant, so another tenant's id resolves to nothing.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from redis import Redis

from worker.store import ResultStore

__all__ = ["upload_key", "upload_resolver"]


def upload_key(prefix: str, tenant: str, upload_id: str) -> str:
    """The Redis key of an upload record."""
    return f"{prefix}:upload:{tenant}:{upload_id}"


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
