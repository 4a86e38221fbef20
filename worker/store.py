"""Result store: where a job's files live, behind a small interface.

The worker puts every file of an attempt under ``(tenant, job, attempt)``; the job record in Redis
(:mod:`worker.records`) names the attempt whose files count, so a stale or duplicate attempt can
never replace the files of the committed one, and the losing attempt discards its own. The API
only reads, by the keys the record lists.

:class:`DirectoryStore` lays the files out as ``<root>/<tenant>/<job>/<attempt>/<name>``; each
file is written to a temporary name in its final directory, flushed to disk, then renamed, so a
reader never sees a partial file. An object store (S3 and the like) can implement the same
:class:`ResultStore` with keys of the same shape.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import shutil
import tempfile
from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import BinaryIO

__all__ = ["Artifact", "DirectoryStore", "ResultStore", "StoreError", "check_name"]

_SEGMENT = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")
"""A tenant, job id, attempt or file name: no separators, no leading dot, no '..'."""


class StoreError(ValueError):
    """A key or name outside the store's allowed shape."""


def check_name(value: str, what: str = "name") -> str:
    """``value`` if it is one safe path segment, else :class:`StoreError`."""
    if not isinstance(value, str) or not _SEGMENT.match(value) or ".." in value:
        raise StoreError(f"invalid {what} {value!r}")
    return value


@dataclass(frozen=True)
class Artifact:
    """One stored file: its key in the store, size, SHA-256 (hex) and media type."""

    name: str
    key: str
    size: int
    sha256: str
    media_type: str

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> Artifact:
        return cls(**{k: data[k] for k in ("name", "key", "size", "sha256", "media_type")})


class ResultStore(ABC):
    """Where job results are kept. Keys are ``tenant/job/attempt/name``."""

    @staticmethod
    def make_key(tenant: str, job_id: str, attempt: str, name: str) -> str:
        parts = [(tenant, "tenant"), (job_id, "job id"), (attempt, "attempt"), (name, "name")]
        return "/".join(check_name(v, w) for v, w in parts)

    @staticmethod
    def split_key(key: str) -> tuple[str, str, str, str]:
        parts = key.split("/")
        if len(parts) != 4:
            raise StoreError(f"invalid key {key!r}")
        for p in parts:
            check_name(p, "key segment")
        return parts[0], parts[1], parts[2], parts[3]

    @abstractmethod
    def put_file(
        self, tenant: str, job_id: str, attempt: str, name: str, source: Path, media_type: str
    ) -> Artifact:
        """Store the local file ``source`` (which may be moved away) atomically."""

    def put_bytes(
        self, tenant: str, job_id: str, attempt: str, name: str, data: bytes, media_type: str
    ) -> Artifact:
        """Store ``data`` atomically."""
        fd, tmp = tempfile.mkstemp(prefix=".put-")
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
            return self.put_file(tenant, job_id, attempt, name, Path(tmp), media_type)
        finally:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)

    @abstractmethod
    def open(self, key: str) -> BinaryIO:
        """A binary reader of the stored file (``FileNotFoundError`` if it is gone)."""

    def local_path(self, key: str) -> Path | None:
        """A filesystem path of the file, when the store has one (for zero-copy sending)."""
        return None

    @abstractmethod
    def discard_attempt(self, tenant: str, job_id: str, attempt: str) -> None:
        """Remove the files of one attempt (a losing or failed one)."""

    @abstractmethod
    def delete_job(self, tenant: str, job_id: str) -> None:
        """Remove every file of a job."""

    @abstractmethod
    def prune_job(self, tenant: str, job_id: str, keep: str) -> None:
        """Remove every attempt of a job except ``keep``."""


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class DirectoryStore(ResultStore):
    """Files under ``root/<tenant>/<job>/<attempt>/<name>``."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def _path(self, key: str) -> Path:
        tenant, job_id, attempt, name = self.split_key(key)
        return self.root / tenant / job_id / attempt / name

    def _job_dir(self, tenant: str, job_id: str) -> Path:
        return self.root / check_name(tenant, "tenant") / check_name(job_id, "job id")

    def put_file(
        self, tenant: str, job_id: str, attempt: str, name: str, source: Path, media_type: str
    ) -> Artifact:
        key = self.make_key(tenant, job_id, attempt, name)
        target = self._path(key)
        target.parent.mkdir(parents=True, exist_ok=True)
        digest = _sha256_file(source)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=target.parent)
        tmp = Path(tmp_name)
        try:
            os.close(fd)
            try:
                os.replace(source, tmp)  # same filesystem: a rename, no copy
            except OSError:
                shutil.copyfile(source, tmp)
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
            size = tmp.stat().st_size
            os.replace(tmp, target)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            raise
        _fsync_dir(target.parent)
        return Artifact(name=name, key=key, size=size, sha256=digest, media_type=media_type)

    def open(self, key: str) -> BinaryIO:
        return open(self._path(key), "rb")

    def local_path(self, key: str) -> Path | None:
        return self._path(key)

    def discard_attempt(self, tenant: str, job_id: str, attempt: str) -> None:
        job_dir = self._job_dir(tenant, job_id)
        shutil.rmtree(job_dir / check_name(attempt, "attempt"), ignore_errors=True)
        with contextlib.suppress(OSError):
            job_dir.rmdir()  # only if nothing else is left

    def delete_job(self, tenant: str, job_id: str) -> None:
        shutil.rmtree(self._job_dir(tenant, job_id), ignore_errors=True)

    def prune_job(self, tenant: str, job_id: str, keep: str) -> None:
        job_dir = self._job_dir(tenant, job_id)
        if not job_dir.is_dir():
            return
        for child in job_dir.iterdir():
            if child.name != keep:
                shutil.rmtree(child, ignore_errors=True)
