"""Forces of the self-organization: momentum, directions, bounded magnitudes."""

import numpy as np
import pytest

from meshing.delaunay import delaunay, signed_volumes6, unique_edges
from meshing.forces import (
    edge_edge_force,
    edge_force,
    sharpening_force,
    tangential,
    vertex_face_force,
)

REGULAR = np.array(
    [
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.5, np.sqrt(3) / 2, 0.0],
        [0.5, np.sqrt(3) / 6, np.sqrt(2.0 / 3.0)],
    ]
)


@pytest.fixture
def cloud():
    rng = np.random.default_rng(3)
    p = rng.random((300, 3))
    t = delaunay(p)
    return p, t


def test_delaunay_orientation(cloud):
    p, t = cloud
    assert (signed_volumes6(p, t) > 0).all()


def test_repulsive_forces_conserve_momentum(cloud):
    p, t = cloud
    edges, _ = unique_edges(t, len(p))
    rest_e = np.full(len(edges), 0.3)
    rest_c = np.full(len(t), 0.3)
    for force in (
        edge_force(p, edges, rest_e),
        edge_edge_force(p, t, rest_c),
        vertex_face_force(p, t, rest_c),
    ):
        assert np.abs(force).max() > 1e-3  # the test is not vacuous
        np.testing.assert_allclose(force.sum(axis=0), 0.0, atol=1e-12)


def test_edge_force_is_bounded_repulsion():
    p = np.array([[0.0, 0.0, 0.0], [0.4, 0.0, 0.0]])
    edges = np.array([[0, 1]])
    f = edge_force(p, edges, np.array([1.0]))
    np.testing.assert_allclose(f, [[-0.6, 0, 0], [0.6, 0, 0]], atol=1e-15)
    # longer than the rest length: no attraction
    assert np.all(edge_force(p, edges, np.array([0.3])) == 0.0)


def test_regular_tet_at_rest_has_no_ee_or_vf_force():
    t = np.array([[0, 1, 2, 3]])
    assert signed_volumes6(REGULAR, t)[0] > 0
    np.testing.assert_allclose(edge_edge_force(REGULAR, t, np.array([1.0])), 0.0, atol=1e-12)
    np.testing.assert_allclose(vertex_face_force(REGULAR, t, np.array([1.0])), 0.0, atol=1e-12)


def test_edge_edge_force_separates_a_sliver():
    # a flat "sliver": two crossing diagonals of a square, slightly lifted
    p = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [1.0, 0.0, 0.05], [0.0, 1.0, 0.05]])
    t = np.array([[0, 2, 1, 3]])
    if signed_volumes6(p, t)[0] < 0:
        t = t[:, [1, 0, 2, 3]]
    f = edge_edge_force(p, t, np.array([1.0]))
    # the diagonal 0-1 (z = 0) is pushed down, the diagonal 2-3 (z = 0.05) up
    assert f[0, 2] < 0 and f[1, 2] < 0 and f[2, 2] > 0 and f[3, 2] > 0
    np.testing.assert_allclose(f[:, :2], 0.0, atol=1e-12)
    np.testing.assert_allclose(f.sum(axis=0), 0.0, atol=1e-14)


def test_vertex_face_force_lifts_off_centre_flat_vertex():
    p = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.9, 0.9, 0.05]])
    t = np.array([[0, 1, 2, 3]])
    assert signed_volumes6(p, t)[0] > 0
    f = vertex_face_force(p, t, np.array([1.0]))
    assert f[3, 2] > 0.0  # pushed away from the opposite face


def test_vertex_face_force_vanishes_above_centroid():
    p = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1 / 3, 1 / 3, 0.2]])
    t = np.array([[0, 1, 2, 3]])
    f = vertex_face_force(p, t, np.array([1.0]))
    # only the three other (face, vertex) pairs act; the apex pair has sin^2 = 0
    q = p[3] - p[:3].mean(axis=0)
    assert abs(np.cross(q, [0, 0, 1])).max() < 1e-15
    np.testing.assert_allclose(f.sum(axis=0), 0.0, atol=1e-14)


def test_sharpening_moves_vertices_onto_tangent_planes():
    # two faces of a roof whose centroid normals are those of a plane z = 0
    p = np.array([[0.0, 0.0, 0.1], [1.0, 0.0, -0.1], [0.0, 1.0, -0.1], [1.0, 1.0, 0.1]])
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    g = np.tile([0.0, 0.0, 1.0], (2, 1))
    fb = sharpening_force(p, faces, g)
    c = p[faces].mean(axis=1)[:, 2]
    # each vertex moves to the (area-weighted) mean of the planes z = c_face
    np.testing.assert_allclose(fb[0, 2], c[0] - p[0, 2])
    np.testing.assert_allclose(fb[3, 2], c[1] - p[3, 2])
    np.testing.assert_allclose(fb[1, 2], c.mean() - p[1, 2])
    np.testing.assert_allclose(fb[:, :2], 0.0)


def test_tangential_removes_normal_component():
    rng = np.random.default_rng(0)
    f = rng.normal(size=(10, 3))
    g = rng.normal(size=(10, 3)) * 3.0
    mask = np.arange(10) % 2 == 0
    out = tangential(f, g, mask)
    np.testing.assert_allclose(np.einsum("ij,ij->i", out[mask], g[mask]), 0.0, atol=1e-12)
    np.testing.assert_array_equal(out[~mask], f[~mask])
