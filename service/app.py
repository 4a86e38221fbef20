"""The HTTP API (FastAPI), thin over :mod:`worker` and :mod:`meshing`.

``create_app(settings)`` builds the application; ``meshgen serve`` runs it under uvicorn. Routes
(all errors are RFC 9457 problem documents, see :mod:`service.problems`):

- ``POST /v1/jobs`` (a job description, ``shared/SPEC-FORMAT.md``) -> ``202`` + ``Location``;
  ``Idempotency-Key`` honoured; ``?webhook=URL`` for a signed completion event;
- ``POST /v1/jobs:validate`` -> the parsed description and its vertex estimate;
- ``GET /v1/jobs`` (own jobs, newest first, ``page_size``/``page_token``, ``Link: rel=next``);
- ``GET /v1/jobs/{id}`` (``?wait=30`` long-polls until the job ends), ``POST
  /v1/jobs/{id}:cancel``, ``DELETE /v1/jobs/{id}``;
- ``GET /v1/jobs/{id}/mesh?format=``, ``/report``, ``/surface`` (``ETag``, ``If-None-Match``,
  ``Range``, ``Content-Disposition``);
- ``GET /v1/jobs/{id}/volume`` (all points and tets, for the web page's clipping plane),
  ``/description`` (the job description as the service stored it);
- ``POST /v1/uploads`` (multipart, size-capped);
- ``/healthz``, ``/readyz``, ``/metrics``;
- ``/`` the web page (``service/static/index.html``) and ``/static/`` its assets.
"""

from __future__ import annotations

import asyncio
import base64
import hashlib
import html
import io
import json
import logging
import secrets
import time
import urllib.parse
import zipfile
from collections import OrderedDict
from contextlib import asynccontextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any

from fastapi import Depends, FastAPI, Header, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, PlainTextResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from redis import Redis
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.auth import LOCAL_TENANT, Keyring
from service.problems import Problem, install_handlers, problem_response, short_path
from worker.jobs import IdempotencyConflict, IdempotencyPending, JobQueue, Refused
from worker.records import STATES, JobRecord
from worker.settings import Settings
from worker.store import StoreError, check_name
from worker.uploads import register_upload, upload_resolver

__all__ = ["create_app"]

log = logging.getLogger(__name__)

OUTPUT_FORMATS = ("vtu", "msh", "mesh", "xdmf", "inp", "ply", "stl")
UPLOAD_TYPES = ("stl", "obj", "ply", "off", "xyz", "json")
MAX_WAIT_S = 60
STATIC_DIR = Path(__file__).resolve().parent / "static"
"""The web page and its assets (``build/`` is made by ``npm run build`` in ``service/web``)."""


# --- body size limit -------------------------------------------------------------------------


class BodyLimit:
    """ASGI middleware: buffer request bodies up to a limit, answer ``413`` beyond it (by
    ``Content-Length`` at once, or while reading a chunked body)."""

    def __init__(self, app: ASGIApp, limit: int, upload_limit: int) -> None:
        self.app = app
        self.limit = limit
        self.upload_limit = upload_limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "DELETE", "OPTIONS"):
            await self.app(scope, receive, send)
            return
        limit = self.upload_limit if scope["path"].startswith("/v1/uploads") else self.limit
        headers = dict(scope.get("headers") or [])
        length = headers.get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > limit):
            await self._too_large(scope, send, limit)
            return
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            body = message.get("body", b"")
            size += len(body)
            if size > limit:
                await self._too_large(scope, send, limit)
                return
            chunks.append(body)
            if not message.get("more_body", False):
                break
        data = b"".join(chunks)
        sent = False

        async def replay() -> Message:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": data, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _too_large(self, scope: Scope, send: Send, limit: int) -> None:
        response = problem_response(
            413,
            "too_large",
            f"the request body exceeds the limit of {limit} bytes",
            scope["path"],
            headers={"Connection": "close"},
        )
        await response(scope, _drain, send)


async def _drain() -> Message:
    return {"type": "http.disconnect"}


# --- helpers ---------------------------------------------------------------------------------


_JOB_BODY = {
    "requestBody": {
        "required": True,
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/MeshJob"}}},
    }
}
"""OpenAPI request body of the routes that take a job description (parsed by hand, so that
errors name the JSON path)."""


