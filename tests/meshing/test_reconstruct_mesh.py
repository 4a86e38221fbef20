"""3-D acceptance of issue 7: data nodes meshed through ``meshing.generate`` as a user would.

Every meshing test is slow (one meshing job of one or two minutes each: a data node costs
25-45 us per evaluated point). The referee is the project's own: ``meshing.quality`` (surface_check,
surface_distance, feature_recovery), the figures bench/run.py reports for the core mesher.

Shapes (see the helpers):

- contour stacks: sections of a torus whose axis is horizontal (x), cut by planes z = const, so
  the sections change topology (one loop near the top and bottom, two loops in the middle); and
  "two merging branches", the union of two tilted capsules whose lower sections are two loops
  and upper ones a single loop. Loops come from a marching-squares of the exact 2-D section
  function, oriented with the solid on their left.
- soups: a parametric triangulation of a torus, corrupted (faces deleted, duplicated, flipped,
  stray triangles crossing the surface); point clouds sampled from the same torus.
- Boolean: a contour stack of a rounded box-like column with a cylinder bored through it.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from meshing import generate
from meshing.compile import compile_domain
from meshing.quality import feature_recovery, surface_check, surface_distance, tet_volumes

# --- geometry helpers ---------------------------------------------------------------------------


def marching_squares(fun, lo, hi, step: float) -> list[np.ndarray]:
    """Closed loops of ``fun(x, y) = 0`` on a grid, each with ``{fun < 0}`` on its left.

    fun : vectorized ``(n,) x, (n,) y -> (n,)`` values, negative inside
    lo, hi : (2,) corners of the grid box; the zero set must lie strictly inside it
    step : grid spacing
    returns : list of ``(k, 2) float`` loops (counter-clockwise around the inside, clockwise
    around holes), the first point not repeated
    """
    xs = np.arange(lo[0], hi[0] + step, step)
    ys = np.arange(lo[1], hi[1] + step, step)
    nx, ny = len(xs), len(ys)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    f = fun(gx.ravel(), gy.ravel()).reshape(nx, ny)
    f = np.where(f == 0.0, 1e-300, f)  # no vertex exactly on the zero set
    n_h = (nx - 1) * ny

    def hid(i, j):  # edge (i, j)-(i+1, j)
        return i * ny + j

    def vid(i, j):  # edge (i, j)-(i, j+1)
        return n_h + i * (ny - 1) + j

    def cross_point(e: np.ndarray) -> np.ndarray:
        e = np.asarray(e)
        out = np.empty((len(e), 2))
        h = e < n_h
        i, j = e[h] // ny, e[h] % ny
        t = f[i, j] / (f[i, j] - f[i + 1, j])
        out[h] = np.stack([xs[i] + t * step, ys[j]], axis=1)
        ev = e[~h] - n_h
        i, j = ev // (ny - 1), ev % (ny - 1)
        t = f[i, j] / (f[i, j] - f[i, j + 1])
        out[~h] = np.stack([xs[i], ys[j] + t * step], axis=1)
        return out

    ii, jj = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    ii, jj = ii.ravel(), jj.ravel()
    c = np.stack([f[ii, jj], f[ii + 1, jj], f[ii + 1, jj + 1], f[ii, jj + 1]], axis=1) < 0
    edges = np.stack([hid(ii, jj), vid(ii + 1, jj), hid(ii, jj + 1), vid(ii, jj)], axis=1)
    crosses = c != np.roll(c, -1, axis=1)  # edge k joins corners k and k+1
    segs = []
    for cell in np.flatnonzero(crosses.any(axis=1)):
        ks = np.flatnonzero(crosses[cell])
        e = edges[cell]
        if len(ks) == 2:
            segs.append((e[ks[0]], e[ks[1]]))
            continue
        centre = f[ii[cell], jj[cell]] + f[ii[cell] + 1, jj[cell]]
        centre += f[ii[cell] + 1, jj[cell] + 1] + f[ii[cell], jj[cell] + 1]
        if (centre < 0) == c[cell, 0]:  # corners 0 and 2 connected: cut off 1 and 3
            segs += [(e[0], e[1]), (e[2], e[3])]
        else:
            segs += [(e[3], e[0]), (e[1], e[2])]
    segs = np.array(segs)
    a, b = cross_point(segs[:, 0]), cross_point(segs[:, 1])
    # orient: the inside (fun < 0) on the left, by a finite-difference gradient at the midpoint
    m = 0.5 * (a + b)
    d = 1e-6 * step
    gxm = fun(m[:, 0] + d, m[:, 1]) - fun(m[:, 0] - d, m[:, 1])
    gym = fun(m[:, 0], m[:, 1] + d) - fun(m[:, 0], m[:, 1] - d)
    left = np.stack([-(b - a)[:, 1], (b - a)[:, 0]], axis=1)
    swap = left[:, 0] * gxm + left[:, 1] * gym > 0
    segs[swap] = segs[swap][:, ::-1]
    nxt = {int(s): int(t) for s, t in segs}
    loops = []
    while nxt:
        start, _ = nxt.popitem()
        loop = [start]
        cur = start
        # popitem gave (start -> t); walk from t until back at start
        cur = _
        while cur != start:
            loop.append(cur)
            cur = nxt.pop(cur)
        loops.append(cross_point(np.array(loop)))
    return loops


def torus_x(x, y, z, major=1.0, minor=0.4):
    """Torus around the x axis (its circle in the plane x = 0), negative inside."""
    return (np.sqrt(y * y + z * z) - major) ** 2 + x * x - minor * minor


def capsule(x, y, z, a, b, radius):
    """Signed distance to the capsule of the segment a-b (each (3,)), negative inside."""
    p = np.stack([x, y, z], axis=-1) - a
    ab = np.asarray(b) - np.asarray(a)
    t = np.clip(p @ ab / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - t[..., None] * ab, axis=-1) - radius


BRANCH_A = (np.array([-0.7, 0.0, -1.2]), np.array([0.0, 0.0, 1.4]))
BRANCH_B = (np.array([0.7, 0.0, -1.2]), np.array([0.0, 0.0, 1.4]))
BRANCH_R = 0.4


def branches(x, y, z):
    """Two tilted capsules meeting at the top: two loops low down, one loop high up."""
    return np.minimum(capsule(x, y, z, *BRANCH_A, BRANCH_R), capsule(x, y, z, *BRANCH_B, BRANCH_R))


def stack_of(fun3, zs, lo, hi, step):
    """Sections ``[{"z", "loops"}]`` of ``fun3(x, y, z)`` at the planes ``zs``."""
    return [
        {"z": float(z), "loops": [lp.tolist() for lp in marching_squares(
            lambda x, y, z=z: fun3(x, y, np.full_like(x, z)), lo, hi, step)]}
        for z in zs
    ]  # fmt: skip


def job(domain: dict, h: float, seed: int = 0) -> dict:
    return {"version": 1, "domain": domain, "sizing": {"h": h}, "options": {"seed": seed}}


def check_mesh(result, truth: dict | None, h: float, chi: int) -> dict:
    """The referee figures of a generate() result (closedness, Euler, distance to ``truth``)."""
    vol = tet_volumes(result.points, result.tets)
    sc = surface_check(result.faces, len(result.points))
    rep = result.report
    out = {
        "n_vertices": rep["n_vertices"],
        "n_tets": rep["n_tets"],
        "inverted": int(np.count_nonzero(vol <= 0)),
        "closed_manifold": bool(sc["closed"] and sc["manifold"]),
        "euler": sc["euler"],
        "euler_expected": chi,
        "dihedral_min": rep["dihedral_min_deg"],
        "dihedral_max": rep["dihedral_max_deg"],
    }
    if truth is not None:
        f = compile_domain(truth)
        sd = surface_distance(result.points, result.faces, f, h)
        out["two_sided_h"] = sd["two_sided_max"]
        out["mesh_to_surface_h"] = sd["mesh_to_surface_max"]
        out["surface_to_mesh_h"] = sd["surface_to_mesh_max"]
    return out


def timed_generate(spec: dict):
    t0 = time.perf_counter()
    result = generate(spec)
    return result, time.perf_counter() - t0


def capsule_node(a, b, radius: float) -> dict:
    """The capsule of segment a-b as a CSG node (cylinder and two end balls)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return {
        "type": "union",
        "children": [
            {"type": "cylinder", "center": ((a + b) / 2).tolist(), "axis": (b - a).tolist(),
             "radius": radius, "height": float(np.linalg.norm(b - a))},
            {"type": "sphere", "center": a.tolist(), "radius": radius},
            {"type": "sphere", "center": b.tolist(), "radius": radius},
        ],
    }  # fmt: skip


