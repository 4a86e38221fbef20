"""Data files as data nodes: triangle files (STL, OBJ, PLY, OFF) as soups, point files (PLY or
XYZ with normals) as point clouds, JSON as contour stacks.

``read_data_file(path, as_=None)`` returns the keyword arguments of the node's class. Where the
bytes come from is the caller's business: the library and CLI read ``path`` nodes directly, the
service's worker installs a resolver for ``upload`` ids with :func:`use_uploads` (an id never
reaches the file system otherwise).
"""

from __future__ import annotations

import contextlib
import contextvars
import json
import logging
import os
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from meshing.reconstruct.node import DataError

__all__ = ["FILE_TYPES", "MAX_FILE_ITEMS", "read_data_file", "resolve_upload", "use_uploads"]

log = logging.getLogger(__name__)

FILE_TYPES = {
    "stl": "soup",
    "obj": "soup",
    "off": "soup",
    "ply": "soup",  # a PLY without faces is read as points
    "xyz": "points",
    "json": "contours",
}
"""File extension -> the data node it is read as by default."""

MAX_FILE_ITEMS = 5_000_000
"""Most faces or points read from one file."""

_UPLOADS: contextvars.ContextVar[Callable[[str], Path] | None] = contextvars.ContextVar(
    "meshgen_uploads", default=None
)


@contextlib.contextmanager
def use_uploads(resolver: Callable[[str], Path]) -> Iterator[None]:
    """Within the block, ``file`` nodes with an ``upload`` id are read from ``resolver(id)``."""
    token = _UPLOADS.set(resolver)
    try:
        yield
    finally:
        _UPLOADS.reset(token)


def resolve_upload(upload_id: str) -> Path:
    """The local file of an upload id (raises DataError without a resolver or for unknown ids)."""
    resolver = _UPLOADS.get()
    if resolver is None:
        raise DataError("upload", "uploads can only be used through the service")
    path = resolver(upload_id)
    if path is None:
        raise DataError("upload", f"no upload {upload_id!r}")
    return Path(path)


def _kind_of(path: Path, as_: str | None) -> tuple[str, str]:
    ext = path.suffix.lower().lstrip(".")
    if ext not in FILE_TYPES:
        known = ", ".join(sorted(FILE_TYPES))
        raise DataError("path", f"unsupported file type {ext!r} (supported: {known})")
    return ext, as_ or FILE_TYPES[ext]


def read_data_file(path: str | os.PathLike, as_: str | None = None, name: str = "") -> dict:
    """Read a data file into the keyword arguments of its node class.

    Returns
    -------
    dict
        ``{"kind": "soup", "vertices": (k, 3), "faces": (m, 3)}``,
        ``{"kind": "points", "points": (n, 3), "normals": (n, 3)}`` or
        ``{"kind": "contours", "sections": [...], "axis"?, "epsilon"?, "field"?}``.
    """
    path = Path(path)
    shown = name or path.name
    ext, kind = _kind_of(path, as_)
    if not path.is_file():
        raise DataError("path", f"no such file: {shown}")
    if path.stat().st_size == 0:
        raise DataError("path", f"{shown} is empty")
    if kind == "contours":
        return _read_contours(path, shown)
    if ext == "xyz":
        if kind != "points":
            raise DataError("as", "an XYZ file holds points: use as='points'")
        return _read_xyz(path, shown)
    return _read_mesh(path, ext, kind, shown)


def _read_xyz(path: Path, shown: str) -> dict:
    try:
        data = np.loadtxt(path, dtype=np.float64, ndmin=2, comments="#", max_rows=MAX_FILE_ITEMS)
    except ValueError as exc:
        raise DataError("path", f"{shown} is not an XYZ file of numbers: {exc}") from None
    if data.shape[1] != 6:
        raise DataError(
            "path", f"{shown}: XYZ lines need 6 numbers (x y z nx ny nz), found {data.shape[1]}"
        )
    return {"kind": "points", "points": data[:, :3], "normals": data[:, 3:]}


def _read_mesh(path: Path, ext: str, kind: str, shown: str) -> dict:
    import meshio

    fmt = {"stl": "stl", "obj": "obj", "off": "off", "ply": "ply"}[ext]
    try:
        mesh = meshio.read(path, file_format=fmt)
    except Exception as exc:  # meshio raises many types for malformed files
        raise DataError("path", f"{shown} is not a readable {ext.upper()} file ({exc})") from None
    pts = np.asarray(mesh.points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[0] == 0:
        raise DataError("path", f"{shown} holds no points")
    if pts.shape[1] == 2:
        pts = np.c_[pts, np.zeros(len(pts))]
    tris = [np.asarray(c.data) for c in mesh.cells if c.type == "triangle"]
    quads = [np.asarray(c.data) for c in mesh.cells if c.type == "quad"]
    faces = tris + [q[:, [0, 1, 2]] for q in quads] + [q[:, [0, 2, 3]] for q in quads]
    if kind == "points" or (ext == "ply" and not faces):
        normals = _point_normals(mesh)
        if normals is None:
            raise DataError("path", f"{shown}: points need normals (nx, ny, nz) per vertex")
        return {"kind": "points", "points": pts, "normals": normals}
    if not faces:
        raise DataError("path", f"{shown} holds no triangles")
    f = np.concatenate(faces).astype(np.int64)
    if f.shape[0] > MAX_FILE_ITEMS:
        raise DataError("path", f"{shown}: {f.shape[0]} faces exceed the limit {MAX_FILE_ITEMS}")
    return {"kind": "soup", "vertices": pts, "faces": f}


def _point_normals(mesh) -> np.ndarray | None:
    data = mesh.point_data
    for key in ("normals", "Normals", "normal"):
        if key in data:
            return np.asarray(data[key], dtype=np.float64).reshape(-1, 3)
    if all(k in data for k in ("nx", "ny", "nz")):
        return np.stack([np.asarray(data[k], dtype=np.float64) for k in ("nx", "ny", "nz")], 1)
    return None


def _read_contours(path: Path, shown: str) -> dict:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError("path", f"{shown} is not a JSON file ({exc})") from None
    if isinstance(doc, list):
        doc = {"sections": doc}
    if not isinstance(doc, dict) or "sections" not in doc:
        raise DataError("path", f'{shown}: expected {{"sections": [...]}} or a list of sections')
    out = {"kind": "contours", "sections": doc["sections"]}
    for key in ("axis", "epsilon", "field"):
        if key in doc:
            out[key] = doc[key]
    return out
