"""Typed errors of the numerical core.

Every error a user can cause carries a machine-readable ``code`` and, for job descriptions,
the JSON path of the offending value, so the CLI prints one clear line and the service maps
it to an RFC 9457 problem document.
"""

from __future__ import annotations


class MeshgenError(Exception):
    """Base class of all meshgen errors."""

    code = "meshgen_error"

    def __init__(self, message: str, *, code: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        if code is not None:
            self.code = code

    def __str__(self) -> str:
        return self.message


class SpecError(MeshgenError, ValueError):
    """An invalid job description; ``errors`` lists ``(json_path, message)`` pairs."""

    code = "invalid_spec"

    def __init__(
        self, message: str, *, errors: list[tuple[str, str]] | None = None, code: str | None = None
    ) -> None:
        super().__init__(message, code=code)
        self.errors = errors or []


class LimitError(SpecError):
    """A valid description whose cost exceeds a configured limit (vertex cap, too-fine h)."""

    code = "limit_exceeded"


class EmptyDomainError(SpecError):
    """The domain has nothing inside its bounds."""

    code = "empty_domain"


class MeshingError(MeshgenError, RuntimeError):
    """The mesher failed on a valid description; ``cause`` says why."""

    code = "meshing_failed"
