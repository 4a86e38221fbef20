"""The mesh job description, version 1, as pydantic v2 models.

This module is the executable form of ``shared/SPEC-FORMAT.md``: the one contract between the
HTTP API, the web page, the CLI and the library. Every model forbids unknown keys, numbers are
strict (no booleans, no strings; JSON integers are accepted where a float is expected) and must
be finite, and the domain is a tree of nodes discriminated on ``"type"``.

Use :func:`parse_job` rather than ``MeshJob.model_validate``: it reads JSON text or files, checks
the size limits of the tree without recursion *before* pydantic descends into it, and turns
validation errors into one :class:`~meshing.errors.SpecError` whose ``errors`` are
``(json_path, message)`` pairs such as ``("domain.children[1].radius", "must be > 0 (got -1)")``.
"""

from __future__ import annotations

import functools
import gc
import json
import math
import operator
import types
import typing
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any, Literal

import pydantic_core
from pydantic import (
    AfterValidator,
    AllowInfNan,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    Strict,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from meshing.errors import SpecError

__all__ = [
    "MAX_DATA_ITEMS",
    "MAX_DEPTH",
    "MAX_NODES",
    "NODE_TYPES",
    "OUTPUT_FORMATS",
    "Bounds",
    "Box",
    "Cone",
    "ContourSection",
    "Contours",
    "Cylinder",
    "Difference",
    "Ellipsoid",
    "File",
    "Halfspace",
    "Intersection",
    "MeshJob",
    "Node",
    "Options",
    "Rotate",
    "Scale",
    "SizeField",
    "Sizing",
    "Sphere",
    "Torus",
    "Translate",
    "Twist",
    "Union",
    "iter_node_paths",
    "iter_nodes",
    "job_schema",
    "node_children",
    "parse_job",
]

MAX_DEPTH = 32
"""Deepest node tree accepted (the root is at depth 1), for the domain and each sizing region."""
MAX_NODES = 5000
"""Most nodes accepted in one job, counting the domain and all sizing regions together."""
OUTPUT_FORMATS = ("vtu", "msh", "mesh", "xdmf", "inp", "ply", "stl")
"""Output formats a job may request; a file's extension equals its format name."""
ZERO_LENGTH = 1e-12
"""Axes and normals shorter than this are rejected as zero vectors."""


# --- scalars and vectors -------------------------------------------------------------------------


def _got(value: Any) -> str:
    """A short JSON-like rendering of an offending input, safe for any (deep, huge) value."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value) if value.bit_length() <= 64 else "a very large integer"
    if isinstance(value, float):
        if math.isnan(value):
            return "NaN"
        if math.isinf(value):
            return "Infinity" if value > 0 else "-Infinity"
        # JSON does not tell 1 from 1.0: show integral values as the user most likely wrote them
        return str(int(value)) if value.is_integer() and abs(value) < 1e15 else repr(value)
    if isinstance(value, str):
        return json.dumps(value if len(value) <= 40 else value[:37] + "...")
    if isinstance(value, list | tuple):
        scalar = (type(None), bool, int, float)
        if len(value) <= 4 and all(isinstance(v, scalar) for v in value):
            return "[" + ", ".join(_got(v) for v in value) + "]"
        return f"an array of {len(value)} items"
    if isinstance(value, dict):
        return "an object"
    return type(value).__name__


def _three(value: Any) -> Any:
    """Before-validator of 3-vectors: a JSON array (or Python list/tuple) of exactly 3 items."""
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise PydanticCustomError(
            "vector3", "must be an array of 3 numbers (got {got})", {"got": _got(value)}
        )
    return value


def _two(value: Any) -> Any:
    """Before-validator of 2-D points: a JSON array of exactly 2 items."""
    if not isinstance(value, list | tuple) or len(value) != 2:
        raise PydanticCustomError(
            "vector2", "must be an array of 2 numbers (got {got})", {"got": _got(value)}
        )
    return value


def _nonzero(value: tuple[float, float, float]) -> tuple[float, float, float]:
    if math.hypot(*value) < ZERO_LENGTH:
        raise PydanticCustomError(
            "zero_vector", "must be a non-zero vector (got {got})", {"got": _got(value)}
        )
    return value


def _json_int(value: Any) -> Any:
    """Before-validator for integer literals: Literal[1] alone would also take true and 1.0."""
    if type(value) is not int:
        raise PydanticCustomError("int_type", "must be an integer")
    return value


Finite = Annotated[float, Strict(), AllowInfNan(False)]
"""A finite number; JSON integers are accepted, booleans and strings are not."""
Positive = Annotated[Finite, Field(gt=0)]
Vec3 = Annotated[tuple[Finite, Finite, Finite], BeforeValidator(_three)]
PositiveVec3 = Annotated[tuple[Positive, Positive, Positive], BeforeValidator(_three)]
Direction = Annotated[Vec3, AfterValidator(_nonzero)]
"""A non-zero 3-vector (axes, normals); the mesher normalizes it."""
StrictInt = Annotated[int, Strict()]
Name = Annotated[str, Strict(), Field(min_length=1, max_length=128, pattern=r"^[^\x00-\x1f\x7f]+$")]


# --- models --------------------------------------------------------------------------------------


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _type_required(schema: dict[str, Any]) -> None:
    """The tag has a default for Python callers, but a JSON document must always carry it."""
    schema["required"] = ["type", *(r for r in schema.get("required", []) if r != "type")]


class _Node(_Model):
    """Fields every node has: its ``type`` tag and an optional ``name`` for boundary tags."""

    model_config = ConfigDict(json_schema_extra=_type_required)

    type: str
    name: Name | None = Field(default=None, description="boundary tag name")


# Primitives.


class Sphere(_Node):
    """Ball of the given radius."""

    type: Literal["sphere"] = "sphere"
    center: Vec3
    radius: Positive


class Box(_Node):
    """Axis-aligned box, u = max(|x_i - c_i| - s_i / 2)."""

    type: Literal["box"] = "box"
    center: Vec3
    size: PositiveVec3


class Cylinder(_Node):
    """Finite circular cylinder centred at ``center``."""

    type: Literal["cylinder"] = "cylinder"
    center: Vec3
    axis: Direction
    radius: Positive
    height: Positive


class Cone(_Node):
    """Solid finite cone: base disc at ``base``, apex at base + height * axis / |axis|."""

    type: Literal["cone"] = "cone"
    base: Vec3
    axis: Direction
    radius: Positive
    height: Positive


class Torus(_Node):
    """Solid torus around ``axis`` through ``center``; ``major`` > ``minor`` > 0."""

    type: Literal["torus"] = "torus"
    center: Vec3
    axis: Direction
    major: Positive
    minor: Positive

    @field_validator("minor")
    @classmethod
    def _minor_below_major(cls, minor: float, info: ValidationInfo) -> float:
        major = info.data.get("major")
        if major is not None and not minor < major:
            raise PydanticCustomError(
                "torus_radii",
                "must be < major (got minor={minor}, major={major})",
                {"minor": _got(minor), "major": _got(major)},
            )
        return minor


class Ellipsoid(_Node):
    """Solid axis-aligned ellipsoid."""

    type: Literal["ellipsoid"] = "ellipsoid"
    center: Vec3
    radii: PositiveVec3


class Halfspace(_Node):
    """{x : normal . (x - point) <= 0}; only meaningful where a Boolean bounds it."""

    type: Literal["halfspace"] = "halfspace"
    point: Vec3
    normal: Direction


# Booleans and transforms: the only nodes with sub-nodes (fields ``children`` and ``child``).


class Union(_Node):
    """u = min(u_i)."""

    type: Literal["union"] = "union"
    children: list[Node] = Field(min_length=1)


class Intersection(_Node):
    """u = max(u_i)."""

    type: Literal["intersection"] = "intersection"
    children: list[Node] = Field(min_length=1)


class Difference(_Node):
    """First child minus all others: u = max(u_1, -u_2, ..., -u_n)."""

    type: Literal["difference"] = "difference"
    children: list[Node] = Field(min_length=2)


class Translate(_Node):
    type: Literal["translate"] = "translate"
    offset: Vec3
    child: Node


class Rotate(_Node):
    """Rotation by ``angle`` degrees about ``axis`` through ``center``."""

    type: Literal["rotate"] = "rotate"
    axis: Direction
    angle: Finite
    center: Vec3 = (0.0, 0.0, 0.0)
    child: Node


class Scale(_Node):
    """Uniform scaling, u(x) = factor * u_child(x / factor)."""

    type: Literal["scale"] = "scale"
    factor: Positive
    child: Node


class Twist(_Node):
    """The child evaluated at x rotated by -rate * t about the axis (t the coordinate along it)."""

    type: Literal["twist"] = "twist"
    axis: Literal["x", "y", "z"]
    rate: Finite = Field(description="degrees per unit length along the axis")
    child: Node


# Data nodes (the reconstruction of ALGORITHM.md sections 8 and 9).

MAX_DATA_ITEMS = 500_000
"""Most points, normals, vertices or faces of one data array in a job document (files: more)."""
MAX_LOOP_POINTS = 200_000
"""Most points of one contour loop."""

Point2 = Annotated[tuple[Finite, Finite], BeforeValidator(_two)]
Face = Annotated[tuple[StrictInt, StrictInt, StrictInt], BeforeValidator(_three)]
Loop = Annotated[list[Point2], Field(min_length=3, max_length=MAX_LOOP_POINTS)]


class ContourSection(_Model):
    """One planar section: its position along the axis and its loops."""

    z: Finite = Field(description="position of the section plane along the stack axis")
    loops: list[Loop] = Field(
        min_length=1,
        max_length=10_000,
        description="closed polygons [[x, y], ...]: counter-clockwise outer, clockwise holes",
    )


class Contours(_Node):
    """A body from planar cross-sections (the paper's contour reconstruction)."""

    type: Literal["contours"] = "contours"
    sections: list[ContourSection] = Field(min_length=2, max_length=10_000)
    epsilon: Positive | None = Field(
        default=None, description="smoothing length (default 0.05 x section diameter)"
    )
    axis: Literal["x", "y", "z"] = "z"
    field: Literal["vertical", "centroids"] = Field(
        default="vertical",
        description="interpolation direction between sections (it decides the topology)",
    )


class Points(_Node):
    """A body from an oriented point cloud."""

    type: Literal["points"] = "points"
    points: list[Vec3] = Field(min_length=4, max_length=MAX_DATA_ITEMS)
    normals: list[Direction] = Field(
        min_length=4, max_length=MAX_DATA_ITEMS, description="outward normals, one per point"
    )
    epsilon: Positive | None = Field(
        default=None, description="smoothing length (default 2 x median 8th-neighbour distance)"
    )


class Soup(_Node):
    """A body from a triangle soup (holes, duplicates, flips, strays repaired)."""

    type: Literal["soup"] = "soup"
    vertices: list[Vec3] = Field(min_length=3, max_length=MAX_DATA_ITEMS)
    faces: list[Face] = Field(min_length=1, max_length=MAX_DATA_ITEMS)
    epsilon: Positive | None = Field(
        default=None, description="smoothing length (default 0.01 x diameter of the data)"
    )


class File(_Node):
    """A data node whose data come from a file: an upload id (service) or a path (CLI, library)."""

    model_config = ConfigDict(
        validate_by_name=True, validate_by_alias=True, serialize_by_alias=True
    )

    type: Literal["file"] = "file"
    upload: Annotated[str, Strict(), Field(pattern=r"^up_[0-9a-f]{24}$")] | None = None
    path: Annotated[str, Strict(), Field(min_length=1, max_length=4096)] | None = None
    as_: Literal["soup", "points", "contours"] | None = Field(
        default=None, alias="as", description="how to read the file (default: from its type)"
    )
    epsilon: Positive | None = None

    @model_validator(mode="after")
    def _one_source(self) -> File:
        if (self.upload is None) == (self.path is None):
            raise PydanticCustomError("file_source", "give exactly one of `upload` and `path`")
        return self


_PRIMITIVES = (Sphere, Box, Cylinder, Cone, Torus, Ellipsoid, Halfspace)
_OPERATORS = (Union, Intersection, Difference, Translate, Rotate, Scale, Twist)
_DATA_NODES: tuple[type[_Node], ...] = (Contours, Points, Soup, File)
_NODE_CLASSES = _PRIMITIVES + _OPERATORS + _DATA_NODES

NODE_TYPES: dict[str, type[_Node]] = {c.model_fields["type"].default: c for c in _NODE_CLASSES}
"""Node classes by their ``type`` tag: the single registry of node types."""

Node = Annotated[functools.reduce(operator.or_, _NODE_CLASSES), Field(discriminator="type")]
"""Any node of the domain tree, discriminated on ``type``."""

for _cls in _OPERATORS:
    _cls.model_rebuild()
del _cls


# The rest of the job.


class SizeField(_Model):
    """Target ``h`` inside ``region``, growing at rate ``grading`` with distance outside it."""

    region: Node
    h: Positive
    grading: Positive = 0.3


class Sizing(_Model):
    """Target edge length: the minimum of the global ``h`` and all ``fields``."""

    h: Positive
    fields: list[SizeField] = []


class Bounds(_Model):
    """A box that contains the domain; ``min`` < ``max`` in every component."""

    min: Vec3
    max: Vec3

    @field_validator("max")
    @classmethod
    def _max_above_min(cls, hi: tuple[float, ...], info: ValidationInfo) -> tuple[float, ...]:
        lo = info.data.get("min")
        if lo is not None and not all(a < b for a, b in zip(lo, hi, strict=True)):
            raise PydanticCustomError(
                "bounds_order",
                "must be > min in every component (got min={lo}, max={hi})",
                {"lo": _got(lo), "hi": _got(hi)},
            )
        return hi


class Options(_Model):
    """Run options; all optional."""

    seed: StrictInt = Field(default=0, ge=0, description="random seed")
    max_iterations: StrictInt | None = Field(
        default=None, ge=1, le=10000, description="bound on self-organization steps"
    )
    optimize: Annotated[bool, Strict()] = True
    boundary: Literal["slip", "fixed"] = "slip"
    bounds: Bounds | None = None


OutputFormat = Literal[OUTPUT_FORMATS]


class MeshJob(_Model):
    """A mesh job description, version 1 (shared/SPEC-FORMAT.md)."""

    version: Annotated[Literal[1], BeforeValidator(_json_int)]
    domain: Node
    sizing: Sizing
    options: Options = Field(default_factory=Options)
    outputs: list[OutputFormat] = ["vtu"]

    @field_validator("outputs")
    @classmethod
    def _distinct_outputs(cls, outputs: list[str]) -> list[str]:
        seen: set[str] = set()
        for fmt in outputs:
            if fmt in seen:
                raise PydanticCustomError(
                    "duplicate_output", "lists {fmt} twice", {"fmt": json.dumps(fmt)}
                )
            seen.add(fmt)
        return outputs


# --- tree helpers --------------------------------------------------------------------------------


def node_children(node: _Node) -> list[_Node]:
    """The direct sub-nodes of ``node`` (empty for primitives and data nodes)."""
    children = getattr(node, "children", None)
    if children is not None:
        return list(children)
    child = getattr(node, "child", None)
    return [child] if child is not None else []


def iter_nodes(node: _Node) -> Iterator[_Node]:
    """All nodes of the tree under ``node`` in pre-order, without recursion."""
    return (n for _, n in iter_node_paths(node))


def iter_node_paths(node: _Node, path: str = "domain") -> Iterator[tuple[str, _Node]]:
    """``(JSON path, node)`` of every node under ``node`` (at ``path``), in pre-order."""
    stack = [(path, node)]
    while stack:
        where, current = stack.pop()
        yield where, current
        if getattr(current, "children", None) is not None:
            kids = [(f"{where}.children[{i}]", c) for i, c in enumerate(current.children)]
        elif getattr(current, "child", None) is not None:
            kids = [(f"{where}.child", current.child)]
        else:
            kids = []
        stack.extend(reversed(kids))


def _raw_children(raw: dict[str, Any], path: str) -> list[tuple[Any, str]]:
    """Sub-nodes of a raw (unvalidated) node dict with their JSON paths."""
    found = []
    children = raw.get("children")
    if isinstance(children, list):
        found += [(c, f"{path}.children[{i}]") for i, c in enumerate(children)]
    if "child" in raw:
        found.append((raw["child"], f"{path}.child"))
    return found


_DATA_ARRAYS = {"points": ("points", "normals"), "soup": ("vertices", "faces")}


def _check_data_lengths(node: dict[str, Any], path: str) -> None:
    """Refuse over-long data arrays by their length, before their items are validated (a
    600,000-vertex soup is refused in milliseconds instead of after item-by-item checks)."""
    node_type = node.get("type")
    for key in _DATA_ARRAYS.get(node_type, ()) if isinstance(node_type, str) else ():
        value = node.get(key)
        if isinstance(value, list) and len(value) > MAX_DATA_ITEMS:
            message = f"must have at most {MAX_DATA_ITEMS} items (got {len(value)})"
            raise SpecError(f"{path}.{key}: {message}", errors=[(f"{path}.{key}", message)])


def _check_limits(raw: Any) -> None:
    """Reject trees deeper than MAX_DEPTH or larger than MAX_NODES, iteratively, on raw data."""
    if not isinstance(raw, dict):
        return
    roots = [(raw.get("domain"), "domain")]
    sizing = raw.get("sizing")
    fields = sizing.get("fields") if isinstance(sizing, dict) else None
    if isinstance(fields, list):
        roots += [
            (f.get("region"), f"sizing.fields[{i}].region")
            for i, f in enumerate(fields)
            if isinstance(f, dict)
        ]
    count = 0
    for root, root_path in roots:
        stack = [(root, root_path, 1)]
        while stack:
            node, path, depth = stack.pop()
            if not isinstance(node, dict):
                continue
            if depth > MAX_DEPTH:
                message = f"node tree deeper than {MAX_DEPTH} levels"
                raise SpecError(f"{path}: {message}", errors=[(path, message)], code="too_deep")
            count += 1
            _check_data_lengths(node, path)
            if count > MAX_NODES:
                message = f"more than {MAX_NODES} nodes (domain and sizing regions together)"
                raise SpecError(
                    f"{root_path}: {message}", errors=[(root_path, message)], code="too_many_nodes"
                )
            stack.extend((c, p, depth + 1) for c, p in reversed(_raw_children(node, path)))


# --- errors --------------------------------------------------------------------------------------


def _models_of(annotation: Any) -> tuple[type[BaseModel], ...]:
    """The model classes a value of ``annotation`` may be (through Annotated and ``| None``)."""
    if isinstance(annotation, type):
        return (annotation,) if issubclass(annotation, BaseModel) else ()
    origin = typing.get_origin(annotation)
    if origin is Annotated:
        return _models_of(typing.get_args(annotation)[0])
    if origin is typing.Union or origin is types.UnionType:
        return tuple(m for arg in typing.get_args(annotation) for m in _models_of(arg))
    return ()


def _item_of(annotation: Any) -> Any:
    """The item annotation of ``list[X]`` (through Annotated and ``| None``), else None."""
    origin = typing.get_origin(annotation)
    if origin is Annotated:
        return _item_of(typing.get_args(annotation)[0])
    if origin is list:
        return typing.get_args(annotation)[0]
    if origin is typing.Union or origin is types.UnionType:
        items = [_item_of(a) for a in typing.get_args(annotation)]
        items = [i for i in items if i is not None]
        return items[0] if len(items) == 1 else None
    return None


def _locate(loc: tuple[int | str, ...]) -> tuple[str, type[BaseModel] | None]:
    """JSON path of a pydantic error location, and the model that holds its last key.

    Pydantic puts the tag of a discriminated union into the location
    (``("domain", "sphere", "radius")``); it is dropped here (``domain.radius``).
    """
    path = ""
    here: Any = MeshJob  # annotation of the value at the current position
    owner: type[BaseModel] | None = None
    for item in loc:
        models = _models_of(here)
        if len(models) > 1:  # a node position: this item is the union tag
            here = NODE_TYPES.get(str(item))
            continue
        if isinstance(item, int):
            path += f"[{item}]"
            here, owner = _item_of(here), None
        else:
            path += f".{item}" if path else item
            owner = models[0] if models else None
            field = owner.model_fields.get(item) if owner else None
            here = field.annotation if field else None
    return path or "$", owner


# Messages of pydantic error types that need no context but the offending value.
_PLAIN_MESSAGES = {
    "finite_number": "must be a finite number",
    "float_type": "must be a number",
    "int_type": "must be an integer",
    "bool_type": "must be true or false",
    "string_type": "must be a string",
    "list_type": "must be an array",
    "tuple_type": "must be an array",
    "model_type": "must be an object",
    "model_attributes_type": "must be an object",
    "dict_type": "must be an object",
}
_COMPARISONS = {
    "greater_than": ">",
    "greater_than_equal": ">=",
    "less_than": "<",
    "less_than_equal": "<=",
}


def _message(err: Any, owner: type[BaseModel] | None) -> tuple[str, str]:
    """``(suffix to the path, message)`` for one pydantic error dict."""
    kind, ctx, value = err["type"], err.get("ctx") or {}, err.get("input")
    got = f" (got {_got(value)})"
    node_types = ", ".join(NODE_TYPES)
    if kind in _PLAIN_MESSAGES:
        return "", _PLAIN_MESSAGES[kind] + got
    if kind in _COMPARISONS:
        limit = _got(next(iter(ctx.values())))
        return "", f"must be {_COMPARISONS[kind]} {limit}{got}"
    if kind == "missing":
        return "", "is required"
    if kind == "extra_forbidden":
        allowed = ", ".join(f.alias or k for k, f in owner.model_fields.items()) if owner else ""
        return "", "unknown field" + (f" (allowed: {allowed})" if allowed else "")
    if kind == "literal_error":
        expected = ctx.get("expected", "")
        many = " or " in expected
        return "", f"must be {'one of ' if many else ''}{expected}{got}"
    if kind in ("too_short", "too_long"):
        n = ctx["min_length"] if kind == "too_short" else ctx["max_length"]
        bound = "at least" if kind == "too_short" else "at most"
        items = "item" if n == 1 else "items"
        return "", f"must have {bound} {n} {items} (got {ctx['actual_length']})"
    if kind == "string_too_short":
        return "", "must not be empty"
    if kind == "string_too_long":
        return "", f"must be at most {ctx['max_length']} characters"
    if kind == "string_pattern_mismatch":
        return "", "must not contain control characters"
    if kind == "union_tag_invalid":
        tag = value.get("type") if isinstance(value, dict) else ctx.get("tag")
        return ".type", f"unknown node type {_got(tag)} (expected one of: {node_types})"
    if kind == "union_tag_not_found":
        return ".type", f"is required (one of: {node_types})"
    text = err["msg"]
    return "", text[:1].lower() + text[1:]


def _spec_error(exc: ValidationError) -> SpecError:
    errors = []
    for err in exc.errors(include_url=False):
        path, owner = _locate(tuple(err["loc"]))
        suffix, message = _message(err, owner)
        errors.append((path + suffix, message))
    first_path, first_message = errors[0]
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return SpecError(f"{first_path}: {first_message}{more}", errors=errors)


# --- entry points --------------------------------------------------------------------------------


def _long_arrays(raw: bytes, limit: int) -> list[tuple[int, int, int]]:
    """``(start, end, items)`` of the outermost arrays of the JSON text ``raw`` with more than
    ``limit`` items (``raw[start:end]`` from ``[`` to its ``]``), found on the bytes with
    numpy in tens of milliseconds for megabytes; ``[]`` for text that is not balanced.

    Brackets and commas inside strings are skipped (a quote after an odd run of backslashes is
    escaped). A comma belongs to the latest opening bracket before it at its nesting depth.
    """
    import numpy as np  # only for bodies of megabytes: this module does not need it otherwise

    a = np.frombuffer(raw, dtype=np.uint8)
    structural = np.zeros(256, dtype=bool)
    structural[list(b"[]{},")] = True
    pos = np.flatnonzero(structural[a])
    quotes = np.flatnonzero(a == 0x22)
    if len(quotes) and (a == 0x5C).any():
        # the backslashes right before each quote: an odd run escapes it
        idx = np.arange(len(a))
        last_other = np.maximum.accumulate(np.where(a != 0x5C, idx, -1))
        before = quotes - 1
        run = np.where(before >= 0, before - last_other[np.maximum(before, 0)], 0)
        quotes = quotes[run % 2 == 0]
    if len(quotes):
        pos = pos[np.searchsorted(quotes, pos) % 2 == 0]  # outside strings
    c = a[pos]
    opening = (c == 0x5B) | (c == 0x7B)
    closing = (c == 0x5D) | (c == 0x7D)
    depth = np.cumsum(opening.astype(np.int64) - closing)  # depth after each character
    if len(depth) == 0 or depth.min() < 0 or depth[-1] != 0:
        return []
    comma = c == 0x2C
    per_depth = np.bincount(depth[comma], minlength=1)
    found = []
    for d in np.flatnonzero(per_depth >= limit):
        starts = pos[opening & (depth == d)]
        owner = np.searchsorted(starts, pos[comma & (depth == d)]) - 1
        counts = np.bincount(owner, minlength=len(starts))
        ends = pos[closing & (depth == d - 1)]
        for k in np.flatnonzero(counts >= limit):
            if a[starts[k]] == 0x5B:
                end = int(ends[np.searchsorted(ends, starts[k])]) + 1
                found.append((int(starts[k]), end, int(counts[k]) + 1))
    found.sort()
    outer: list[tuple[int, int, int]] = []
    for span in found:
        if not outer or span[0] >= outer[-1][1]:
            outer.append(span)
    return outer


def _refuse_long_arrays(raw: bytes) -> None:
    """Raise SpecError at the JSON path of every array of ``raw`` with more than
    MAX_DATA_ITEMS items (no array of a job may have as many) without parsing those arrays: each
    is replaced by a marker string, the rest is parsed and searched for the markers. A
    600,000-vertex soup (4.6 MiB) is refused in about 50 ms instead of 0.5-1 s of parsing."""
    spans = _long_arrays(raw, MAX_DATA_ITEMS)
    if not spans:
        return
    tag = f"\x00meshgen-long-array-{uuid.uuid4().hex}-"
    pieces, at = [], 0
    for i, (start, end, _) in enumerate(spans):
        pieces += [raw[at:start], json.dumps(f"{tag}{i}").encode()]
        at = end
    pieces.append(raw[at:])
    rest = _parse_json(b"".join(pieces))
    errors: list[tuple[str, str]] = []
    stack: list[tuple[Any, str]] = [(rest, "")]
    while stack:
        value, path = stack.pop()
        if isinstance(value, dict):
            stack += [(v, f"{path}.{k}" if path else str(k)) for k, v in value.items()]
        elif isinstance(value, list):
            stack += [(v, f"{path}[{i}]") for i, v in enumerate(value)]
        elif isinstance(value, str) and value.startswith(tag):
            items = spans[int(value.removeprefix(tag))][2]
            errors.append((path or "$", f"must have at most {MAX_DATA_ITEMS} items (got {items})"))
    if errors:
        errors.sort()
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise SpecError(f"{errors[0][0]}: {errors[0][1]}{more}", errors=errors)


def _load_json(text: str | bytes | bytearray) -> Any:
    if isinstance(text, str):
        text = text.removeprefix("\ufeff")
        if len(text) > 2 * MAX_DATA_ITEMS:
            text = text.encode("utf-8", "surrogatepass")
    else:
        text = bytes(text).removeprefix(b"\xef\xbb\xbf")
    # a data array that long needs 2 bytes, a comma and a bracket an item (its items are
    # arrays): other documents skip the scan (S6's 10^5 children have 600,000 commas but 10^5
    # brackets; its RSS growth went from 34-44 to 68 MiB with the scan's arrays)
    if isinstance(text, bytes) and len(text) > 2 * MAX_DATA_ITEMS:
        if text.count(b",") >= MAX_DATA_ITEMS and text.count(b"[") > MAX_DATA_ITEMS:
            _refuse_long_arrays(text)
    return _parse_json(text)


def _parse_json(text: str | bytes) -> Any:
    # without the cyclic GC, which the millions of containers of a large body trigger many
    # times over (a 4.6 MiB body: 0.9 s with it, 0.4 s without)
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        return pydantic_core.from_json(text, allow_inf_nan=True)
    except ValueError as exc:
        detail, code = str(exc), "invalid_json"
        if detail.startswith("recursion limit exceeded"):
            where = detail.removeprefix("recursion limit exceeded").strip()
            detail = f"JSON nested too deeply {where} (node trees may be {MAX_DEPTH} levels deep)"
            code = "too_deep"
        else:
            detail = f"invalid JSON: {detail}"
        raise SpecError(detail, errors=[("$", detail)], code=code) from exc
    finally:
        if was_enabled:
            gc.enable()


def parse_job(data: MeshJob | dict[str, Any] | str | bytes | Path) -> MeshJob:
    """Validate a job description and return it as a :class:`MeshJob`.

    Parameters
    ----------
    data : dict, JSON text (str or bytes), or a Path to a JSON file
        A ``str`` is JSON text, never a file name: pass a ``Path`` to read a file. A
        :class:`MeshJob` is returned unchanged.

    Raises
    ------
    SpecError
        For malformed JSON (the message names line and column) and for every invalid value
        (``errors`` lists ``(json_path, message)``; the message names the first).
    OSError
        When a ``Path`` cannot be read.
    """
    if isinstance(data, MeshJob):
        return data
    if isinstance(data, Path):
        data = data.read_bytes()
    if isinstance(data, str | bytes | bytearray):
        data = _load_json(data)
    elif not isinstance(data, dict):
        raise TypeError(f"parse_job() takes a dict, JSON text or a Path, not {type(data).__name__}")
    _check_limits(data)
    try:
        return MeshJob.model_validate(data)
    except ValidationError as exc:
        raise _spec_error(exc) from exc


def job_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a job description."""
    schema = MeshJob.model_json_schema()
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", **schema}