def clipped(node: dict, z0: float, z1: float) -> dict:
    """``node`` cut to the slab ``z0 <= z <= z1`` (a contour stack is capped at its ends)."""
    slab = {"type": "box", "center": [0, 0, (z0 + z1) / 2], "size": [20, 20, z1 - z0]}
    return {"type": "intersection", "children": [node, slab]}


def jittered(sections: list[dict], sigma: float, jumps: int, jump: float, rng) -> list[dict]:
    """The sections with every point moved by N(0, sigma) and ``jumps`` points per section
    thrown ``jump`` away along a random direction (spikes)."""
    out = []
    for s in sections:
        loops = []
        for lp in s["loops"]:
            p = np.asarray(lp) + rng.normal(0.0, sigma, (len(lp), 2))
            loops.append(p)
        for _ in range(jumps):
            k = rng.integers(len(loops))
            i = rng.integers(len(loops[k]))
            ang = rng.uniform(0, 2 * np.pi)
            loops[k][i] += jump * np.array([np.cos(ang), np.sin(ang)])
        out.append({"z": s["z"], "loops": [p.tolist() for p in loops]})
    return out


TORUS_X = {"type": "torus", "center": [0, 0, 0], "axis": [1, 0, 0], "major": 1.0, "minor": 0.4}
TORUS_Z = {"type": "torus", "center": [0, 0, 0], "axis": [0, 0, 1], "major": 1.0, "minor": 0.4}
STACK_H = 0.25
STACK_EPS = 0.02
TORUS_ZS = np.linspace(-1.3, 1.3, 14)
BRANCH_ZS = np.linspace(-1.1, 1.3, 12)