def _iso(t: float | None) -> str | None:
    if t is None:
        return None
    return datetime.fromtimestamp(t, UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def job_resource(rec: JobRecord) -> dict[str, Any]:
    """The public view of a job record."""
    base = f"/v1/jobs/{rec.id}"
    progress = dict(rec.progress or {})
    if "fraction" in progress:
        progress["percent"] = round(100.0 * float(progress["fraction"] or 0.0), 1)
    doc: dict[str, Any] = {
        "id": rec.id,
        "name": f"jobs/{rec.id}",
        "state": rec.state,
        "done": rec.done,
        "created_at": _iso(rec.created_at),
        "started_at": _iso(rec.started_at),
        "finished_at": _iso(rec.finished_at),
        "updated_at": _iso(rec.updated_at),
        "attempts": rec.attempts,
        "cancel_requested": rec.cancel_requested is not None,
        "outputs": rec.outputs,
        "estimate": rec.estimate,
        "progress": progress or None,
        "timings": {
            "queued_s": None
            if rec.started_at is None
            else round(rec.started_at - rec.created_at, 3),
            "run_s": None
            if rec.started_at is None or rec.finished_at is None
            else round(rec.finished_at - rec.started_at, 3),
        },
        "error": rec.error,
        "links": {"self": base},
    }
    if rec.state == "succeeded":
        doc["links"].update(
            mesh={fmt: f"{base}/mesh?format={fmt}" for fmt in rec.outputs},
            report=f"{base}/report",
            surface=f"{base}/surface",
        )
        doc["artifacts"] = [
            {k: a[k] for k in ("name", "format", "size", "sha256")} for a in rec.artifacts
        ]
    return doc


def _encode_token(cursor: tuple[float, str]) -> str:
    raw = json.dumps([cursor[0], cursor[1]]).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def _decode_token(token: str) -> tuple[float, str]:
    try:
        raw = base64.urlsafe_b64decode(token + "=" * (-len(token) % 4))
        score, job_id = json.loads(raw)
        return float(score), check_name(str(job_id), "job id")
    except (ValueError, TypeError, StoreError):
        raise Problem(
            400,
            "invalid_page_token",
            "page_token is not a token this API gave out",
            errors=[("query.page_token", "invalid token")],
        ) from None


def _file_nodes(job: Any) -> list[tuple[str, Any]]:
    """``(JSON path, node)`` of every ``file`` node of the domain and the sizing regions."""
    from meshing.spec import iter_node_paths

    roots = [("domain", job.domain)]
    roots += [(f"sizing.fields[{i}].region", f.region) for i, f in enumerate(job.sizing.fields)]
    return [
        (path, node)
        for root_path, root in roots
        for path, node in iter_node_paths(root, root_path)
        if node.type == "file"
    ]


def _spec_problem(exc) -> Problem:
    """A SpecError as 400 (malformed or too deeply nested JSON) or 422 (invalid values)."""
    errors = list(exc.errors or [])
    status = 400 if exc.code == "invalid_json" or (errors and errors[0][0] == "$") else 422
    detail = exc.message
    if errors and errors[0][0] != "$":  # "<path>: <message> (and n more)" with a short path
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        detail = f"{short_path(errors[0][0])}: {errors[0][1]}{more}"
    return Problem(status, exc.code, detail, errors=errors)


class EstimateCache:
    """Pre-flight estimates by the part of the description they depend on (LRU)."""

    def __init__(self, size: int = 256) -> None:
        self.size = size
        self.data: OrderedDict[str, Any] = OrderedDict()

    def get(self, job: Any, max_vertices: int, scope: str = "") -> Any:
        """The estimate of ``job``; ``scope`` (a tenant) separates jobs that read uploads."""
        from meshing.estimate import preflight

        dump = job.model_dump(mode="json")
        key_doc = [dump["domain"], dump["sizing"], (dump.get("options") or {}).get("bounds")]
        key = hashlib.sha256(json.dumps(key_doc, sort_keys=True).encode()).hexdigest()
        key += f":{max_vertices}:{scope}"
        if key in self.data:
            self.data.move_to_end(key)
            cached = self.data[key]
            if isinstance(cached, Exception):
                raise cached
            return cached
        try:
            value = preflight(job, max_vertices=max_vertices)
        except Exception as exc:
            value = exc
        self.data[key] = value
        while len(self.data) > self.size:
            self.data.popitem(last=False)
        if isinstance(value, Exception):
            raise value
        return value


# --- dependencies ----------------------------------------------------------------------------


BEARER = HTTPBearer(auto_error=False, description="an API key (`meshgen keys create`)")
"""The security scheme of the OpenAPI document; the key itself is checked by :func:`tenant_of`."""


def tenant_of(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(BEARER)] = None,
) -> str:
    """The caller's tenant from ``Authorization: Bearer <key>`` (the local tenant without keys)."""
    keyring: Keyring = request.app.state.keyring
    if keyring.open_mode:
        return LOCAL_TENANT
    key = credentials.credentials if credentials is not None else ""
    if not key.strip():
        raise Problem(
            401,
            "unauthorized",
            "an API key is required (Authorization: Bearer)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    tenant = keyring.tenant_of(key.strip())
    if tenant is None:
        raise Problem(
            401, "unauthorized", "the API key is not valid", headers={"WWW-Authenticate": "Bearer"}
        )
    return tenant


Tenant = Annotated[str, Depends(tenant_of)]


def find_job(queue: JobQueue, job_id: str, tenant: str) -> JobRecord:
    """The tenant's job; another tenant's job looks exactly like a missing one (404)."""
    rec = None
    try:
        check_name(job_id, "job id")
        rec = queue.records.get(job_id, tenant)
    except StoreError:
        pass
    if rec is None:
        raise Problem(404, "not_found", "no such job")
    return rec


def own_job(request: Request, job_id: str, tenant: Tenant) -> JobRecord:
    return find_job(request.app.state.queue, job_id, tenant)


OwnJob = Annotated[JobRecord, Depends(own_job)]


# --- the application -------------------------------------------------------------------------


def create_app(
    settings: Settings | None = None, *, redis: Redis | None = None, reaper: bool = True
) -> FastAPI:
    """The API on ``settings.redis_url`` (or the given client). ``reaper`` runs the reaper
    in a thread of this process."""
    settings = settings or Settings()
    if redis is None:
        if not settings.redis_url:
            raise ValueError("create_app needs settings.redis_url (or redis=)")
        redis = Redis.from_url(
            settings.redis_url,
            health_check_interval=30,
            socket_connect_timeout=2,
            socket_timeout=10,
        )
    queue = JobQueue(settings, redis)
    keyring = Keyring(settings.keys_path)
    estimates = EstimateCache()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        stop = None
        if reaper:
            from worker.runner import start_reaper

            _, stop = start_reaper(queue)
        yield
        if stop is not None:
            stop.set()

    app = FastAPI(
        title="meshgen",
        version="1",
        description="Tetrahedral meshes of implicit CSG domains, as asynchronous jobs.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.queue = queue
    app.state.keyring = keyring
    install_handlers(app)
    app.add_middleware(
        BodyLimit, limit=settings.max_body_bytes, upload_limit=settings.max_upload_bytes
    )

    def validate(body: bytes, tenant: str) -> tuple[Any, Any]:
        from meshing.errors import SpecError
        from meshing.reconstruct.readers import use_uploads
        from meshing.spec import parse_job

        if not body.strip():
            raise Problem(
                400,
                "invalid_json",
                "the request body is empty; send a job description",
                errors=[("$", "empty body")],
            )
        try:
            job = parse_job(body)
            files = _file_nodes(job)
            for node_path, node in files:
                if node.path is not None:
                    msg = "the service reads files only as uploads: POST /v1/uploads, then `upload`"
                    raise Problem(422, "invalid_spec", f"{node_path}.path: {msg}",
                                  errors=[(f"{node_path}.path", msg)])  # fmt: skip
            resolver = upload_resolver(queue.redis, queue.store, settings.key_prefix, tenant)
            with use_uploads(resolver):
                est = estimates.get(job, settings.max_vertices, scope=tenant if files else "")
        except SpecError as exc:
            raise _spec_problem(exc) from None
        except (ArithmeticError, ValueError) as exc:
            # values the schema allows but the estimate cannot work with (denormal sizes)
            log.warning("pre-flight estimate failed: %r", exc)
            message = "sizes out of the range the mesher can estimate (too small or too large)"
            raise Problem(422, "unestimable", message, errors=[("$", message)]) from None
        return job, est

    def _estimate_doc(est: Any) -> dict[str, Any]:
        return {
            "vertices": int(est.vertices),
            "max_vertices": int(est.max_vertices),
            "volume": float(est.volume),
            "area": float(est.area),
            "bounds": {"min": list(est.bounds[0]), "max": list(est.bounds[1])},
        }

    def _check_media(request: Request) -> None:
        ctype = request.headers.get("content-type", "application/json")
        if "json" not in ctype.lower():
            raise Problem(415, "unsupported_media_type", "send the job description as JSON")

    def _check_webhook(url: str | None) -> str | None:
        if url is None:
            return None
        parts = urllib.parse.urlsplit(url)
        if not settings.webhook_secret:
            reason = "webhooks are not enabled on this server"
        elif parts.scheme not in ("http", "https") or not parts.hostname:
            reason = "must be an http(s) URL"
        elif parts.hostname.lower() not in settings.webhook_allow:
            reason = "host is not on the server's webhook allow-list"
        else:
            return url
        raise Problem(
            422, "invalid_webhook", f"webhook: {reason}", errors=[("query.webhook", reason)]
        )

    # --- jobs --------------------------------------------------------------------------------

    @app.post(
        "/v1/jobs",
        status_code=202,
        operation_id="createJob",
        tags=["jobs"],
        openapi_extra=_JOB_BODY,
    )
    def create_job(
        request: Request,
        response: Response,
        tenant: Tenant,
        body: bytes = Depends(_body),
        idempotency_key: Annotated[str | None, Header(max_length=255)] = None,
        webhook: Annotated[str | None, Query(max_length=2000)] = None,
    ) -> dict[str, Any]:
        """Submit a job description; the job is meshed asynchronously."""
        _check_media(request)
        hook = _check_webhook(webhook)
        job, est = validate(body, tenant)
        spec = job.model_dump(mode="json")
        try:
            rec, created = queue.submit(
                tenant,
                spec,
                estimate=_estimate_doc(est),
                webhook=hook,
                idempotency_key=idempotency_key,
            )
        except IdempotencyConflict:
            raise Problem(
                422,
                "idempotency_key_reused",
                "this Idempotency-Key was used with a different request",
            ) from None
        except IdempotencyPending:
            raise Problem(
                409,
                "idempotency_in_flight",
                "a request with this Idempotency-Key is still being processed",
                headers={"Retry-After": "1"},
            ) from None
        except Refused as exc:
            raise Problem(
                429, exc.code, exc.message, headers={"Retry-After": str(exc.retry_after)}
            ) from None
        response.headers["Location"] = f"/v1/jobs/{rec.id}"
        if not created:
            response.headers["Idempotent-Replayed"] = "true"
        return job_resource(rec)

    @app.post(
        "/v1/jobs:validate",
        operation_id="validateJob",
        tags=["jobs"],
        openapi_extra=_JOB_BODY,
    )
    def validate_job(request: Request, tenant: Tenant, body: bytes = Depends(_body)):
        """Check a job description and estimate its size; nothing is enqueued."""
        _check_media(request)
        job, est = validate(body, tenant)
        return {"job": job.model_dump(mode="json"), "estimate": _estimate_doc(est)}

    @app.get("/v1/jobs", operation_id="listJobs", tags=["jobs"])
    def list_jobs(
        response: Response,
        tenant: Tenant,
        page_size: Annotated[int, Query(ge=1, le=100)] = 20,
        page_token: Annotated[str | None, Query(max_length=500)] = None,
    ):
        """The caller's jobs, newest first."""
        cursor = _decode_token(page_token) if page_token else None
        recs, nxt = queue.records.list(tenant, page_size, cursor)
        token = _encode_token(nxt) if nxt else None
        if token:
            response.headers["Link"] = (
                f'</v1/jobs?page_size={page_size}&page_token={token}>; rel="next"'
            )
        return {"jobs": [job_resource(r) for r in recs], "next_page_token": token}

    @app.get("/v1/jobs/{job_id}", operation_id="getJob", tags=["jobs"])
    async def get_job(
        job_id: str,
        tenant: Tenant,
        response: Response,
        wait: Annotated[float, Query(ge=0, le=MAX_WAIT_S)] = 0,
    ):
        """A job's state, progress, timings and error; ``wait`` long-polls (seconds) until it
        ends."""
        rec = await run_in_threadpool(find_job, queue, job_id, tenant)
        deadline = time.monotonic() + wait
        while not rec.done and time.monotonic() < deadline:
            await asyncio.sleep(min(0.25, max(deadline - time.monotonic(), 0)))
            rec = await run_in_threadpool(find_job, queue, job_id, tenant)
        if not rec.done:
            response.headers["Retry-After"] = "2"
        return job_resource(rec)

    @app.post("/v1/jobs/{job_id}:cancel", operation_id="cancelJob", tags=["jobs"])
    def cancel_job(rec: OwnJob, tenant: Tenant):
        """Cancel a job: at once when queued, between iterations when running."""
        if not rec.done:
            queue.cancel(rec.id)
        return job_resource(find_job(queue, rec.id, tenant))

    @app.delete("/v1/jobs/{job_id}", status_code=204, operation_id="deleteJob", tags=["jobs"])
    def delete_job(rec: OwnJob) -> Response:
        """Remove a job and its results (a running job is canceled first)."""
        queue.delete(rec)
        return Response(status_code=204)

    # --- results -----------------------------------------------------------------------------

    def _ready(rec: JobRecord) -> None:
        if rec.state != "succeeded":
            why = f"the job is {rec.state}"
            if rec.state == "failed" and rec.error:
                why += f": {rec.error.get('message', '')}"
            raise Problem(
                409,
                "not_ready",
                f"{why}; results exist once it succeeded",
                headers={"Retry-After": "2"} if not rec.done else None,
            )

    def _send(request: Request, rec: JobRecord, arts: list[dict], filename: str, media: str):
        if len(arts) == 1:
            etag = f'"{arts[0]["sha256"]}"'
        else:
            etag = (
                '"' + hashlib.sha256("".join(a["sha256"] for a in arts).encode()).hexdigest() + '"'
            )
        headers = {
            "ETag": etag,
            "Content-Disposition": f'attachment; filename="{filename}"',
            "Cache-Control": "private, max-age=3600",
        }
        inm = request.headers.get("if-none-match")
        if inm and etag in [t.strip() for t in inm.split(",")] or inm == "*":
            return Response(status_code=304, headers=headers)
        if len(arts) == 1:
            path = queue.store.local_path(arts[0]["key"])
            if path is not None and path.exists():
                return FileResponse(path, media_type=media, headers=headers)
            with queue.store.open(arts[0]["key"]) as fh:
                return Response(fh.read(), media_type=media, headers=headers)
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
            for a in arts:
                with queue.store.open(a["key"]) as fh:
                    zf.writestr(a["name"].replace("mesh", rec.id, 1), fh.read())
        return Response(buf.getvalue(), media_type="application/zip", headers=headers)

    @app.get("/v1/jobs/{job_id}/mesh", operation_id="getMesh", tags=["results"])
    def get_mesh(
        request: Request,
        rec: OwnJob,
        format: Annotated[str | None, Query(pattern="^(vtu|msh|mesh|xdmf|inp|ply|stl)$")] = None,
    ):
        """The mesh in one of the formats the job asked for (xdmf: a zip of its four files)."""
        fmt = format or rec.outputs[0]
        _ready(rec)
        arts = [a for a in rec.artifacts if a.get("format") == fmt]
        if not arts:
            raise Problem(
                404,
                "format_not_produced",
                f"this job did not produce {fmt}; list it in the job's outputs",
                errors=[("query.format", f"not among the outputs {rec.outputs}")],
            )
        if fmt == "xdmf":
            return _send(request, rec, arts, f"{rec.id}.zip", "application/zip")
        return _send(request, rec, arts, f"{rec.id}.{fmt}", arts[0]["media_type"])

    @app.get("/v1/jobs/{job_id}/report", operation_id="getReport", tags=["results"])
    def get_report(request: Request, rec: OwnJob):
        """The quality report (JSON)."""
        _ready(rec)
        art = rec.artifact("report.json")
        return _send(request, rec, [art], f"{rec.id}.report.json", "application/json")

    @app.get("/v1/jobs/{job_id}/surface", operation_id="getSurface", tags=["results"])
    def get_surface(request: Request, rec: OwnJob):
        """The boundary surface for viewers: positions, triangles, tags, per-face quality."""
        _ready(rec)
        art = rec.artifact("surface.json")
        return _send(request, rec, [art], f"{rec.id}.surface.json", "application/json")

    @app.get("/v1/jobs/{job_id}/volume", operation_id="getVolume", tags=["results"])
    def get_volume(request: Request, rec: OwnJob):
        """All points and tets with each tet's minimum dihedral angle (the web page's clipping
        plane); jobs with very many tets have none (404)."""
        _ready(rec)
        art = rec.artifact("volume.json")
        if art is None:
            raise Problem(404, "volume_not_produced", "this job's mesh is too large for /volume")
        return _send(request, rec, [art], f"{rec.id}.volume.json", "application/json")

    @app.get("/v1/jobs/{job_id}/description", operation_id="getDescription", tags=["jobs"])
    def get_description(request: Request, rec: OwnJob):
        """The job description as the service accepted it (defaults filled in): submitting it
        again reproduces the mesh."""
        body = json.dumps(rec.spec, indent=1).encode()
        headers = {"Content-Disposition": f'attachment; filename="{rec.id}.job.json"'}
        return Response(body, media_type="application/json", headers=headers)

    # --- uploads -----------------------------------------------------------------------------

    @app.post("/v1/uploads", status_code=201, operation_id="createUpload", tags=["uploads"])
    async def create_upload(request: Request, tenant: Tenant):
        """Store a geometry file (multipart field ``file``) for a job's ``file`` node, which names
        it by the returned ``id`` (``{"type": "file", "upload": id}``); only this tenant's jobs
        can read it. An upload takes one token of the tenant's rate limit (shared with job
        submissions) and counts against its stored-bytes quota until it expires after the
        retention period (429 ``rate_limited`` or ``quota`` with Retry-After)."""
        form = await request.form(max_files=1, max_fields=4)
        item = form.get("file")
        if item is None or isinstance(item, str):
            raise Problem(
                422,
                "invalid_upload",
                "send the file as the multipart field 'file'",
                errors=[("file", "missing")],
            )
        name = (item.filename or "upload").rsplit("/", 1)[-1]
        ext = name.rsplit(".", 1)[-1].lower() if "." in name else ""
        if ext not in UPLOAD_TYPES:
            raise Problem(
                422,
                "invalid_upload",
                f"file type must be one of {', '.join(UPLOAD_TYPES)}",
                errors=[("file", f"unsupported type {ext!r}")],
            )
        data = await item.read()
        try:  # one token of the tenant's rate limit; the bytes count against its quota at once
            await run_in_threadpool(queue.limits.admit_upload, tenant, len(data))
        except Refused as exc:
            raise Problem(
                429, exc.code, exc.message, headers={"Retry-After": str(exc.retry_after)}
            ) from None
        upload_id = "up_" + secrets.token_hex(12)
        try:
            art = await run_in_threadpool(
                queue.store.put_bytes,
                tenant,
                upload_id,
                "data",
                f"upload.{ext}",
                data,
                "application/octet-stream",
            )
            doc = {
                "id": upload_id,
                "filename": name[:200],
                "format": ext,
                "size": art.size,
                "sha256": art.sha256,
                "created_at": _iso(time.time()),
            }
            await run_in_threadpool(
                register_upload,
                queue.redis,
                settings.key_prefix,
                tenant,
                upload_id,
                {**doc, "key": art.key},
                settings.retention_s,
            )
        except BaseException:  # not stored: its bytes do not count
            queue.store.delete_job(tenant, upload_id)
            await run_in_threadpool(queue.limits.release_bytes, tenant, len(data))
            raise
        return JSONResponse(doc, status_code=201, headers={"Location": f"/v1/uploads/{upload_id}"})

    # --- operations --------------------------------------------------------------------------

    @app.get("/healthz", operation_id="healthz", tags=["operations"])
    def healthz():
        """The API process is up."""
        return {"status": "ok"}

    @app.get("/readyz", operation_id="readyz", tags=["operations"])
    def readyz():
        """Redis answers and at least one worker is alive."""
        queue.redis.ping()
        workers = queue.workers_alive()
        if workers == 0:
            raise Problem(
                503, "no_workers", "no worker process is alive", headers={"Retry-After": "5"}
            )
        return {"status": "ready", "redis": "ok", "workers": workers}

    @app.get(
        "/metrics", operation_id="metrics", tags=["operations"], response_class=PlainTextResponse
    )
    def metrics():
        """Prometheus text format: jobs by state, job durations, queue length, workers."""
        counts = queue.records.counts()
        m = queue.records.metrics()
        lines = [
            "# HELP meshgen_jobs Jobs not yet ended, by state.",
            "# TYPE meshgen_jobs gauge",
        ]
        lines += [f'meshgen_jobs{{state="{s}"}} {counts[s]}' for s in ("queued", "running")]
        lines += [
            "# HELP meshgen_jobs_ended_total Jobs ended, by state.",
            "# TYPE meshgen_jobs_ended_total counter",
        ]
        lines += [
            f'meshgen_jobs_ended_total{{state="{s}"}} {int(m.get(f"ended:{s}", 0))}'
            for s in STATES
            if s not in ("queued", "running")
        ]
        lines += [
            "# HELP meshgen_jobs_submitted_total Jobs accepted.",
            "# TYPE meshgen_jobs_submitted_total counter",
            f"meshgen_jobs_submitted_total {int(m.get('submitted', 0))}",
            "# HELP meshgen_job_duration_seconds Run time of ended jobs.",
            "# TYPE meshgen_job_duration_seconds histogram",
        ]
        from worker.records import DURATION_BUCKETS

        for b in DURATION_BUCKETS:
            n = int(m.get(f"duration_le:{b}", 0))
            lines.append(f'meshgen_job_duration_seconds_bucket{{le="{b}"}} {n}')
        count = int(m.get("duration_count", 0))
        lines += [
            f'meshgen_job_duration_seconds_bucket{{le="+Inf"}} {count}',
            f"meshgen_job_duration_seconds_sum {m.get('duration_sum', 0.0):.3f}",
            f"meshgen_job_duration_seconds_count {count}",
            "# TYPE meshgen_queue_length gauge",
            f"meshgen_queue_length {queue.queue_length()}",
            "# TYPE meshgen_workers gauge",
            f"meshgen_workers {queue.workers_alive()}",
        ]
        return PlainTextResponse(
            "\n".join(lines) + "\n", media_type="text/plain; version=0.0.4; charset=utf-8"
        )

    # --- the web page ------------------------------------------------------------------------

    @app.get("/", include_in_schema=False, response_class=HTMLResponse)
    def page() -> HTMLResponse:
        """The single-page front end, with the settings it needs in a meta tag."""
        config = {
            "max_upload_bytes": settings.max_upload_bytes,
            "max_body_bytes": settings.max_body_bytes,
            "keys_required": not keyring.open_mode,
            "formats": list(OUTPUT_FORMATS),
            "upload_types": list(UPLOAD_TYPES),
            "built": (STATIC_DIR / "build" / "app.js").is_file(),
        }
        text = (STATIC_DIR / "index.html").read_text(encoding="utf-8")
        text = text.replace("{{config}}", html.escape(json.dumps(config), quote=True))
        return HTMLResponse(text, headers={"Cache-Control": "no-cache"})

    app.mount("/static", StaticFiles(directory=STATIC_DIR, check_dir=False), name="static")

    _install_openapi(app)
    return app


async def _body(request: Request) -> bytes:
    return await request.body()


PROBLEM_SCHEMA = {
    "type": "object",
    "title": "Problem",
    "description": "RFC 9457 problem document",
    "required": ["type", "title", "status", "detail", "code"],
    "properties": {
        "type": {"type": "string"},
        "title": {"type": "string"},
        "status": {"type": "integer"},
        "detail": {"type": "string"},
        "instance": {"type": "string"},
        "code": {"type": "string"},
        "errors": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["path", "message"],
                "properties": {"path": {"type": "string"}, "message": {"type": "string"}},
            },
        },
    },
}

