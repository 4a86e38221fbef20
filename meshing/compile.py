"""Spec node tree -> implicit tree: the only module that knows both sides.

``compile_domain`` is duck-typed: a node is anything with a ``type`` attribute (or key) and the
field names of ``shared/SPEC-FORMAT.md``, so it takes the pydantic models of ``meshing.spec``,
plain dicts parsed from JSON, or ``types.SimpleNamespace`` trees alike. Builders are registered
per node type in ``BUILDERS``, the single registry of what the mesher can compile; data nodes
(contours, point clouds, soups, files) build through :mod:`meshing.reconstruct`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from meshing.errors import SpecError
from meshing.implicit import (
    Box,
    Cone,
    Cylinder,
    Difference,
    Ellipsoid,
    Halfspace,
    Implicit,
    Intersection,
    Rotate,
    Scale,
    Sphere,
    Torus,
    Translate,
    Twist,
    Union,
)

__all__ = ["BUILDERS", "compile_domain", "register_builder"]

_MISSING = object()

Builder = Callable[[Any, str, Callable[[Any, str], Implicit]], Implicit]
"""``builder(node, path, compile_child) -> Implicit``; ``compile_child(sub_node, sub_path)``."""


def _get(node: Any, key: str, default: Any = _MISSING, *, path: str = "") -> Any:
    if isinstance(node, dict):
        value = node.get(key, default)
    else:
        value = getattr(node, key, default)
    if value is _MISSING:
        raise SpecError(f"{path}: missing field `{key}`", errors=[(f"{path}.{key}", "is required")])
    return value


def _prim(cls: type[Implicit], *fields: str) -> Builder:
    def build(node, path, _compile):
        args = [_get(node, f, path=path) for f in fields]
        return cls(*args, name=_get(node, "name", None))

    return build


def _children(node, path, compile_child, minimum):
    kids = _get(node, "children", path=path)
    if kids is None or len(kids) < minimum:
        msg = f"needs at least {minimum} children"
        raise SpecError(f"{path}.children: {msg}", errors=[(f"{path}.children", msg)])
    return [compile_child(c, f"{path}.children[{i}]") for i, c in enumerate(kids)]


def _boolean(cls, minimum):
    def build(node, path, compile_child):
        return cls(_children(node, path, compile_child, minimum), name=_get(node, "name", None))

    return build


def _child(node, path, compile_child):
    return compile_child(_get(node, "child", path=path), f"{path}.child")


def _translate(node, path, compile_child):
    return Translate(
        _child(node, path, compile_child), _get(node, "offset", path=path), _get(node, "name", None)
    )


def _rotate(node, path, compile_child):
    return Rotate(
        _child(node, path, compile_child),
        _get(node, "axis", path=path),
        _get(node, "angle", path=path),
        center=_get(node, "center", None),
        name=_get(node, "name", None),
    )


def _scale(node, path, compile_child):
    return Scale(
        _child(node, path, compile_child), _get(node, "factor", path=path), _get(node, "name", None)
    )


def _twist(node, path, compile_child):
    return Twist(
        _child(node, path, compile_child),
        _get(node, "axis", path=path),
        _get(node, "rate", path=path),
        name=_get(node, "name", None),
    )


def _data(node, path, _compile):
    # imported here: CSG-only jobs never load the reconstruction kernels (numba)
    from meshing.reconstruct import build_data_node

    return build_data_node(node, path)


BUILDERS: dict[str, Builder] = {
    "sphere": _prim(Sphere, "center", "radius"),
    "box": _prim(Box, "center", "size"),
    "cylinder": _prim(Cylinder, "center", "axis", "radius", "height"),
    "cone": _prim(Cone, "base", "axis", "radius", "height"),
    "torus": _prim(Torus, "center", "axis", "major", "minor"),
    "ellipsoid": _prim(Ellipsoid, "center", "radii"),
    "halfspace": _prim(Halfspace, "point", "normal"),
    "union": _boolean(Union, 1),
    "intersection": _boolean(Intersection, 1),
    "difference": _boolean(Difference, 2),
    "translate": _translate,
    "rotate": _rotate,
    "scale": _scale,
    "twist": _twist,
    "contours": _data,
    "points": _data,
    "soup": _data,
    "file": _data,
}
"""Node type -> builder."""


def register_builder(node_type: str, builder: Builder) -> None:
    """Add (or replace) the builder of a node type, e.g. the data nodes of the reconstructors."""
    BUILDERS[node_type] = builder


def compile_domain(node: Any, path: str = "domain") -> Implicit:
    """Build the implicit tree of a spec node.

    Parameters
    ----------
    node
        A domain node (``meshing.spec`` model, dict or namespace with the SPEC-FORMAT fields).
    path
        JSON path of ``node``, used in error messages (``"sizing.fields[0].region"`` for a region).

    Raises
    ------
    SpecError
        Unknown or unsupported node type, missing field, or an invalid value; ``errors`` holds the
        JSON path of the offending node.
    """
    node_type = _get(node, "type", None)
    builder = BUILDERS.get(node_type) if isinstance(node_type, str) else None
    if builder is None:
        known = ", ".join(sorted(BUILDERS))
        msg = f"cannot compile node type {node_type!r} (this build knows: {known})"
        raise SpecError(f"{path}: {msg}", errors=[(path, msg)])
    try:
        return builder(node, path, compile_domain)
    except SpecError:
        raise
    except (ValueError, TypeError) as exc:
        msg = str(exc)
        raise SpecError(f"{path}: {msg}", errors=[(path, msg)]) from exc
