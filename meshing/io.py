"""Mesh export: the one meshio adapter of the core (meshio is imported here only, lazily).

Canonical tags (ECOSYSTEM.md section 5): every tet carries a ``subdomain`` id and every boundary
triangle a ``boundary_id`` (>= 1, the tag of the primitive surface it lies on); the names of
both live in the tag table ``{name: {"id": int, "dim": 2 | 3}}`` (:func:`tag_table`). Each
format gets its native convention:

========  =====================================================================================
vtu       tetra + triangle blocks, cell arrays ``subdomain`` and ``boundary_id`` (0 where not
          applicable: triangles have no subdomain, tets no boundary id), field data
          ``{name: [id, dim]}``
msh       Gmsh MSH 4.1 ASCII: one surface entity and physical group per boundary tag, one volume
          entity and physical group per subdomain, ``$PhysicalNames`` from the tag table
msh22     Gmsh MSH 2.2 ASCII, same groups, physical and elementary tag on every element (for
          readers that predate 4.x)
mesh      Medit: ``medit:ref`` on the tetra (subdomain) and triangle (boundary id) blocks
xdmf      the dolfinx pair: ``<stem>.xdmf`` (tetra, cell tags ``subdomain``) and
          ``<stem>_facets.xdmf`` (triangles, ``boundary_id``), heavy data in ``.h5`` files
inp       Abaqus: C3D4 tets, R3D3 boundary triangles, one ``*ELSET`` per tag name
ply, stl  the boundary surface only, no tags (meshio's PLY writer drops cell data); STL ASCII
          with full-precision coordinates
========  =====================================================================================

:data:`FORMATS` is the single source of the supported choices.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol
from xml.sax.saxutils import quoteattr

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    import meshio

__all__ = [
    "FORMATS",
    "Format",
    "format_for_path",
    "tag_table",
    "to_meshio",
    "write_mesh",
    "write_tags_json",
]

logger = logging.getLogger(__name__)


class ResultLike(Protocol):
    """What the writers read from a mesh result (see ``MeshResult`` in DEVELOPERS.md)."""

    points: npt.ArrayLike
    tets: npt.ArrayLike
    tet_subdomain: npt.ArrayLike
    faces: npt.ArrayLike
    face_tags: npt.ArrayLike
    tag_names: Mapping[int, str]


@dataclass(frozen=True)
class _Mesh:
    """Sanitized arrays of a result plus the resolved names."""

    points: np.ndarray  # (n, 3) float64
    tets: np.ndarray  # (m, 4) int64
    sub: np.ndarray  # (m,) int32
    faces: np.ndarray  # (k, 3) int64
    tags: np.ndarray  # (k,) int32
    face_names: dict[int, str]  # every boundary tag present -> name
    sub_names: dict[int, str]  # every subdomain present -> name


def _array(result: Any, name: str, dtype: Any, shape: tuple[int | None, ...]) -> np.ndarray:
    try:
        arr = np.ascontiguousarray(getattr(result, name), dtype=dtype)
    except AttributeError:
        raise ValueError(f"mesh result has no `{name}`") from None
    if arr.ndim != len(shape) or any(
        s is not None and s != d for s, d in zip(shape, arr.shape, strict=False)
    ):
        raise ValueError(f"`{name}` must have shape {shape}, got {arr.shape}")
    return arr


def _sanitize(result: ResultLike) -> _Mesh:
    points = _array(result, "points", np.float64, (None, 3))
    tets = _array(result, "tets", np.int64, (None, 4))
    sub = _array(result, "tet_subdomain", np.int32, (len(tets),))
    faces = _array(result, "faces", np.int64, (None, 3))
    tags = _array(result, "face_tags", np.int32, (len(faces),))
    n = len(points)
    for name, cells in (("tets", tets), ("faces", faces)):
        if cells.size and (cells.min() < 0 or cells.max() >= n):
            raise ValueError(f"`{name}` refers to points outside 0..{n - 1}")
    if tags.size and tags.min() < 1:
        raise ValueError(f"`face_tags` must be >= 1, got {tags.min()}")
    if sub.size and sub.min() < 0:
        raise ValueError(f"`tet_subdomain` must be >= 0, got {sub.min()}")
    given = {int(k): str(v) for k, v in dict(getattr(result, "tag_names", {}) or {}).items()}
    face_names = {int(t): given.get(int(t), f"boundary_{int(t)}") for t in np.unique(tags)}
    sub_given = dict(getattr(result, "subdomain_names", None) or {})
    sub_names = {int(s): str(sub_given.get(int(s), f"subdomain_{int(s)}")) for s in np.unique(sub)}
    return _Mesh(points, tets, sub, faces, tags, face_names, sub_names)


def _table(m: _Mesh) -> dict[str, dict[str, int]]:
    """Name -> {id, dim}; a name used twice gets its id appended (logged)."""
    table: dict[str, dict[str, int]] = {}
    for dim, names in ((2, m.face_names), (3, m.sub_names)):
        for tag, name in sorted(names.items()):
            key = name
            if key in table:
                key = f"{name}_{tag}" if dim == 2 else f"{name}_volume_{tag}"
                logger.warning("tag name %r is used twice; writing %r for id %d", name, key, tag)
            table[key] = {"id": int(tag), "dim": dim}
    return table


def tag_table(result: ResultLike) -> dict[str, dict[str, int]]:
    """The name map of a result: ``{name: {"id": tag, "dim": 2 | 3}}``.

    Boundary tags present in ``face_tags`` come with ``dim`` 2 and their ``tag_names`` entry
    (``boundary_<id>`` if it has none), subdomains with ``dim`` 3 and the name
    ``subdomain_<id>`` (or the result's ``subdomain_names`` entry, if it has that attribute).
    """
    return _table(_sanitize(result))


def _meshio() -> Any:
    import meshio

    return meshio


def to_meshio(result: ResultLike) -> meshio.Mesh:
    """The canonical meshio mesh: tetra + triangle blocks, ``subdomain`` and ``boundary_id``.

    ``subdomain`` is 0 on the triangle block and ``boundary_id`` 0 on the tetra block (meshio
    needs every cell array on every block); ``field_data`` is ``{name: [id, dim]}``.
    """
    m = _sanitize(result)
    meshio = _meshio()
    k, nt = len(m.faces), len(m.tets)
    return meshio.Mesh(
        m.points,
        [("tetra", m.tets), ("triangle", m.faces)],
        cell_data={
            "subdomain": [m.sub, np.zeros(k, dtype=np.int32)],
            "boundary_id": [np.zeros(nt, dtype=np.int32), m.tags],
        },
        field_data={n: np.array([v["id"], v["dim"]]) for n, v in _table(m).items()},
    )


# ---------------------------------------------------------------------------------------------
# writers: (path, sanitized mesh) -> files written


def _write_vtu(path: Path, m: _Mesh, result: ResultLike) -> list[Path]:
    """meshio 5.3.5 reads VTU ``FieldData`` but does not write it, so the names are put in
    afterwards: one ``Int32`` array ``[id, dim]`` per name, ahead of the ``Piece``."""
    _meshio().vtu.write(str(path), to_meshio(result))
    arrays = "".join(
        f'<DataArray type="Int32" Name={quoteattr(name)} NumberOfTuples="2"'
        f' format="ascii">{v["id"]} {v["dim"]}</DataArray>\n'
        for name, v in _table(m).items()
    )
    if arrays:
        text = path.read_bytes()
        anchor = b"<UnstructuredGrid>"
        if text.count(anchor) != 1:
            raise RuntimeError(f"unexpected VTU layout from meshio in {path}")
        block = f"{anchor.decode()}\n<FieldData>\n{arrays}</FieldData>".encode()
        path.write_bytes(text.replace(anchor, block, 1))
    return [path]


def _gmsh_groups(m: _Mesh) -> tuple[list[tuple[str, np.ndarray]], list[int], list[int]]:
    """Blocks (one per subdomain, then one per boundary tag), their physical tags and dims.

    Physical tags are per dimension in Gmsh; subdomain ids are shifted by one when 0 occurs
    (Gmsh tags must be positive) and the names keep the original ids.
    """
    shift = 1 if (m.sub.size and m.sub.min() == 0) else 0
    blocks, phys, dims = [], [], []
    for s in sorted(m.sub_names):
        blocks.append(("tetra", m.tets[m.sub == s]))
        phys.append(s + shift)
        dims.append(3)
    for t in sorted(m.face_names):
        blocks.append(("triangle", m.faces[m.tags == t]))
        phys.append(t)
        dims.append(2)
    return blocks, phys, dims


def _gmsh_field_data(m: _Mesh) -> dict[str, np.ndarray]:
    shift = 1 if (m.sub.size and m.sub.min() == 0) else 0
    # a double quote would end the name early in $PhysicalNames
    return {
        n.replace('"', "'"): np.array([v["id"] + (shift if v["dim"] == 3 else 0), v["dim"]])
        for n, v in _table(m).items()
    }


def _node_entities(
    m: _Mesh, blocks: list[tuple[str, np.ndarray]], phys: list[int], dims: list[int]
) -> np.ndarray:
    """``gmsh:dim_tags (n, 2)``: the entity every node is listed under.

    meshio's MSH 4.1 writer builds ``$Entities`` from the entities nodes are listed under, so
    every entity needs at least one node: boundary nodes go to a surface of theirs, interior
    nodes to their volume, then an entity left without nodes takes one of its own nodes from an
    entity that has several.
    """
    n = len(m.points)
    first_volume = next((p for p, d in zip(phys, dims, strict=True) if d == 3), 1)
    dim_tags = np.zeros((n, 2), dtype=np.int64)
    dim_tags[:, 0] = 3
    dim_tags[:, 1] = first_volume
    order = sorted(range(len(blocks)), key=lambda i: -dims[i])  # volumes first, surfaces after
    for i in order:
        cells = blocks[i][1].reshape(-1)
        dim_tags[cells, 0] = dims[i]
        dim_tags[cells, 1] = phys[i]
    key = dim_tags[:, 0] * (max(phys, default=0) + 1) + dim_tags[:, 1]
    counts = dict(zip(*np.unique(key, return_counts=True), strict=True))
    for i in order:
        own = dims[i] * (max(phys) + 1) + phys[i]
        if counts.get(own, 0) > 0 or len(blocks[i][1]) == 0:
            continue
        nodes = np.unique(blocks[i][1])
        donors = [v for v in nodes if counts.get(key[v], 0) > 1]
        if not donors:
            raise ValueError(
                f"cannot write msh: entity (dim {dims[i]}, tag {phys[i]}) has no node of its own"
            )
        v = donors[0]
        counts[key[v]] -= 1
        dim_tags[v] = (dims[i], phys[i])
        key[v] = own
        counts[own] = 1
    return dim_tags


def _gmsh_mesh(m: _Mesh) -> meshio.Mesh:
    meshio = _meshio()
    blocks, phys, dims = _gmsh_groups(m)
    keep = [i for i, b in enumerate(blocks) if len(b[1])]
    blocks = [blocks[i] for i in keep]
    phys = [phys[i] for i in keep]
    dims = [dims[i] for i in keep]
    return meshio.Mesh(
        m.points,
        blocks,
        cell_data={
            "gmsh:physical": [
                np.full(len(b[1]), p, dtype=np.int32) for b, p in zip(blocks, phys, strict=True)
            ],
            "gmsh:geometrical": [
                np.full(len(b[1]), p, dtype=np.int32) for b, p in zip(blocks, phys, strict=True)
            ],
        },
        point_data={"gmsh:dim_tags": _node_entities(m, blocks, phys, dims)},
        field_data=_gmsh_field_data(m),
    )


def _write_msh(path: Path, m: _Mesh, result: ResultLike) -> list[Path]:
    _meshio().gmsh.write(str(path), _gmsh_mesh(m), fmt_version="4.1", binary=False)
    return [path]


def _write_msh22(path: Path, m: _Mesh, result: ResultLike) -> list[Path]:
    mesh = _gmsh_mesh(m)
    mesh.point_data.clear()
    _meshio().gmsh.write(str(path), mesh, fmt_version="2.2", binary=False)
    return [path]


def _write_medit(path: Path, m: _Mesh, result: ResultLike) -> list[Path]:
    meshio = _meshio()
    mesh = meshio.Mesh(
        m.points,
        [("tetra", m.tets), ("triangle", m.faces)],
        cell_data={"medit:ref": [m.sub, m.tags]},
    )
    meshio.medit.write(str(path), mesh)
    return [path]


def _write_xdmf(path: Path, m: _Mesh, result: ResultLike) -> list[Path]:
    meshio = _meshio()
    facets = path.with_name(path.stem + "_facets" + path.suffix)
    cells = meshio.Mesh(m.points, [("tetra", m.tets)], cell_data={"subdomain": [m.sub]})
    tris = meshio.Mesh(m.points, [("triangle", m.faces)], cell_data={"boundary_id": [m.tags]})
    meshio.xdmf.write(str(path), cells)
    meshio.xdmf.write(str(facets), tris)
    return [path, path.with_suffix(".h5"), facets, facets.with_suffix(".h5")]


def _abaqus_name(name: str) -> str:
    """Abaqus set names: letters, digits and underscores, starting with a letter."""
    out = "".join(c if c.isalnum() or c == "_" else "_" for c in name)
    return out if out[:1].isalpha() else f"S_{out}"


def _write_inp(path: Path, m: _Mesh, result: ResultLike) -> list[Path]:
    meshio = _meshio()
    sets: dict[str, list[np.ndarray]] = {}
    for name, v in _table(m).items():
        tet_ids = np.flatnonzero(m.sub == v["id"]) if v["dim"] == 3 else np.zeros(0, np.int64)
        tri_ids = np.flatnonzero(m.tags == v["id"]) if v["dim"] == 2 else np.zeros(0, np.int64)
        sets[_abaqus_name(name)] = [tet_ids, tri_ids]
    mesh = meshio.Mesh(m.points, [("tetra", m.tets), ("triangle", m.faces)], cell_sets=sets)
    meshio.abaqus.write(str(path), mesh)
    return [path]


def _boundary_mesh(m: _Mesh) -> meshio.Mesh:
    """The boundary surface alone, on the points it uses (renumbered in their order)."""
    used = np.unique(m.faces)
    new = np.full(len(m.points), -1, dtype=np.int64)
    new[used] = np.arange(len(used))
    return _meshio().Mesh(m.points[used], [("triangle", new[m.faces])])


def _write_ply(path: Path, m: _Mesh, result: ResultLike) -> list[Path]:
    mesh = _boundary_mesh(m)
    mesh.cells[0].data = mesh.cells[0].data.astype(np.int32)  # PLY indices are 32-bit
    _meshio().ply.write(str(path), mesh, binary=True)
    return [path]


def _write_stl(path: Path, m: _Mesh, result: ResultLike) -> list[Path]:
    _meshio().stl.write(str(path), _boundary_mesh(m), binary=False)
    return [path]


@dataclass(frozen=True)
class Format:
    """One export format."""

    name: str
    suffix: str
    description: str
    writer: Callable[[Path, _Mesh, ResultLike], list[Path]]
    boundary_only: bool = False
    keeps_names: bool = False
    """The tag names are inside the file (else use :func:`write_tags_json`)."""


FORMATS: dict[str, Format] = {
    f.name: f
    for f in (
        Format("vtu", ".vtu", "VTK XML unstructured grid (ParaView)", _write_vtu, keeps_names=True),
        Format("msh", ".msh", "Gmsh MSH 4.1 with physical groups", _write_msh, keeps_names=True),
        Format(
            "msh22", ".msh", "Gmsh MSH 2.2 with physical groups", _write_msh22, keeps_names=True
        ),
        Format("mesh", ".mesh", "Medit with medit:ref labels", _write_medit),
        Format("xdmf", ".xdmf", "XDMF + HDF5 pair for dolfinx (mesh and facets)", _write_xdmf),
        Format(
            "inp", ".inp", "Abaqus input with one element set per tag", _write_inp, keeps_names=True
        ),
        Format(
            "ply", ".ply", "boundary surface, binary PLY, no tags", _write_ply, boundary_only=True
        ),
        Format(
            "stl", ".stl", "boundary surface, ASCII STL, no tags", _write_stl, boundary_only=True
        ),
    )
}
"""Every supported export format by name; the first one listed owns a shared suffix."""


def _unknown(what: str) -> ValueError:
    return ValueError(f"unknown mesh format {what}; supported: {', '.join(FORMATS)}")


def format_for_path(path: str | Path) -> str:
    """The format name of a file name's suffix (``.msh`` -> ``msh``), or ``ValueError``."""
    suffix = Path(path).suffix.lower()
    for f in FORMATS.values():
        if f.suffix == suffix:
            return f.name
    raise _unknown(
        f"{suffix!r} (from {str(path)!r})" if suffix else f"(no suffix in {str(path)!r})"
    )


def _target(path: str | Path, fmt: str) -> Path:
    """``path`` itself if it ends in the format's suffix, else with the suffix put on."""
    p = Path(path)
    want = FORMATS[fmt].suffix
    if p.suffix.lower() == want:
        return p
    if p.suffix.lower() in {f.suffix for f in FORMATS.values()}:
        return p.with_suffix(want)
    return p.with_name(p.name + want)


def write_mesh(
    path: str | Path, result: ResultLike, fmt: str | None = None, *, tags_json: bool = False
) -> list[Path]:
    """Write ``result`` in one format and return the files written.

    path : file name, or a stem that gets the format's suffix
    fmt : a key of :data:`FORMATS`; taken from the suffix of ``path`` when None
    tags_json : also write the tag table next to the mesh (:func:`write_tags_json`)
    """
    if fmt is None:
        fmt = format_for_path(path)
    if fmt not in FORMATS:
        raise _unknown(repr(fmt))
    target = _target(path, fmt)
    m = _sanitize(result)
    files = FORMATS[fmt].writer(target, m, result)
    if tags_json:
        files.append(write_tags_json(target, result))
    logger.info("wrote %s: %s", fmt, ", ".join(str(f) for f in files))
    return files


def write_tags_json(path: str | Path, result: ResultLike) -> Path:
    """Write the tag table as ``<stem>.tags.json`` next to ``path`` and return its path.

    Content: ``{"tags": {name: {"id", "dim"}}, "arrays": {"cell": "subdomain", "facet":
    "boundary_id"}}``, so a reader of a format without names (Medit, XDMF, PLY) can map ids.
    """
    p = Path(path)
    out = p.with_name(p.stem + ".tags.json") if p.suffix else p.with_name(p.name + ".tags.json")
    doc = {
        "tags": tag_table(result),
        "arrays": {"cell": "subdomain", "facet": "boundary_id"},
    }
    out.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    return out