PROBLEM_STATUSES = {
    400: "malformed request (invalid JSON, nesting too deep, bad page token)",
    401: "missing or invalid API key",
    404: "no such job (or another tenant's), or a result this job does not have",
    409: "the job has no results (yet), or the same Idempotency-Key is in flight",
    413: "the request body exceeds the limit",
    415: "the body is not JSON",
    422: "invalid values; `errors` names the JSON path of each",
    429: "the tenant's submission rate or quota is exceeded (Retry-After)",
    503: "the job store is unavailable, or no worker is alive (Retry-After)",
}
"""Error responses the OpenAPI document lists (each a problem document)."""


def _error_statuses(path: str, method: str, op: dict[str, Any]) -> list[int]:
    """The error statuses an operation can answer with (see :data:`PROBLEM_STATUSES`)."""
    if path == "/healthz":
        return []
    statuses = {503}
    if op.get("security"):
        statuses.add(401)
    if op.get("parameters") or "requestBody" in op:
        statuses.add(422)
    if "{job_id}" in path:
        statuses.add(404)
    if "requestBody" in op or op.get("operationId") == "createUpload":
        statuses |= {400, 413, 415, 422}
    if op.get("operationId") == "createJob":
        statuses |= {409, 429}
    if op.get("operationId") == "listJobs":
        statuses.add(400)
    if op.get("tags") == ["results"]:
        statuses.add(409)
    return sorted(statuses)


