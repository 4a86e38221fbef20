"""Implicit functions from data: contour stacks, oriented point clouds, triangle soups, files.

The data nodes of SPEC-FORMAT (``contours``, ``points``, ``soup``, ``file``) compile to
:class:`~meshing.reconstruct.node.DataNode` primitives, so they mix with CSG primitives in
Booleans and transforms. See ALGORITHM.md sections 8 and 9 and DEVELOPERS.md.
"""

from __future__ import annotations

from typing import Any

from meshing.errors import SpecError
from meshing.reconstruct.contours import ContourStack, Section
from meshing.reconstruct.node import DataError, DataNode
from meshing.reconstruct.points import PointCloud
from meshing.reconstruct.readers import read_data_file, resolve_upload, use_uploads
from meshing.reconstruct.soup import TriangleSoup, repair_soup

__all__ = [
    "ContourStack",
    "DataError",
    "DataNode",
    "PointCloud",
    "Section",
    "TriangleSoup",
    "build_data_node",
    "read_data_file",
    "repair_soup",
    "use_uploads",
]


def _get(node: Any, key: str, default: Any = None) -> Any:
    if isinstance(node, dict):
        return node.get(key, default)
    return getattr(node, key, default)


def _build(kind: str, fields: dict, name: str | None) -> DataNode:
    eps = fields.get("epsilon")
    if kind == "soup":
        return TriangleSoup(fields["vertices"], fields["faces"], epsilon=eps, name=name)
    if kind == "points":
        return PointCloud(fields["points"], fields["normals"], epsilon=eps, name=name)
    return ContourStack(
        fields["sections"],
        epsilon=eps,
        axis=fields.get("axis") or "z",
        field=fields.get("field") or "vertical",
        name=name,
    )


def build_data_node(node: Any, path: str) -> DataNode:
    """Compile a data node (spec model or dict); errors name the JSON path below ``path``."""
    node_type = _get(node, "type")
    name = _get(node, "name")
    try:
        if node_type == "file":
            return _from_file(node, path, name)
        keys = {
            "soup": ("vertices", "faces", "epsilon"),
            "points": ("points", "normals", "epsilon"),
            "contours": ("sections", "epsilon", "axis", "field"),
        }[node_type]
        return _build(node_type, {k: _get(node, k) for k in keys}, name)
    except DataError as exc:
        where = f"{path}.{exc.where}" if exc.where else path
        raise SpecError(f"{where}: {exc.detail}", errors=[(where, exc.detail)]) from exc


def _from_file(node: Any, path: str, name: str | None) -> DataNode:
    upload = _get(node, "upload")
    local = _get(node, "path")
    as_ = _get(node, "as_") or (node.get("as") if isinstance(node, dict) else None)
    if (upload is None) == (local is None):
        raise DataError("", "give exactly one of `upload` and `path`")
    if upload is not None:
        try:
            data = read_data_file(resolve_upload(upload), as_, name=upload)
        except DataError as exc:  # the reader names `path`: the user gave `upload`
            where = "upload" if exc.where == "path" else exc.where
            raise DataError(where, exc.detail) from None
    else:
        data = read_data_file(local, as_)
    kind = data.pop("kind")
    eps = _get(node, "epsilon")
    if eps is not None:
        data["epsilon"] = eps
    if kind == "contours":
        # the same checks as a contours node in the job document
        from meshing.spec import Contours, _spec_error

        try:
            model = Contours.model_validate({"type": "contours", **data})
        except Exception as exc:  # pydantic.ValidationError
            err = _spec_error(exc) if hasattr(exc, "errors") else None
            detail = err.errors[0][1] if err is not None and err.errors else str(exc)
            where = err.errors[0][0] if err is not None and err.errors else ""
            raise DataError(where, f"{detail} (in the file)") from None
        data = {k: getattr(model, k) for k in ("sections", "epsilon", "axis", "field")}
    return _build(kind, data, name)