def torus_sections() -> list[dict]:
    """14 sections z = -1.3 .. 1.3 of the x-axis torus: 1, 1, 1, 1, 2 x 6, 1, 1, 1, 1 loops."""
    return stack_of(torus_x, TORUS_ZS, (-0.6, -1.6), (0.6, 1.6), 0.02)


def branch_sections() -> list[dict]:
    """12 sections z = -1.1 .. 1.3 of the two capsules: two loops below z ~ -0.1, one above."""
    return stack_of(branches, BRANCH_ZS, (-1.3, -0.6), (1.3, 0.6), 0.02)


def case_torus_stack() -> dict:
    secs = torus_sections()
    dom = {"type": "contours", "sections": secs, "epsilon": STACK_EPS, "name": "stack"}
    result, wall = timed_generate(job(dom, STACK_H))
    fig = check_mesh(result, clipped(TORUS_X, TORUS_ZS[0], TORUS_ZS[-1]), STACK_H, 0)
    fig.update(wall_s=wall, loops=[len(s["loops"]) for s in secs], epsilon=STACK_EPS, h=STACK_H)
    fig["bound_h"] = (STACK_EPS + 0.25 * STACK_H) / STACK_H
    return fig


def case_branches_stack() -> dict:
    secs = branch_sections()
    dom = {"type": "contours", "sections": secs, "epsilon": STACK_EPS, "name": "stack"}
    result, wall = timed_generate(job(dom, STACK_H))
    truth = {"type": "union", "children": [capsule_node(*BRANCH_A, BRANCH_R),
                                           capsule_node(*BRANCH_B, BRANCH_R)]}  # fmt: skip
    fig = check_mesh(result, clipped(truth, BRANCH_ZS[0], BRANCH_ZS[-1]), STACK_H, 2)
    fig.update(wall_s=wall, loops=[len(s["loops"]) for s in secs], epsilon=STACK_EPS, h=STACK_H)
    fig["bound_h"] = (STACK_EPS + 0.25 * STACK_H) / STACK_H
    return fig


NOISE_SIGMA = 0.01
NOISE_JUMPS = 3
NOISE_JUMP = 0.15
NOISE_EPS = 0.04


def case_torus_stack_noisy() -> dict:
    secs = jittered(torus_sections(), NOISE_SIGMA, NOISE_JUMPS, NOISE_JUMP,
                    np.random.default_rng(11))  # fmt: skip
    dom = {"type": "contours", "sections": secs, "epsilon": NOISE_EPS, "name": "stack"}
    result, wall = timed_generate(job(dom, STACK_H))
    fig = check_mesh(result, clipped(TORUS_X, TORUS_ZS[0], TORUS_ZS[-1]), STACK_H, 0)
    fig.update(wall_s=wall, sigma=NOISE_SIGMA, jumps_per_section=NOISE_JUMPS, jump=NOISE_JUMP,
               epsilon=NOISE_EPS, h=STACK_H)  # fmt: skip
    return fig


def assert_valid_closed(fig: dict) -> None:
    assert fig["inverted"] == 0, fig
    assert fig["closed_manifold"], fig
    assert fig["euler"] == fig["euler_expected"], fig


