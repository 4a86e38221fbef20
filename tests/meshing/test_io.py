"""Every export format of meshing/io.py written and read back with meshio."""

from __future__ import annotations

import json
import re
import warnings
from dataclasses import dataclass, field

import meshio
import numpy as np
import pytest
from scipy.spatial import Delaunay

from meshing import io
from meshing.quality import boundary_faces, tet_volumes

SIDES = {1: "x_min", 2: "x_max", 3: "y_min", 4: "y_max", 5: "z_min", 6: "z_max"}


@dataclass
class Result:
    points: np.ndarray
    tets: np.ndarray
    tet_subdomain: np.ndarray
    faces: np.ndarray
    face_tags: np.ndarray
    tag_names: dict[int, str] = field(default_factory=dict)


def cube_result(n=4, seed=0):
    """Delaunay of a jittered grid of [0,1]^3 (side points stay on their sides); two subdomains
    split at x = 0.5; boundary faces tagged by the cube side they lie on."""
    rng = np.random.default_rng(seed)
    g = np.linspace(0.0, 1.0, n)
    p = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    inner = (p > 1e-9) & (p < 1 - 1e-9)
    p = p + inner * rng.uniform(-0.2, 0.2, p.shape) / (n - 1)
    t = Delaunay(p).simplices.astype(np.int64)
    neg = tet_volumes(p, t) < 0
    t[neg] = t[neg][:, [1, 0, 2, 3]]
    faces, _ = boundary_faces(t)
    c = p[faces].mean(axis=1)
    axis = np.argmax(np.abs(c - 0.5), axis=1)
    high = c[np.arange(len(c)), axis] > 0.5
    tags = (2 * axis + high + 1).astype(np.int32)
    sub = np.where(p[t].mean(axis=1)[:, 0] < 0.5, 1, 2).astype(np.int32)
    return Result(p, t, sub, faces, tags, dict(SIDES))


@pytest.fixture(scope="module")
def result():
    return cube_result()


def index_by_coords(original, read):
    """Original index of every read point, matched by exact coordinates."""
    lookup = {tuple(x): i for i, x in enumerate(original.tolist())}
    return np.array([lookup[tuple(x)] for x in read.tolist()])


def rows(a):
    return {tuple(r) for r in np.asarray(a).tolist()}


def tagged_rows(cells, tags):
    return {(*r, int(t)) for r, t in zip(np.asarray(cells).tolist(), tags, strict=True)}


def test_formats_registry_and_suffixes():
    assert set(io.FORMATS) == {"vtu", "msh", "msh22", "mesh", "xdmf", "inp", "ply", "stl"}
    assert io.format_for_path("a/b.MSH") == "msh"
    assert io.format_for_path("x.mesh") == "mesh"
    with pytest.raises(ValueError, match=r"'\.obj'.*supported: vtu, msh"):
        io.format_for_path("m.obj")


def test_unknown_format_names_choices(result, tmp_path):
    with pytest.raises(ValueError, match=r"'obj'.*supported: vtu, msh, msh22, mesh, xdmf"):
        io.write_mesh(tmp_path / "m", result, "obj")
    with pytest.raises(ValueError, match="no suffix"):
        io.write_mesh(tmp_path / "m", result)


def test_stem_gets_suffix(result, tmp_path):
    assert io.write_mesh(tmp_path / "m", result, "vtu") == [tmp_path / "m.vtu"]
    assert io.write_mesh(tmp_path / "m.vtu", result, "mesh") == [tmp_path / "m.mesh"]
    assert io.write_mesh(tmp_path / "run.v1", result, "stl") == [tmp_path / "run.v1.stl"]


def test_tag_table_and_json(result, tmp_path):
    table = io.tag_table(result)
    assert table["x_min"] == {"id": 1, "dim": 2} and table["z_max"] == {"id": 6, "dim": 2}
    assert table["subdomain_1"] == {"id": 1, "dim": 3} and table["subdomain_2"]["dim"] == 3
    files = io.write_mesh(tmp_path / "m.mesh", result, tags_json=True)
    assert files[-1] == tmp_path / "m.tags.json"
    doc = json.loads(files[-1].read_text())
    assert doc["tags"] == table and doc["arrays"] == {"cell": "subdomain", "facet": "boundary_id"}


def test_unnamed_tags_and_bad_input(result):
    r = Result(result.points, result.tets, result.tet_subdomain, result.faces, result.face_tags)
    assert io.tag_table(r)["boundary_3"] == {"id": 3, "dim": 2}
    bad = Result(
        result.points,
        result.tets,
        result.tet_subdomain,
        result.faces,
        np.zeros(len(result.faces), dtype=np.int32),
    )
    with pytest.raises(ValueError, match="face_tags"):
        io.to_meshio(bad)
    bad = Result(
        result.points[:3], result.tets, result.tet_subdomain, result.faces, result.face_tags
    )
    with pytest.raises(ValueError, match="outside"):
        io.to_meshio(bad)


