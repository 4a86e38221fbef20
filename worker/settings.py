"""Settings of the job service, read from ``MESHGEN_*`` environment variables.

One class serves the API, the workers and the reaper, so every process of a deployment reads the
same variable names (``MESHGEN_REDIS_URL``, ``MESHGEN_DATA_DIR``, ...). Constructing
:class:`Settings` has no side effects: nothing is created on disk or contacted.
"""

from __future__ import annotations

import os
from pathlib import Path

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

__all__ = ["Settings", "default_data_dir"]


def default_data_dir() -> Path:
    """``$XDG_DATA_HOME/meshgen``, else ``~/.local/share/meshgen``."""
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "meshgen"


class Settings(BaseSettings):
    """Every knob of the service; the environment variable is ``MESHGEN_`` + the upper-case name."""

    model_config = SettingsConfigDict(env_prefix="MESHGEN_", extra="ignore", frozen=True)

    redis_url: str | None = Field(
        default=None,
        description="Redis to use; unset: `meshgen serve` starts an embedded one in the data dir",
    )
    data_dir: Path = Field(
        default_factory=default_data_dir,
        description="results, API keys, the embedded Redis' files",
    )
    queue: str = Field(default="meshgen", pattern=r"^[A-Za-z0-9_.-]{1,64}$")
    key_prefix: str = Field(
        default="meshgen", pattern=r"^[A-Za-z0-9_.-]{1,64}$", description="of our Redis keys"
    )

    # limits
    max_vertices: int = Field(default=1_000_000, ge=1, description="cap of the vertex estimate")
    max_body_bytes: int = Field(default=8 * 2**20, ge=1024, description="request body limit")
    job_timeout: int = Field(default=3600, ge=1, description="wall time of one attempt, s")
    timeout_grace: int = Field(
        default=15, ge=1, description="s after job_timeout before the worker SIGKILLs the horse"
    )
    memory_limit_mb: int = Field(
        default=4096, ge=0, description="address-space cap (RLIMIT_AS) of a job's process; 0 = none"
    )
    retries: int = Field(default=2, ge=0, description="re-runs after a worker crash")
    max_upload_bytes: int = Field(default=64 * 2**20, ge=1024, description="upload size limit")

    # per-tenant admission (worker/limits.py; 0 = off)
    rate_limit_per_min: float = Field(
        default=60.0, ge=0, description="job submissions and uploads per minute per tenant"
    )
    rate_burst: int = Field(default=30, ge=1, description="submissions a tenant may make at once")
    max_active_jobs: int = Field(
        default=100, ge=0, description="queued plus running jobs per tenant"
    )
    max_stored_mb: int = Field(
        default=10240, ge=0, description="committed result files and uploads per tenant, MiB"
    )

    # lifetimes
    retention_days: float = Field(default=7.0, gt=0, description="finished jobs are then deleted")
    idempotency_ttl_s: int = Field(default=86400, ge=1)
    rq_result_ttl_s: int = Field(
        default=600, ge=0, description="RQ's own copy of a result; our job records outlive it"
    )

    # liveness
    progress_interval_s: float = Field(default=0.5, gt=0, description="progress write throttle")
    monitoring_interval_s: int = Field(
        default=5, ge=1, description="worker heartbeat and watchdog period while a job runs"
    )
    heartbeat_grace_s: int = Field(
        default=20, ge=1, description="a running job without heartbeat for this long is abandoned"
    )
    reaper_interval_s: float = Field(default=5.0, gt=0)
    cancel_grace_s: float = Field(
        default=10.0, gt=0, description="s before a canceled job that did not stop is killed"
    )
    worker_ttl_s: int = Field(default=60, ge=20, description="rq worker registration TTL")

    workers: int = Field(default=2, ge=0, description="worker processes `meshgen serve` starts")

    # access
    api_keys_file: Path | None = Field(
        default=None, description="API key hashes; default <data_dir>/api_keys.json"
    )
    webhook_hosts: str = Field(
        default="", description="comma-separated host names completion webhooks may go to"
    )
    webhook_secret: str | None = Field(
        default=None, description="HMAC key of webhook signatures (webhooks off when unset)"
    )

    @field_validator("redis_url")
    @classmethod
    def _blank_is_unset(cls, value: str | None) -> str | None:
        return value or None

    @field_validator("webhook_secret")
    @classmethod
    def _blank_secret_is_unset(cls, value: str | None) -> str | None:
        return value or None

    @property
    def webhook_allow(self) -> frozenset[str]:
        return frozenset(h.strip().lower() for h in self.webhook_hosts.split(",") if h.strip())

    @property
    def results_dir(self) -> Path:
        return self.data_dir / "results"

    @property
    def scratch_dir(self) -> Path:
        return self.data_dir / "tmp"

    @property
    def keys_path(self) -> Path:
        return self.api_keys_file or self.data_dir / "api_keys.json"

    @property
    def retention_s(self) -> float:
        return self.retention_days * 86400.0

    def environ(self) -> dict[str, str]:
        """These settings as ``MESHGEN_*`` variables (for child processes)."""
        env = {}
        for name, value in self.model_dump().items():
            if value is not None:
                env["MESHGEN_" + name.upper()] = str(value)
        return env