@pytest.mark.slow
def test_torus_contour_stack_with_changing_topology_meshes_within_eps_plus_quarter_h():
    fig = case_torus_stack()
    assert fig["loops"] == [1] * 4 + [2] * 6 + [1] * 4  # the sections change topology
    assert_valid_closed(fig)
    assert fig["two_sided_h"] <= fig["bound_h"], fig


@pytest.mark.slow
def test_two_merging_branches_contour_stack_meshes_within_eps_plus_quarter_h():
    fig = case_branches_stack()
    assert fig["loops"][0] == 2 and fig["loops"][-1] == 1, fig["loops"]
    assert_valid_closed(fig)
    assert fig["two_sided_h"] <= fig["bound_h"], fig


@pytest.mark.slow
def test_noisy_torus_contour_stack_still_gives_a_valid_closed_mesh():
    fig = case_torus_stack_noisy()
    assert_valid_closed(fig)


# --- soups and point clouds ---------------------------------------------------------------------

SOUP_H = 0.25


def torus_triangulation(nu: int = 64, nv: int = 24, major: float = 1.0, minor: float = 0.4):
    """A closed, outward triangulation of the z-axis torus.

    returns : vertices (nu nv, 3) float, faces (2 nu nv, 3) int
    """
    u = 2 * np.pi * np.arange(nu) / nu
    v = 2 * np.pi * np.arange(nv) / nv
    uu, vv = np.meshgrid(u, v, indexing="ij")
    rho = major + minor * np.cos(vv)
    pts = np.stack([rho * np.cos(uu), rho * np.sin(uu), minor * np.sin(vv)], axis=-1)
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a = i * nv + j
    b = ((i + 1) % nu) * nv + j
    c = ((i + 1) % nu) * nv + (j + 1) % nv
    d = i * nv + (j + 1) % nv
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                            np.stack([a, c, d], -1).reshape(-1, 3)])  # fmt: skip
    pts = pts.reshape(-1, 3)
    tri = pts[faces]
    vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    if vol < 0:
        faces = faces[:, ::-1]
    return pts, faces


def corrupt_soup(pts, faces, rng, share: float = 0.1, strays: int = 30, size: float = 0.2):
    """Delete ``share`` of the faces, duplicate and flip ``share`` each, add ``strays`` triangles
    that pierce the surface (one vertex ``size`` outside, two ``size`` inside), shuffle.

    pts : (n, 3) float, faces (m, 3) int, outward
    returns : vertices (n + 3 strays, 3) float, faces (k, 3) int, counts dict
    """
    m = len(faces)
    n_del = int(math.ceil(share * m))
    keep = rng.permutation(m)[n_del:]
    f = faces[keep]
    n_dup = int(math.ceil(share * m))
    dup = f[rng.choice(len(f), n_dup, replace=False)]
    dup = np.roll(dup, rng.integers(3), axis=1)  # same triangle, other first vertex
    f = np.concatenate([f, dup])
    n_flip = int(math.ceil(share * m))
    flip = rng.choice(len(f), n_flip, replace=False)
    f[flip] = f[flip][:, ::-1]
    # strays: at random surface vertices, across the surface along its normal
    at = rng.choice(len(pts), strays, replace=False)
    c = pts[at]
    tri = pts[faces]
    vn = np.zeros_like(pts)
    np.add.at(vn, faces.ravel(), np.repeat(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]),
                                           3, axis=0))  # fmt: skip
    n = vn[at] / np.linalg.norm(vn[at], axis=1, keepdims=True)
    t = np.cross(n, rng.normal(size=(strays, 3)))
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    sv = np.stack([c + size * n, c - size * n + size * t, c - size * n - size * t], axis=1)
    base = len(pts)
    sf = base + np.arange(3 * strays).reshape(-1, 3)
    half = rng.random(strays) < 0.5
    sf[half] = sf[half][:, ::-1]
    v = np.concatenate([pts, sv.reshape(-1, 3)])
    f = np.concatenate([f, sf])
    f = f[rng.permutation(len(f))]
    counts = dict(faces_clean=m, deleted=n_del, duplicated=n_dup, flipped=n_flip, strays=strays)
    return v, f, counts


