"""A small Python client of the job API (what ``meshgen submit`` uses)::

from service.client import Client

c = Client("http://127.0.0.1:8000", key=None)
job = c.submit(Path("examples/torus.json"))
job = c.wait(job["id"], progress=True)          # a progress bar on stderr
c.download(job["id"], "torus.vtu")               # the format from the suffix
"""

from __future__ import annotations

import json
import time
import uuid
from pathlib import Path
from typing import Any

import httpx

__all__ = ["ApiError", "Client"]

FORMAT_OF_SUFFIX = {
    ".vtu": "vtu",
    ".msh": "msh",
    ".mesh": "mesh",
    ".zip": "xdmf",
    ".xdmf": "xdmf",
    ".inp": "inp",
    ".ply": "ply",
    ".stl": "stl",
}


class ApiError(Exception):
    """A problem document from the API (or a transport failure: status 0)."""

    def __init__(self, status: int, problem: dict[str, Any]):
        self.status = status
        self.problem = problem
        detail = problem.get("detail") or problem.get("title") or "error"
        super().__init__(f"{status} {detail}" if status else detail)


class Client:
    """The job API at ``server`` with an optional API key."""

    def __init__(self, server: str, key: str | None = None, timeout: float = 60.0):
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        self.http = httpx.Client(base_url=server.rstrip("/"), headers=headers, timeout=timeout)

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _call(self, method: str, url: str, **kw) -> httpx.Response:
        for attempt in range(5):
            try:
                r = self.http.request(method, url, **kw)
            except httpx.TransportError as exc:
                if attempt == 4:
                    raise ApiError(0, {"detail": f"cannot reach the server: {exc}"}) from exc
                time.sleep(0.5 * 2**attempt)
                continue
            if r.status_code == 503 and attempt < 4:  # the job store is briefly away
                time.sleep(float(r.headers.get("retry-after", "1")))
                continue
            if r.status_code >= 400:
                try:
                    problem = r.json()
                except ValueError:
                    problem = {"detail": r.text[:300]}
                raise ApiError(r.status_code, problem)
            return r
        raise AssertionError("unreachable")

    def submit(
        self, spec: dict | str | Path, *, idempotency_key: str | None = None
    ) -> dict[str, Any]:
        """Submit a job description (dict, JSON text or a path); the job resource. The same
        idempotency key (one is made up when None) makes a retried request safe."""
        if isinstance(spec, Path):
            body = spec.read_bytes()
        elif isinstance(spec, str):
            body = spec.encode()
        else:
            body = json.dumps(spec).encode()
        headers = {
            "Content-Type": "application/json",
            "Idempotency-Key": idempotency_key or str(uuid.uuid4()),
        }
        return self._call("POST", "/v1/jobs", content=body, headers=headers).json()

    def validate(self, spec: dict) -> dict[str, Any]:
        return self._call("POST", "/v1/jobs:validate", json=spec).json()

    def get(self, job_id: str, wait: float = 0) -> dict[str, Any]:
        params = {"wait": wait} if wait else None
        return self._call("GET", f"/v1/jobs/{job_id}", params=params).json()

    def list(self, page_size: int = 20, page_token: str | None = None) -> dict[str, Any]:
        params: dict[str, Any] = {"page_size": page_size}
        if page_token:
            params["page_token"] = page_token
        return self._call("GET", "/v1/jobs", params=params).json()

    def cancel(self, job_id: str) -> dict[str, Any]:
        return self._call("POST", f"/v1/jobs/{job_id}:cancel").json()

    def delete(self, job_id: str) -> None:
        self._call("DELETE", f"/v1/jobs/{job_id}")

    def wait(
        self, job_id: str, *, progress: bool = False, timeout: float | None = None
    ) -> dict[str, Any]:
        """Poll until the job ends; with ``progress`` a bar on stderr. Returns the job."""
        deadline = None if timeout is None else time.monotonic() + timeout
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=100, unit="%", desc="queued", leave=True, dynamic_ncols=True)
        try:
            while True:
                job = self.get(job_id, wait=0 if bar is not None else 30)
                if bar is not None:
                    p = job.get("progress") or {}
                    bar.set_description(p.get("stage") or job["state"])
                    bar.n = min(float(p.get("percent") or 0.0), 100.0)
                    if p.get("min_dihedral") is not None:
                        bar.set_postfix_str(f"min dihedral {p['min_dihedral']:.1f} deg")
                    bar.refresh()
                if job["done"]:
                    if bar is not None and job["state"] == "succeeded":
                        bar.n = 100
                        bar.refresh()
                    return job
                if deadline is not None and time.monotonic() > deadline:
                    raise TimeoutError(f"job {job_id} is still {job['state']}")
                if bar is not None:
                    time.sleep(0.5)
        finally:
            if bar is not None:
                bar.close()

    def download(self, job_id: str, path: str | Path, format: str | None = None) -> Path:
        """Write the job's mesh to ``path`` (format from its suffix unless given)."""
        path = Path(path)
        fmt = format or FORMAT_OF_SUFFIX.get(path.suffix.lower())
        params = {"format": fmt} if fmt else None
        tmp = path.with_name(path.name + ".part")
        with self.http.stream("GET", f"/v1/jobs/{job_id}/mesh", params=params) as r:
            if r.status_code >= 400:
                r.read()
                try:
                    problem = r.json()
                except ValueError:
                    problem = {"detail": r.text[:300]}
                raise ApiError(r.status_code, problem)
            with open(tmp, "wb") as fh:
                for chunk in r.iter_bytes():
                    fh.write(chunk)
        tmp.replace(path)
        return path

    def report(self, job_id: str) -> dict[str, Any]:
        return self._call("GET", f"/v1/jobs/{job_id}/report").json()

    def surface(self, job_id: str) -> dict[str, Any]:
        return self._call("GET", f"/v1/jobs/{job_id}/surface").json()
