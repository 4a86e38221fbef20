"""API keys: ``Authorization: Bearer <key>``, stored as SHA-256 hashes, one tenant per key.

The key file (``MESHGEN_API_KEYS_FILE``, default ``<data_dir>/api_keys.json``) holds
``{"keys": [{"id", "tenant", "sha256", "created", "revoked"}]}``; keys are 256-bit random
tokens, so a plain SHA-256 is as strong as a slow hash. Lookup hashes the presented key and
compares it with every stored hash by :func:`hmac.compare_digest`. ``meshgen keys create``
prints a new key once and stores only its hash.

With no key in the file the service runs as one local tenant (:data:`LOCAL_TENANT`) without
authentication; ``meshgen serve`` allows that only on a loopback address.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import re
import secrets
import threading
import time
from pathlib import Path

__all__ = ["LOCAL_TENANT", "Keyring", "create_key", "hash_key"]

LOCAL_TENANT = "local"
TENANT = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def _read(path: Path) -> list[dict]:
    try:
        return json.loads(path.read_text()).get("keys", [])
    except FileNotFoundError:
        return []


def _write(path: Path, keys: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        json.dump({"keys": keys}, fh, indent=1)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def create_key(path: Path, tenant: str) -> tuple[str, str]:
    """Add a key for ``tenant``; returns ``(key id, key)``. Only the hash is stored."""
    if not TENANT.match(tenant):
        raise ValueError(f"invalid tenant name {tenant!r} (letters, digits, _ . -)")
    key = "mg_" + secrets.token_urlsafe(32)
    key_id = "k_" + secrets.token_hex(4)
    keys = _read(path)
    keys.append(
        {
            "id": key_id,
            "tenant": tenant,
            "sha256": hash_key(key),
            "created": time.time(),
            "revoked": False,
        }
    )
    _write(path, keys)
    return key_id, key


def revoke_key(path: Path, key_id: str) -> bool:
    keys = _read(path)
    found = False
    for k in keys:
        if k["id"] == key_id:
            k["revoked"] = found = True
    _write(path, keys)
    return found


def list_keys(path: Path) -> list[dict]:
    return [{k: v for k, v in key.items() if k != "sha256"} for key in _read(path)]


class Keyring:
    """The key file, re-read when it changes (checked at most once a second)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._lock = threading.Lock()
        self._stamp: tuple[float, int] | None = None
        self._checked = 0.0
        self._keys: list[tuple[str, str]] = []  # (sha256, tenant) of active keys

    def _refresh(self) -> None:
        now = time.monotonic()
        if now - self._checked < 1.0 and self._stamp is not None:
            return
        with self._lock:
            self._checked = now
            try:
                st = self.path.stat()
                stamp = (st.st_mtime, st.st_size)
            except FileNotFoundError:
                stamp = (0.0, 0)
            if stamp != self._stamp:
                self._keys = [
                    (k["sha256"], k["tenant"]) for k in _read(self.path) if not k.get("revoked")
                ]
                self._stamp = stamp

    @property
    def open_mode(self) -> bool:
        """No key configured: one local tenant, no authentication."""
        self._refresh()
        return not self._keys

    def tenant_of(self, key: str) -> str | None:
        """The tenant of ``key``, or None; every stored hash is compared (constant time)."""
        self._refresh()
        presented = hash_key(key)
        tenant = None
        for stored, owner in self._keys:
            if hmac.compare_digest(stored, presented):
                tenant = owner
        return tenant