def torus_samples(n: int, rng, major: float = 1.0, minor: float = 0.4):
    """``n`` points uniform by area on the z-axis torus and their outward normals, (n, 3) each."""
    u = rng.uniform(0, 2 * np.pi, 4 * n)
    v = rng.uniform(0, 2 * np.pi, 4 * n)
    ok = rng.random(4 * n) * (major + minor) < major + minor * np.cos(v)
    u, v = u[ok][:n], v[ok][:n]
    nrm = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], axis=1)
    centre = np.stack([major * np.cos(u), major * np.sin(u), np.zeros_like(u)], axis=1)
    return centre + minor * nrm, nrm


def case_corrupted_soup() -> dict:
    rng = np.random.default_rng(5)
    pts, faces = torus_triangulation()
    v, f, counts = corrupt_soup(pts, faces, rng)
    dom = {"type": "soup", "vertices": v.tolist(), "faces": f.tolist(), "name": "soup"}
    result, wall = timed_generate(job(dom, SOUP_H))
    fig = check_mesh(result, TORUS_Z, SOUP_H, 0)
    fig.update(wall_s=wall, h=SOUP_H, **counts)
    return fig


BLOCK = {
    "type": "difference",
    "children": [
        {"type": "box", "center": [0, 0, 0], "size": [2.0, 1.6, 1.2]},
        {"type": "cylinder", "center": [0, 0, 0], "axis": [0, 0, 1], "radius": 0.4,
         "height": 3.0},
    ],
}  # fmt: skip
"""A CSG model with sharp edges and a through hole (boundary Euler characteristic 0)."""


def case_corrupted_block_soup() -> dict:
    """The boundary of meshgen's own mesh of BLOCK (h = 0.12) as the triangulated model."""
    clean = generate(job(BLOCK, 0.12))
    pts = clean.points
    used = np.unique(clean.faces)
    remap = np.full(len(pts), -1)
    remap[used] = np.arange(len(used))
    pts, faces = pts[used], remap[clean.faces]
    rng = np.random.default_rng(9)
    v, f, counts = corrupt_soup(pts, faces, rng, strays=30, size=0.15)
    dom = {"type": "soup", "vertices": v.tolist(), "faces": f.tolist(), "name": "soup"}
    result, wall = timed_generate(job(dom, SOUP_H))
    fig = check_mesh(result, BLOCK, SOUP_H, 0)
    fig.update(wall_s=wall, h=SOUP_H, model_faces=len(faces), **counts)
    return fig


CLOUD_N = 6000
CLOUD_SIGMA = 0.005
CLOUD_NORMAL_SIGMA = 0.05
CLOUD_EPS = 0.05


def case_point_cloud() -> dict:
    rng = np.random.default_rng(6)
    p, n = torus_samples(CLOUD_N, rng)
    p = p + rng.normal(0.0, CLOUD_SIGMA, p.shape)
    n = n + rng.normal(0.0, CLOUD_NORMAL_SIGMA, n.shape)
    dom = {"type": "points", "points": p.tolist(), "normals": n.tolist(), "epsilon": CLOUD_EPS,
           "name": "cloud"}  # fmt: skip
    result, wall = timed_generate(job(dom, SOUP_H))
    fig = check_mesh(result, TORUS_Z, SOUP_H, 0)
    fig.update(wall_s=wall, h=SOUP_H, points=CLOUD_N, sigma=CLOUD_SIGMA, epsilon=CLOUD_EPS)
    return fig


@pytest.mark.slow
def test_corrupted_torus_soup_meshes_closed_with_its_topology_within_0_3_h():
    fig = case_corrupted_soup()
    assert fig["deleted"] >= 0.1 * fig["faces_clean"] and fig["strays"] >= 24
    assert_valid_closed(fig)
    assert fig["two_sided_h"] <= 0.3, fig


@pytest.mark.slow
def test_corrupted_block_with_a_hole_soup_meshes_closed_with_its_topology_within_0_3_h():
    fig = case_corrupted_block_soup()
    assert fig["deleted"] >= 0.1 * fig["faces_clean"] and fig["strays"] >= 24
    assert_valid_closed(fig)
    assert fig["two_sided_h"] <= 0.3, fig


@pytest.mark.slow
def test_noisy_oriented_point_cloud_of_a_torus_meshes_closed_within_0_3_h():
    fig = case_point_cloud()
    assert_valid_closed(fig)
    assert fig["two_sided_h"] <= 0.3, fig


# --- Boolean: a bore through a contour reconstruction ------------------------------------------

BORE_H = 0.25
BORE_R = 0.45
COLUMN_ZS = np.linspace(-1.0, 1.0, 10)