def test_vtu(result, tmp_path):
    (path,) = io.write_mesh(tmp_path / "m.vtu", result)
    m = meshio.read(path)
    np.testing.assert_allclose(m.points, result.points, atol=1e-12, rtol=0)
    assert [b.type for b in m.cells] == ["tetra", "triangle"]
    np.testing.assert_array_equal(m.cells[0].data, result.tets)
    np.testing.assert_array_equal(m.cells[1].data, result.faces)
    np.testing.assert_array_equal(m.cell_data["subdomain"][0], result.tet_subdomain)
    np.testing.assert_array_equal(m.cell_data["boundary_id"][1], result.face_tags)
    assert {k: v.tolist() for k, v in m.field_data.items()} == {
        k: [v["id"], v["dim"]] for k, v in io.tag_table(result).items()
    }


def physical_names(text):
    block = re.search(r"\$PhysicalNames\n(\d+)\n(.*?)\$EndPhysicalNames", text, re.S)
    lines = block.group(2).strip().splitlines()
    assert int(block.group(1)) == len(lines)
    out = {}
    for line in lines:
        dim, tag, name = re.fullmatch(r'(\d+) (\d+) "(.*)"', line).groups()
        out[name] = (int(tag), int(dim))
    return out


def check_gmsh(result, path, header):
    text = path.read_text()
    assert text.startswith(f"$MeshFormat\n{header}\n")
    names = physical_names(text)
    assert names == {k: (v["id"], v["dim"]) for k, v in io.tag_table(result).items()}
    m = meshio.read(path)
    assert {k: tuple(v.tolist()) for k, v in m.field_data.items()} == names
    back = index_by_coords(result.points, m.points)
    np.testing.assert_allclose(m.points, result.points[back], atol=1e-12, rtol=0)
    tris, tets = set(), set()
    for block, phys in zip(m.cells, m.cell_data["gmsh:physical"], strict=True):
        if block.type == "triangle":
            tris |= tagged_rows(back[block.data], phys)
        else:
            assert block.type == "tetra"
            tets |= tagged_rows(back[block.data], phys)
    # same triangles, same orientation, each with its own tag; same tets and subdomains
    assert tris == tagged_rows(result.faces, result.face_tags)
    assert tets == tagged_rows(result.tets, result.tet_subdomain)
    assert sum(len(b.data) for b in m.cells if b.type == "triangle") == len(result.faces)
    assert sum(len(b.data) for b in m.cells if b.type == "tetra") == len(result.tets)
    return m


def test_msh41(result, tmp_path):
    (path,) = io.write_mesh(tmp_path / "m.msh", result)
    m = check_gmsh(result, path, "4.1 0 8")
    # one surface entity per boundary tag, one volume entity per subdomain
    assert "$Entities\n0 0 6 2\n" in path.read_text()
    assert {
        (b.type, int(g[0])) for b, g in zip(m.cells, m.cell_data["gmsh:geometrical"], strict=True)
    } == {
        *(("triangle", t) for t in SIDES),
        ("tetra", 1),
        ("tetra", 2),
    }


def test_msh22(result, tmp_path):
    (path,) = io.write_mesh(tmp_path / "m.msh", result, "msh22")
    check_gmsh(result, path, "2.2 0 8")


def test_msh41_entities_without_own_nodes(tmp_path):
    """A tag whose only face shares all its nodes with other tags, a subdomain of one boundary
    tet and subdomain id 0 (shifted to physical tag 1): all still come back."""
    r = cube_result()
    r.face_tags = r.face_tags + 1
    r.face_tags[0] = 1
    r.tag_names = {t + 1: n for t, n in SIDES.items()} | {1: "patch"}
    sub = r.tet_subdomain - 1
    boundary_tet = int(
        np.flatnonzero(np.isin(np.arange(len(r.tets)), boundary_faces(r.tets)[1]))[0]
    )
    sub[boundary_tet] = 7
    r.tet_subdomain = sub
    (path,) = io.write_mesh(tmp_path / "m.msh", r)
    names = physical_names(path.read_text())
    assert names["patch"] == (1, 2) and names["subdomain_0"] == (1, 3)
    assert names["subdomain_7"] == (8, 3)
    m = meshio.read(path)
    back = index_by_coords(r.points, m.points)
    tris = set()
    for block, phys in zip(m.cells, m.cell_data["gmsh:physical"], strict=True):
        if block.type == "triangle":
            tris |= tagged_rows(back[block.data], phys)
        else:
            assert len(block.data) == np.sum(sub == phys[0] - 1)
    assert tris == tagged_rows(r.faces, r.face_tags)


