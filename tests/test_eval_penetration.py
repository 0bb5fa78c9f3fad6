"""Interpenetration: exact winding-number path on meshes with known answers, fast path bounds."""

import numpy as np
import pytest

from closecap.eval import penetration as P


def cube(half=1.0, center=(0, 0, 0)):
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * half
    v += np.asarray(center, float)
    # outward-oriented triangles (index = 4*(x>0) + 2*(y>0) + (z>0))
    f = np.array(
        [
            [0, 1, 3],
            [0, 3, 2],
            [4, 6, 7],
            [4, 7, 5],  # x-, x+
            [0, 4, 5],
            [0, 5, 1],
            [2, 3, 7],
            [2, 7, 6],  # y-, y+
            [0, 2, 6],
            [0, 6, 4],
            [1, 5, 7],
            [1, 7, 3],  # z-, z+
        ]
    )
    return v, f


def uv_sphere(r=1.0, center=(0, 0, 0), n=24):
    th = np.linspace(0, np.pi, n + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, 2 * n, endpoint=False)
    t, p = np.meshgrid(th, ph, indexing="ij")
    v = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    v = np.vstack([[0, 0, 1], v, [0, 0, -1]]) * r + np.asarray(center, float)
    m = 2 * n
    faces = []
    for j in range(m):
        faces.append([0, 1 + j, 1 + (j + 1) % m])
    for i in range(n - 2):
        for j in range(m):
            a = 1 + i * m + j
            b = 1 + i * m + (j + 1) % m
            c = a + m
            d = b + m
            faces += [[a, c, d], [a, d, b]]
    last = len(v) - 1
    base = 1 + (n - 2) * m
    for j in range(m):
        faces.append([base + j, last, base + (j + 1) % m])
    return v, np.array(faces)


def test_winding_numbers_cube():
    v, f = cube()
    w = P.winding_numbers(np.array([[0, 0, 0], [0.9, 0.5, -0.3], [1.5, 0, 0], [0, 3, 0]]), v, f)
    np.testing.assert_allclose(w, [1, 1, 0, 0], atol=1e-9)


def test_point_triangle_distance_regions():
    tri = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], float)
    pts = np.array(
        [
            [0.2, 0.2, 0.5],  # above interior -> 0.5
            [-1, -1, 0],  # vertex a region -> sqrt 2
            [0.5, -2, 0],  # edge ab -> 2
            [1, 1, 0],  # edge bc -> sqrt(2)/2
            [3, 0, 4],  # vertex b -> sqrt(4+16)
        ]
    )
    d = P.point_triangle_distance(pts, tri)[:, 0]
    np.testing.assert_allclose(d, [0.5, np.sqrt(2), 2, np.sqrt(0.5), np.sqrt(20)], atol=1e-12)


def test_penetration_depth_cube_known():
    v, f = cube()
    pts = np.array([[0.1, 0, 0], [0.95, 0, 0], [2, 0, 0], [0, 0, -0.5]])
    d = P.penetration_depths(pts, v, f)
    np.testing.assert_allclose(d, [0.9, 0.05, 0.0, 0.5], atol=1e-12)


def test_interpenetration_two_overlapping_spheres_exact_vs_fast():
    va, f = uv_sphere(1.0, (0, 0, 0))
    vb, _ = uv_sphere(1.0, (1.6, 0, 0))  # overlap 0.4 along x
    exact = P.interpenetration([va, vb], f, method="exact")
    # deepest vertex of a in b: (1, 0, 0) is 0.4 inside a sphere of radius 1 at 1.6 -> 0.4
    assert exact.max == pytest.approx(0.4, abs=0.02)
    assert 0 < exact.p95 <= exact.max
    assert 0 < exact.fraction < 0.2
    fast = P.interpenetration([va, vb], f, method="fast")
    assert abs(fast.max - exact.max) < 0.15
    assert fast.count == pytest.approx(exact.count, rel=0.35)
    apart = P.interpenetration([va, vb + [5, 0, 0]], f)
    assert apart.max == 0 and apart.count == 0 and apart.p95 == 0
