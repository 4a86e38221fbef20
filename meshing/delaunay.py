"""Delaunay tetrahedralization behind one interface.

The self-organization retriangulates its point set many times; every caller goes through
:func:`delaunay`, so a faster backend can replace Qhull in one place.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import Delaunay

from meshing._typing import FloatArray, IntArray

# For a det > 0 tet (p0, p1, p2, p3) the face opposite local vertex f, ordered so that
# (b - a) x (c - a) points OUT of the tet (ALGORITHM.md section 3, F_vf).
FACE_TABLE = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)

# The six edges of a tet as local vertex pairs, and for each edge the two other vertices.
EDGE_TABLE = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=np.int64)
OPPOSITE_EDGE_PAIRS = np.array([[[0, 2], [1, 3]], [[0, 1], [2, 3]], [[0, 3], [1, 2]]])


def signed_volumes6(points: FloatArray, tets: IntArray) -> FloatArray:
    """Six times the signed volumes.

    points : (n, 3) float
    tets : (m, 4) int
    returns : (m,) float, ``det[p1 - p0, p2 - p0, p3 - p0]``
    """
    p0 = points[tets[:, 0]]
    a = points[tets[:, 1]] - p0
    b = points[tets[:, 2]] - p0
    c = points[tets[:, 3]] - p0
    return np.einsum("ij,ij->i", a, np.cross(b, c))


def delaunay(points: FloatArray, min_volume: float = 0.0) -> IntArray:
    """Delaunay tetrahedra of ``points``, positively oriented, degenerate ones dropped.

    points : (n, 3) float
    min_volume : tets with ``|6 V| <= min_volume`` are dropped (pass e.g. ``1e-12 * h**3``)
    returns : (m, 4) int64 with ``signed_volumes6 > min_volume``
    """
    tri = Delaunay(points, qhull_options="Qbb Qc Qz Q12")
    tets = np.ascontiguousarray(tri.simplices, dtype=np.int64)
    vol6 = signed_volumes6(points, tets)
    neg = vol6 < 0
    tets[neg] = tets[neg][:, [1, 0, 2, 3]]
    keep = np.abs(vol6) > min_volume
    return tets[keep]


def unique_edges(tets: IntArray, n_points: int) -> tuple[IntArray, IntArray]:
    """Unique edges of ``tets`` and, for every tet edge, its index in that list.

    returns : edges (e, 2) int64 with ``edges[:, 0] < edges[:, 1]``;
              inverse (m, 6) int64 into ``edges`` following EDGE_TABLE
    """
    e = np.sort(tets[:, EDGE_TABLE].reshape(-1, 2), axis=1)
    key = e[:, 0] * n_points + e[:, 1]
    ukey, inv = np.unique(key, return_inverse=True)
    edges = np.stack([ukey // n_points, ukey % n_points], axis=1)
    return edges, inv.reshape(-1, 6)


def face_keys(tets: IntArray, n_points: int) -> IntArray:
    """Orientation-free int64 key of each of the 4 faces of every tet.

    returns : (m, 4) int64, face f opposite local vertex f
    """
    f = np.sort(tets[:, FACE_TABLE], axis=2)
    n = np.int64(n_points)
    return (f[..., 0] * n + f[..., 1]) * n + f[..., 2]


def boundary_face_mask(tets: IntArray, n_points: int) -> IntArray:
    """Flags of boundary faces: a face is on the boundary iff exactly one tet owns it.

    returns : (m, 4) bool, face f opposite local vertex f
    """
    keys = face_keys(tets, n_points).ravel()
    _, inv, counts = np.unique(keys, return_inverse=True, return_counts=True)
    return (counts[inv] == 1).reshape(-1, 4)


def oriented_boundary_faces(tets: IntArray, isb: IntArray) -> tuple[IntArray, IntArray]:
    """Outward boundary triangles from the boundary flags.

    returns : faces (k, 3) int64 oriented outward; owner (k,) int64 tet index
    """
    owner, local = np.nonzero(isb)
    faces = tets[owner[:, None], FACE_TABLE[local]]
    return faces, owner
