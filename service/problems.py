"""RFC 9457 problem documents (``application/problem+json``) for every error the API returns.

A problem has ``type`` (``urn:meshgen:problem:<code>``), ``title``, ``status``, ``detail``,
``instance`` (the request path), ``code``, and for invalid input ``errors``: a list of
``{"path", "message"}`` naming the JSON path of each offending value. Input values are never
echoed, so a problem stays small whatever was sent (at most :data:`MAX_ERRORS` entries).
"""

from __future__ import annotations

import logging
import re
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import TimeoutError as RedisTimeoutError
from starlette.exceptions import HTTPException as StarletteHTTPException

__all__ = ["MEDIA_TYPE", "Problem", "install_handlers", "problem_response"]

log = logging.getLogger(__name__)

MEDIA_TYPE = "application/problem+json"
MAX_ERRORS = 20
TITLES = {
    400: "Bad request",
    401: "Unauthorized",
    404: "Not found",
    405: "Method not allowed",
    409: "Conflict",
    413: "Content too large",
    415: "Unsupported media type",
    422: "Unprocessable content",
    429: "Too many requests",
    500: "Internal server error",
    503: "Service unavailable",
}


class Problem(Exception):
    """Raise to answer with a problem document."""

    def __init__(
        self,
        status: int,
        code: str,
        detail: str,
        *,
        errors: list[tuple[str, str]] | None = None,
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(detail)
        self.status = status
        self.code = code
        self.detail = detail
        self.errors = errors
        self.headers = headers


SEGMENT = re.compile(r"[^.\[\]]{41,}")
"""A path segment (an object key) longer than 40 characters: a client's key, cut short."""


def short_path(path: str) -> str:
    """``path`` with every key longer than 40 characters cut to 37 + ``...``, so a problem
    never carries a long input back (the spec's messages cut values the same way)."""
    return SEGMENT.sub(lambda m: m.group(0)[:37] + "...", path)[:300]


def problem_response(
    status: int,
    code: str,
    detail: str,
    instance: str = "",
    errors: list[tuple[str, str]] | None = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    body: dict[str, Any] = {
        "type": f"urn:meshgen:problem:{code}",
        "title": TITLES.get(status, "Error"),
        "status": status,
        "detail": detail[:1000],
        "instance": instance,
        "code": code,
    }
    if errors:
        body["errors"] = [
            {"path": short_path(p), "message": m[:300]} for p, m in errors[:MAX_ERRORS]
        ]
    return JSONResponse(body, status_code=status, media_type=MEDIA_TYPE, headers=headers)


def _loc_path(loc: tuple) -> str:
    """``("query", "page_size")`` -> ``query.page_size``; ``("body", "a", 0)`` -> ``a[0]``."""
    parts = list(loc)
    out = ""
    if parts and parts[0] == "body":
        parts = parts[1:]
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "$"


def install_handlers(app: FastAPI) -> None:
    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem):
        return problem_response(
            exc.status, exc.code, exc.detail, request.url.path, exc.errors, exc.headers
        )

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError):
        errors = [(_loc_path(tuple(e.get("loc", ()))), str(e.get("msg", ""))) for e in exc.errors()]
        first = f"{errors[0][0]}: {errors[0][1]}" if errors else "invalid request"
        return problem_response(422, "invalid_request", first, request.url.path, errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        detail = exc.detail if isinstance(exc.detail, str) else TITLES.get(exc.status_code, "")
        return problem_response(
            exc.status_code, code, detail, request.url.path, headers=getattr(exc, "headers", None)
        )

    @app.exception_handler(RedisConnectionError)
    @app.exception_handler(RedisTimeoutError)
    async def _redis_down(request: Request, exc: Exception):
        log.warning("Redis unavailable: %s", exc)
        return problem_response(
            503,
            "unavailable",
            "the job store is unavailable; try again shortly",
            request.url.path,
            headers={"Retry-After": "5"},
        )

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception):
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return problem_response(500, "internal_error", "internal error", request.url.path)