def test_medit(result, tmp_path):
    (path,) = io.write_mesh(tmp_path / "m.mesh", result)
    m = meshio.read(path)
    np.testing.assert_allclose(m.points, result.points, atol=1e-12, rtol=0)
    types = [b.type for b in m.cells]
    tet, tri = types.index("tetra"), types.index("triangle")
    np.testing.assert_array_equal(m.cells[tet].data, result.tets)
    np.testing.assert_array_equal(m.cells[tri].data, result.faces)
    np.testing.assert_array_equal(m.cell_data["medit:ref"][tet], result.tet_subdomain)
    np.testing.assert_array_equal(m.cell_data["medit:ref"][tri], result.face_tags)


def test_xdmf_pair(result, tmp_path):
    files = io.write_mesh(tmp_path / "m.xdmf", result)
    assert [f.name for f in files] == ["m.xdmf", "m.h5", "m_facets.xdmf", "m_facets.h5"]
    assert all(f.exists() for f in files)
    cells = meshio.read(files[0])
    facets = meshio.read(files[2])
    for m in (cells, facets):
        np.testing.assert_allclose(m.points, result.points, atol=1e-12, rtol=0)
    assert [b.type for b in cells.cells] == ["tetra"]
    assert [b.type for b in facets.cells] == ["triangle"]
    np.testing.assert_array_equal(cells.cells[0].data, result.tets)
    np.testing.assert_array_equal(facets.cells[0].data, result.faces)
    np.testing.assert_array_equal(cells.cell_data["subdomain"][0], result.tet_subdomain)
    np.testing.assert_array_equal(facets.cell_data["boundary_id"][0], result.face_tags)
    # the grid name dolfinx reads with XDMFFile.read_mesh(name="Grid")
    assert 'Name="Grid"' in files[0].read_text() and 'Name="Grid"' in files[2].read_text()


def test_abaqus(result, tmp_path):
    (path,) = io.write_mesh(tmp_path / "m.inp", result)
    m = meshio.read(path)
    np.testing.assert_allclose(m.points, result.points, atol=1e-12, rtol=0)
    types = [b.type for b in m.cells]
    tet, tri = types.index("tetra"), types.index("triangle")
    np.testing.assert_array_equal(m.cells[tet].data, result.tets)
    np.testing.assert_array_equal(m.cells[tri].data, result.faces)
    for name, v in io.tag_table(result).items():
        block, ids = (tri, result.face_tags) if v["dim"] == 2 else (tet, result.tet_subdomain)
        np.testing.assert_array_equal(
            np.sort(m.cell_sets[name][block]), np.flatnonzero(ids == v["id"])
        )


def test_ply_boundary_only(result, tmp_path):
    (path,) = io.write_mesh(tmp_path / "m.ply", result)
    m = meshio.read(path)
    used = np.unique(result.faces)
    np.testing.assert_allclose(m.points, result.points[used], atol=1e-12, rtol=0)
    assert [b.type for b in m.cells] == ["triangle"]
    np.testing.assert_array_equal(used[m.cells[0].data], result.faces)


def test_stl_boundary_only(result, tmp_path):
    (path,) = io.write_mesh(tmp_path / "m.stl", result)
    assert path.read_text().startswith("solid")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # meshio's binary-size probe
        m = meshio.read(path)
    back = index_by_coords(result.points, m.points)
    np.testing.assert_allclose(m.points, result.points[back], atol=1e-12, rtol=0)
    assert rows(back[m.cells[0].data]) == rows(result.faces)
    assert len(m.cells[0].data) == len(result.faces)


def test_to_meshio_canonical(result):
    m = io.to_meshio(result)
    assert [b.type for b in m.cells] == ["tetra", "triangle"]
    assert m.cell_data["boundary_id"][0].sum() == 0 and m.cell_data["subdomain"][1].sum() == 0
    assert m.field_data["x_max"].tolist() == [2, 2]


def test_real_gmsh_reads_msh41(result, tmp_path):
    gmsh = pytest.importorskip("gmsh")
    (path,) = io.write_mesh(tmp_path / "m.msh", result)
    gmsh.initialize()
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.open(str(path))
        groups = {
            gmsh.model.getPhysicalName(d, t): (t, d) for d, t in gmsh.model.getPhysicalGroups()
        }
        assert groups == {k: (v["id"], v["dim"]) for k, v in io.tag_table(result).items()}
        for d, t in gmsh.model.getPhysicalGroups():
            (entity,) = gmsh.model.getEntitiesForPhysicalGroup(d, t)
            _, elems, _ = gmsh.model.mesh.getElements(d, int(entity))
            want = np.sum(result.face_tags == t) if d == 2 else np.sum(result.tet_subdomain == t)
            assert len(elems[0]) == want
    finally:
        gmsh.finalize()
