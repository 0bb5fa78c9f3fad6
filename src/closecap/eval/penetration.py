"""Inter-person interpenetration: how deep one person's vertices sit inside another's body.

Exact path: a point is inside a closed triangle mesh when its generalised winding
number (sum of signed solid angles of all triangles, Van Oosterom & Strackee 1983,
divided by 4 pi) exceeds 0.5; its depth is the distance to the closest point on the
mesh surface. Both are vectorised over points x triangles in chunks, after culling
the points outside the other mesh's bounding box.

Fast path (``method="fast"``): inside when the point lies behind the area-weighted
normal of its nearest surface vertex, depth = distance to that vertex (a KD-tree).
It overestimates depth by at most about the local edge length and may misjudge
points near thin parts; tests bound it against the exact path.

Units: metres in, metres out (the bench tables report mm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from closecap.fit.contact import vertex_normals  # noqa: F401  (one implementation, re-exported)

_CHUNK = 2_000_000  # point x triangle pairs per chunk (~ 100 MB of temporaries)


def winding_numbers(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Generalised winding number of each point w.r.t. a triangle mesh; (N, 3) -> (N,).

    ~1 inside a closed, outward-oriented mesh, ~0 outside.
    """
    p = np.asarray(points, dtype=float)
    tri = np.asarray(vertices, dtype=float)[np.asarray(faces)]  # (F, 3, 3)
    out = np.zeros(len(p))
    step = max(1, _CHUNK // max(len(tri), 1))
    for s in range(0, len(p), step):
        d = tri[None] - p[s : s + step, None, None, :]  # (n, F, 3, 3)
        a, b, c = d[..., 0, :], d[..., 1, :], d[..., 2, :]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        num = np.einsum("nfi,nfi->nf", a, np.cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("nfi,nfi->nf", a, b) * lc
            + np.einsum("nfi,nfi->nf", b, c) * la
            + np.einsum("nfi,nfi->nf", c, a) * lb
        )
        out[s : s + step] = (2.0 * np.arctan2(num, den)).sum(1) / (4.0 * np.pi)
    return out


def point_triangle_distance(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Distance from every point to every triangle; points (N, 3), tri (F, 3, 3) -> (N, F).

    Closest point by Voronoi regions of the triangle (Ericson, Real-Time Collision
    Detection 5.1.5), vectorised.
    """
    p = np.asarray(points, dtype=float)[:, None, :]
    a, b, c = (np.asarray(tri, dtype=float)[None, :, i, :] for i in range(3))
    ab, ac, ap = b - a, c - a, p - a

    def dot(x, y):
        return np.einsum("...i,...i->...", x, y)

    d1, d2 = dot(ab, ap), dot(ac, ap)
    bp = p - b
    d3, d4 = dot(ab, bp), dot(ac, bp)
    cp = p - c
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    denom = np.where(np.abs(denom) < 1e-300, 1e-300, denom)
    v = vb / denom
    w = vc / denom
    q = a + ab * v[..., None] + ac * w[..., None]  # interior
    # edges
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    e_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    e_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    e_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    q = np.where(e_bc[..., None], b + (c - b) * np.nan_to_num(t_bc)[..., None], q)
    q = np.where(e_ac[..., None], a + ac * np.nan_to_num(t_ac)[..., None], q)
    q = np.where(e_ab[..., None], a + ab * np.nan_to_num(t_ab)[..., None], q)
    # vertices (checked last so they win)
    q = np.where(((d6 >= 0) & (d5 <= d6))[..., None], c, q)
    q = np.where(((d3 >= 0) & (d4 <= d3))[..., None], b, q)
    q = np.where(((d1 <= 0) & (d2 <= 0))[..., None], a, q)
    return np.linalg.norm(p - q, axis=-1)


def surface_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unsigned distance from each point to the mesh surface; (N, 3) -> (N,) metres."""
    p = np.asarray(points, dtype=float)
    tri = np.asarray(vertices, dtype=float)[np.asarray(faces)]
    out = np.empty(len(p))
    step = max(1, _CHUNK // max(len(tri), 1) // 4)
    for s in range(0, len(p), step):
        out[s : s + step] = point_triangle_distance(p[s : s + step], tri).min(1)
    return out


def penetration_depths(
    points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, method: str = "exact"
) -> np.ndarray:
    """Depth of each point inside the closed mesh (vertices, faces); 0 outside. (N,) metres."""
    p = np.asarray(points, dtype=float)
    v = np.asarray(vertices, dtype=float)
    depth = np.zeros(len(p))
    lo, hi = v.min(0), v.max(0)
    cand = np.nonzero(((p >= lo) & (p <= hi)).all(1))[0]
    if len(cand) == 0:
        return depth
    q = p[cand]
    if method == "exact":
        inside = winding_numbers(q, v, faces) > 0.5
        if inside.any():
            depth[cand[inside]] = surface_distance(q[inside], v, faces)
    elif method == "fast":
        dist, idx = cKDTree(v).query(q)
        n = vertex_normals(v, faces)
        inside = np.einsum("ni,ni->n", q - v[idx], n[idx]) < 0
        depth[cand[inside]] = dist[inside]
    else:
        raise ValueError(f"unknown method {method!r}")
    return depth


@dataclass(frozen=True)
class Penetration:
    """Summary over all ordered pairs (a inside b) of one frame or sequence, metres."""

    max: float
    p95: float  # 95th percentile of the depths of the penetrating vertices (0 if none)
    fraction: float  # share of vertices inside another body
    count: int

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def interpenetration(
    people_vertices: list[np.ndarray], faces: np.ndarray, method: str = "exact"
) -> Penetration:
    """Interpenetration of P people in one frame: vertices of each inside each other body.

    people_vertices: P arrays (V, 3) metres sharing ``faces`` (F, 3).
    """
    depths = []
    total = 0
    for a, va in enumerate(people_vertices):
        for b, vb in enumerate(people_vertices):
            if a != b:
                depths.append(penetration_depths(va, vb, faces, method=method))
                total += len(va)
    return summarize_depths(depths, total)


def summarize_depths(depths: list[np.ndarray], total: int | None = None) -> Penetration:
    """Combine per-vertex depth arrays (0 = outside) into max / p95 / fraction."""
    d = np.concatenate(depths) if depths else np.zeros(0)
    total = len(d) if total is None else total
    pos = d[d > 0]
    return Penetration(
        max=float(pos.max()) if len(pos) else 0.0,
        p95=float(np.percentile(pos, 95)) if len(pos) else 0.0,
        fraction=float(len(pos) / total) if total else 0.0,
        count=int(len(pos)),
    )