MESH_MEDIA_TYPES = ("application/xml", "text/plain", "application/octet-stream", "model/stl")
"""Media types of the mesh files (``worker.tasks.MEDIA_TYPES``); xdmf comes as a zip."""

JOB_LINKS = {
    "GetJob": "getJob",
    "CancelJob": "cancelJob",
    "DeleteJob": "deleteJob",
    "GetMesh": "getMesh",
    "GetReport": "getReport",
    "GetSurface": "getSurface",
    "GetVolume": "getVolume",
    "GetDescription": "getDescription",
}
"""OpenAPI links from a created job to the operations on it (clients and stateful fuzzers)."""


def _document_links(doc: dict[str, Any]) -> None:
    """Links from ``createJob``'s 202, and the multipart body of ``createUpload``."""
    for item in doc.get("paths", {}).values():
        for op in item.values():
            if op.get("operationId") == "createJob":
                accepted = op["responses"].setdefault("202", {"description": "accepted"})
                accepted["links"] = {
                    name: {"operationId": target, "parameters": {"job_id": "$response.body#/id"}}
                    for name, target in JOB_LINKS.items()
                }
            if op.get("operationId") == "getMesh":
                media = sorted({*MESH_MEDIA_TYPES, "application/zip"})
                op["responses"]["200"]["content"] = {m: {} for m in media}
            if op.get("operationId") == "createUpload" and "requestBody" not in op:
                op["requestBody"] = {
                    "required": True,
                    "content": {
                        "multipart/form-data": {
                            "schema": {
                                "type": "object",
                                "required": ["file"],
                                "additionalProperties": False,
                                "properties": {
                                    "file": {
                                        "type": "string",
                                        "contentMediaType": "application/octet-stream",
                                    }
                                },
                            }
                        }
                    },
                }


def _install_openapi(app: FastAPI) -> None:
    """Put the job description's JSON Schema into the OpenAPI components."""
    from fastapi.openapi.utils import get_openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        from meshing.spec import MeshJob

        doc = get_openapi(
            title=app.title, version=app.version, description=app.description, routes=app.routes
        )
        schema = MeshJob.model_json_schema(ref_template="#/components/schemas/{model}")
        defs = schema.pop("$defs", {})
        comps = doc.setdefault("components", {}).setdefault("schemas", {})
        comps.update(defs)
        comps["MeshJob"] = schema
        comps["Problem"] = PROBLEM_SCHEMA
        for path, item in doc.get("paths", {}).items():
            for method, op in item.items():
                for status in _error_statuses(path, method, op):
                    op.setdefault("responses", {})[str(status)] = {
                        "description": PROBLEM_STATUSES[status],
                        "content": {
                            "application/problem+json": {
                                "schema": {"$ref": "#/components/schemas/Problem"}
                            }
                        },
                    }
        _document_links(doc)
        app.openapi_schema = doc
        return doc

    app.openapi = openapi