def column(x, y, z):
    """A rounded-square column (superellipse sections) that widens with z, negative inside."""
    a = 0.9 + 0.1 * z
    return (np.abs(x / a) ** 4 + np.abs(y / 0.7) ** 4) ** 0.25 - 1.0


def bisect(fun, lo, hi, steps: int = 60):
    """Roots of ``fun(t) (n,)`` on ``[lo, hi] (n,)`` where ``fun(lo) < 0 < fun(hi)``."""
    lo, hi = np.array(lo, float), np.array(hi, float)
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        neg = fun(mid) < 0
        lo, hi = np.where(neg, mid, lo), np.where(neg, hi, mid)
    return 0.5 * (lo + hi)


def bore_features(stack, n: int = 720):
    """The sharp curves of ``stack`` minus the y-axis bore, on the reconstructed surface.

    Bore rims: the lines ``(R cos phi, y, R sin phi)`` meet ``stack = 0`` at ``y > 0`` and
    ``y < 0``. Cap rims: the rays from the axis in the planes of the first and last section.
    stack : the compiled contour node
    returns : bore rim points (2 n, 3), cap rim points (2 n, 3)
    """
    phi = 2 * np.pi * np.arange(n) / n
    cx, cz = BORE_R * np.cos(phi), BORE_R * np.sin(phi)
    rims = []
    zero, two = np.zeros(n), np.full(n, 2.0)
    for sign in (1.0, -1.0):
        y = bisect(lambda t, sg=sign: stack(np.stack([cx, sg * t, cz], 1)), zero, two)
        rims.append(np.stack([cx, sign * y, cz], 1))
    caps = []
    c, s = np.cos(phi), np.sin(phi)
    for z in (COLUMN_ZS[0] + 1e-9, COLUMN_ZS[-1] - 1e-9):
        zz = np.full(n, z)
        r = bisect(lambda t, zz=zz: stack(np.stack([t * c, t * s, zz], 1)), zero, two)
        caps.append(np.stack([r * c, r * s, np.full(n, z)], 1))
    return np.concatenate(rims), np.concatenate(caps)


def case_bored_stack() -> dict:
    secs = stack_of(column, COLUMN_ZS, (-1.2, -1.0), (1.2, 1.0), 0.02)
    stack = {"type": "contours", "sections": secs, "epsilon": STACK_EPS, "name": "column"}
    bore = {"type": "cylinder", "center": [0, 0, 0], "axis": [0, 1, 0], "radius": BORE_R,
            "height": 3.0, "name": "bore"}  # fmt: skip
    dom = {"type": "difference", "children": [stack, bore]}
    result, wall = timed_generate(job(dom, BORE_H))
    fig = check_mesh(result, dom, BORE_H, 0)
    rims, caps = bore_features(compile_domain(stack))
    f = compile_domain(dom)
    rim = feature_recovery(result.points, result.faces, rims, BORE_H, implicit=f)
    both = feature_recovery(result.points, result.faces, np.concatenate([rims, caps]), BORE_H,
                            implicit=f)  # fmt: skip
    fig.update(
        wall_s=wall,
        h=BORE_H,
        bore_radius_h=BORE_R / BORE_H,
        rim_recovered_pct=100 * rim["recovered"],
        all_recovered_pct=100 * both["recovered"],
        spurious_pct=100 * both["spurious_length_share"],
        excused_pct=100 * both["excused_length"] / max(both["sharp_length"], 1e-300),
    )
    return fig


@pytest.mark.slow
def test_cylinder_bored_through_a_contour_stack_recovers_the_rim_edges():
    fig = case_bored_stack()
    assert_valid_closed(fig)
    assert fig["rim_recovered_pct"] >= 90.0, fig
    assert fig["spurious_pct"] <= 5.0, fig


def test_repair_of_the_corrupted_soup_drops_exactly_the_strays():
    """Strays that pierce the surface once took 200 true faces around them along (fast test)."""
    from scipy.spatial import cKDTree

    from meshing.reconstruct import repair_soup

    pts, faces = torus_triangulation()
    v, f, counts = corrupt_soup(pts, faces, np.random.default_rng(5))
    rv, rf, stats = repair_soup(v, f)
    assert stats["strays"] == counts["strays"] and stats["duplicates"] == counts["duplicated"]
    kept = cKDTree(rv[rf].mean(axis=1))
    present = cKDTree(v[f].mean(axis=1)).query(pts[faces].mean(axis=1))[0] < 1e-9
    assert np.all(kept.query(pts[faces].mean(axis=1))[0][present] < 1e-9)
    tri = rv[rf]
    vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    assert vol > 0  # outward
