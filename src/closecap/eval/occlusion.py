"""Visibility of keypoints behind bodies: low-resolution z-buffers of the body meshes.

Each person's mesh is rasterised per view into its own depth buffer (camera z in
metres, ``inf`` where empty) at ``scale`` times the image resolution (default 1/4:
324x243 for a 1296x972 camera). Rasterisation is vectorised NumPy: triangles are
grouped by the size of their pixel bounding box and every candidate pixel centre is
tested with barycentric coordinates at once; depth is interpolated linearly in screen
space (exact enough at this resolution). A keypoint is then

* ``VISIBLE`` (0),
* ``SELF_OCCLUDED`` (1): its own body's surface is more than ``self_margin`` in front,
* ``OCCLUDED`` (2): another person's surface is more than ``other_margin`` in front,
* ``OUTSIDE`` (3): behind the camera or outside the image.

Keypoints sit inside the body (joint centres are 5-15 cm under the skin), hence the
margins.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from closecap.cameras import Camera, project, world_to_camera

VISIBLE, SELF_OCCLUDED, OCCLUDED, OUTSIDE = 0, 1, 2, 3
_NEAR = 0.05  # metres: triangles with a vertex closer than this are dropped
_EPS = 1e-9  # barycentric slack: pixel centres exactly on a shared edge are covered
_SPLIT = 64  # triangles whose pixel box is wider than this are subdivided first


def _subdivide(tri: np.ndarray, max_size: float) -> np.ndarray:
    """Split triangles (T, 3, C: x, y, depth, attributes...) into 4 at edge midpoints until
    every pixel box is at most ``max_size`` wide."""
    done = []
    while len(tri):
        ext = tri[:, :, :2].max(1) - tri[:, :, :2].min(1)
        ok = ext.max(1) <= max_size
        done.append(tri[ok])
        t = tri[~ok]
        a, b, c = t[:, 0], t[:, 1], t[:, 2]
        ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
        tri = np.concatenate(
            [np.stack(x, 1) for x in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))]
        )
    return np.concatenate(done) if done else np.zeros((0, 3, tri.shape[2]))


def buffer_shape(cam: Camera, scale: float) -> tuple[int, int]:
    """(rows, cols) of a depth buffer of ``cam`` at ``scale``."""
    return max(1, int(round(cam.height * scale))), max(1, int(round(cam.width * scale)))


def _fragments(
    px: np.ndarray,
    z: np.ndarray,
    faces: np.ndarray,
    shape: tuple[int, int],
    attrs: np.ndarray | None = None,
):
    """Yield (flat pixel index (n,), depth (n,), attributes (n, A) or None) for every pixel
    centre covered by a triangle. Vectorised over triangles grouped by pixel-box size."""
    rows, cols = shape
    faces = np.asarray(faces)
    # per-corner contiguous arrays: reductions over the middle axis of (F, 3, 2) are slow
    a, b, c = (np.ascontiguousarray(px[faces[:, i]]) for i in range(3))  # (F, 2) each
    za, zb, zc = (z[faces[:, i]] for i in range(3))
    ok = (
        np.isfinite(a).all(1)
        & np.isfinite(b).all(1)
        & np.isfinite(c).all(1)
        & (np.nan_to_num(za, nan=-1.0) > _NEAR)
        & (np.nan_to_num(zb, nan=-1.0) > _NEAR)
        & (np.nan_to_num(zc, nan=-1.0) > _NEAR)
    )
    lo = np.ceil(np.minimum(np.minimum(a, b), c)).astype(np.int64)  # first pixel centre inside
    hi = np.floor(np.maximum(np.maximum(a, b), c)).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [cols - 1, rows - 1])
    ext = hi - lo + 1
    size = np.maximum(ext[:, 0], ext[:, 1])
    keep = np.nonzero(ok & (ext[:, 0] > 0) & (ext[:, 1] > 0))[0]
    a, b, c, lo, hi, size = a[keep], b[keep], c[keep], lo[keep], hi[keep], size[keep]
    tz = np.stack([za[keep], zb[keep], zc[keep]], 1)
    ta = None if attrs is None else np.stack([attrs[faces[keep, i]] for i in range(3)], 1)
    big = size > _SPLIT
    if big.any():
        # Large triangles: split at edge midpoints (depth and attributes are interpolated
        # linearly in screen space, so this is exact) to bound the candidate pixels.
        parts = [np.stack([a, b, c], 1), tz[..., None]] + ([] if ta is None else [ta])
        small = _subdivide(np.concatenate(parts, -1)[big], _SPLIT)
        n = len(small)
        yield from _fragments(
            small[:, :, :2].reshape(-1, 2),
            small[:, :, 2].reshape(-1),
            np.arange(3 * n).reshape(-1, 3),
            shape,
            None if ta is None else small[:, :, 3:].reshape(3 * n, -1),
        )
        keep_small = ~big
        a, b, c, lo, hi, size, tz = (x[keep_small] for x in (a, b, c, lo, hi, size, tz))
        ta = None if ta is None else ta[keep_small]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    nz = np.abs(area) > 1e-12
    prev = 0
    for s in (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, _SPLIT):
        if s <= prev:
            continue
        sel = np.nonzero(nz & (size > prev) & (size <= s))[0]
        prev = s
        if len(sel) == 0:
            continue
        # split so that one chunk holds at most ~4M candidate pixels
        step = max(1, 4_000_000 // (s * s))
        oy, ox = np.divmod(np.arange(s * s), s)
        for k in range(0, len(sel), step):
            t = sel[k : k + step]
            x = lo[t, 0:1] + ox[None]  # (T, s*s)
            y = lo[t, 1:2] + oy[None]
            inb = (x <= hi[t, 0:1]) & (y <= hi[t, 1:2])
            ax, ay = a[t, 0:1], a[t, 1:2]
            bx, by = b[t, 0:1], b[t, 1:2]
            cx, cy = c[t, 0:1], c[t, 1:2]
            ar = area[t][:, None]
            w0 = ((bx - x) * (cy - y) - (by - y) * (cx - x)) / ar
            w1 = ((cx - x) * (ay - y) - (cy - y) * (ax - x)) / ar
            w2 = 1.0 - w0 - w1
            inside = inb & (w0 >= -_EPS) & (w1 >= -_EPS) & (w2 >= -_EPS)
            if not inside.any():
                continue
            zz = w0 * tz[t, 0:1] + w1 * tz[t, 1:2] + w2 * tz[t, 2:3]
            att = None
            if ta is not None:
                ti = np.nonzero(inside)[0]
                att = (
                    w0[inside, None] * ta[t][ti, 0]
                    + w1[inside, None] * ta[t][ti, 1]
                    + w2[inside, None] * ta[t][ti, 2]
                )
            yield (y * cols + x)[inside], zz[inside], att


def rasterize_depth(
    px: np.ndarray, z: np.ndarray, faces: np.ndarray, shape: tuple[int, int]
) -> np.ndarray:
    """Z-buffer of a triangle mesh already projected to buffer pixels.

    px: (N, 2) buffer-pixel coordinates (pixel i covers [i - 0.5, i + 0.5]); z: (N,) depth
    in metres (NaN/ <= near: vertex unusable); faces: (F, 3). Returns (rows, cols) min depth,
    ``inf`` where no triangle covers a pixel centre.
    """
    depth = np.full(shape[0] * shape[1], np.inf)
    for idx, zz, _ in _fragments(px, z, faces, shape):
        np.minimum.at(depth, idx, zz)
    return depth.reshape(shape)


def rasterize_attributes(
    px: np.ndarray,
    z: np.ndarray,
    faces: np.ndarray,
    shape: tuple[int, int],
    attrs: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Z-buffered rendering of per-vertex attributes (N, A), interpolated in screen space.

    Returns depth (rows, cols) (inf = empty) and attributes (rows, cols, A) of the nearest
    surface (NaN where empty).
    """
    rows, cols = shape
    frags = list(_fragments(px, z, faces, shape, np.asarray(attrs, dtype=float)))
    depth = np.full(rows * cols, np.inf)
    out = np.full((rows * cols, attrs.shape[1]), np.nan)
    if frags:
        idx = np.concatenate([f[0] for f in frags])
        zz = np.concatenate([f[1] for f in frags])
        att = np.concatenate([f[2] for f in frags])
        order = np.lexsort((zz, idx))  # by pixel, nearest first
        first = np.unique(idx[order], return_index=True)[1]
        win = order[first]
        depth[idx[win]] = zz[win]
        out[idx[win]] = att[win]
    return depth.reshape(rows, cols), out.reshape(rows, cols, -1)


def depth_buffers(
    cam: Camera, people_vertices: Sequence[np.ndarray], faces: np.ndarray, scale: float = 0.25
) -> np.ndarray:
    """One depth buffer per person in one view; returns (P, rows, cols) metres (inf = empty)."""
    shape = buffer_shape(cam, scale)
    out = np.empty((len(people_vertices), *shape))
    sx = shape[1] / cam.width
    sy = shape[0] / cam.height
    for p, v in enumerate(people_vertices):
        z = world_to_camera(cam, v)[:, 2]
        uv = project(cam, v)
        # pixel centres: image pixel u covers [u - .5, u + .5]; buffer pixel j covers
        # image [j / s - .5, (j + 1) / s - .5]
        px = np.stack([(uv[:, 0] + 0.5) * sx - 0.5, (uv[:, 1] + 0.5) * sy - 0.5], -1)
        out[p] = rasterize_depth(px, z, faces, shape)
    return out


def keypoint_visibility(
    cam: Camera,
    keypoints: np.ndarray,
    buffers: np.ndarray,
    scale: float = 0.25,
    self_margin: float = 0.15,
    other_margin: float = 0.03,
) -> np.ndarray:
    """Visibility code of every keypoint of every person in one view.

    keypoints: (P, K, 3) world metres; buffers: (P, rows, cols) from :func:`depth_buffers`.
    Returns (P, K) int codes (module docstring). A keypoint is tested against the depth
    at its pixel and the 4-neighbours (the smallest of the five), to be robust to holes.
    """
    P, K = keypoints.shape[:2]
    rows, cols = buffers.shape[1:]
    z = world_to_camera(cam, keypoints)[..., 2]
    uv = project(cam, keypoints)
    code = np.full((P, K), VISIBLE, dtype=np.int8)
    outside = ~(
        np.isfinite(uv).all(-1)
        & (z > _NEAR)
        & (uv[..., 0] >= -0.5)
        & (uv[..., 0] <= cam.width - 0.5)
        & (uv[..., 1] >= -0.5)
        & (uv[..., 1] <= cam.height - 0.5)
    )
    uvs = np.nan_to_num(uv)
    jx = np.clip(np.round((uvs[..., 0] + 0.5) * cols / cam.width - 0.5), 0, cols - 1).astype(int)
    jy = np.clip(np.round((uvs[..., 1] + 0.5) * rows / cam.height - 0.5), 0, rows - 1).astype(int)
    offs = ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1))
    d = np.full((len(buffers), P, K), np.inf)
    for dx, dy in offs:
        xx = np.clip(jx + dx, 0, cols - 1)
        yy = np.clip(jy + dy, 0, rows - 1)
        d = np.minimum(d, buffers[:, yy, xx])  # (P_buf, P, K)
    for p in range(P):
        others = [q for q in range(len(buffers)) if q != p]
        if others:
            occ = (d[others, p] < z[p][None] - other_margin).any(0)
            code[p][occ] = OCCLUDED
        if p < len(buffers):
            selfocc = (d[p, p] < z[p] - self_margin) & (code[p] == VISIBLE)
            code[p][selfocc] = SELF_OCCLUDED
    code[outside] = OUTSIDE
    return code


# ----------------------------------------------------------------- skeleton-only scenes

# Capsules over COCO23 keypoints: (a, b, radius m); a == b is a sphere. "mid" rows use
# the midpoints of shoulders (-1) and hips (-2), ears (-3).
_CAPSULES: tuple[tuple[int, int, float], ...] = (
    (5, 7, 0.06),
    (7, 9, 0.05),
    (6, 8, 0.06),
    (8, 10, 0.05),  # arms
    (11, 13, 0.08),
    (13, 15, 0.06),
    (12, 14, 0.08),
    (14, 16, 0.06),  # legs
    (-1, -2, 0.14),
    (5, 11, 0.08),
    (6, 12, 0.08),  # torso
    (0, -3, 0.10),  # head
)


def _capsule_points(kp: np.ndarray) -> np.ndarray:
    """(P, K + 3, 3) keypoints followed by mid shoulders, mid hips, mid ears."""
    mids = np.stack(
        [0.5 * (kp[:, 5] + kp[:, 6]), 0.5 * (kp[:, 11] + kp[:, 12]), 0.5 * (kp[:, 3] + kp[:, 4])], 1
    )
    return np.concatenate([kp, mids[:, ::-1]], 1)  # index -1 = shoulders, -2 hips, -3 ears


def segment_distance(p0, p1, q0, q1) -> tuple[np.ndarray, np.ndarray]:
    """Closest distance between segments p0-p1 and q0-q1 (broadcast, (..., 3)) and the
    parameter s in [0, 1] of the closest point on p (Ericson 5.1.9)."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = np.einsum("...i,...i", d1, d1)
    e = np.einsum("...i,...i", d2, d2)
    f = np.einsum("...i,...i", d2, r)
    c = np.einsum("...i,...i", d1, r)
    b = np.einsum("...i,...i", d1, d2)
    denom = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > 1e-12, np.clip((b * f - c * e) / denom, 0, 1), 0.0)
        t = np.where(e > 1e-12, (b * s + f) / e, 0.0)
        s = np.where(t < 0, np.clip(-c / np.maximum(a, 1e-12), 0, 1), s)
        s = np.where(t > 1, np.clip((b - c) / np.maximum(a, 1e-12), 0, 1), s)
    t = np.clip(t, 0, 1)
    closest = (p0 + d1 * s[..., None]) - (q0 + d2 * t[..., None])
    return np.linalg.norm(closest, axis=-1), s


def capsule_visibility(
    cam: Camera, keypoints: np.ndarray, other_margin: float = 0.03
) -> np.ndarray:
    """Visibility codes (P, K) from capsules around other people's skeletons (no meshes).

    keypoints: (P, K>=17, 3) world metres, NaN rows = missing. A keypoint is OCCLUDED when
    the segment from the camera centre to it passes through another person's capsule
    (:data:`_CAPSULES`) more than ``other_margin`` before reaching it; OUTSIDE when it
    projects outside the image or is missing. Self-occlusion is not modelled.
    """
    P, K = keypoints.shape[:2]
    code = keypoint_visibility(cam, np.nan_to_num(keypoints, nan=1e6), np.full((0, 1, 1), np.inf))
    code[~np.isfinite(keypoints).all(-1)] = OUTSIDE
    if P < 2:
        return code
    pts = _capsule_points(np.nan_to_num(keypoints, nan=1e6))
    a = pts[:, [c[0] for c in _CAPSULES]]  # (P, C, 3)
    b = pts[:, [c[1] for c in _CAPSULES]]
    rad = np.array([c[2] for c in _CAPSULES])
    ok = np.isfinite(keypoints).all(-1)
    okc = np.stack(
        [ok[:, c[0]] if c[0] >= 0 else ok[:, [5, 6, 11, 12, 3, 4]].all(1) for c in _CAPSULES], 1
    ) & np.stack(
        [ok[:, c[1]] if c[1] >= 0 else ok[:, [5, 6, 11, 12, 3, 4]].all(1) for c in _CAPSULES], 1
    )
    C = cam.center
    for p in range(P):
        X = np.nan_to_num(keypoints[p], nan=0.0)  # (K, 3)
        length = np.linalg.norm(X - C, axis=-1)
        for q in range(P):
            if q == p:
                continue
            dist, s = segment_distance(C[None, None], X[:, None], a[q][None], b[q][None])
            hit = (dist < rad[None]) & (s * length[:, None] < length[:, None] - other_margin)
            hit &= okc[q][None]
            occ = hit.any(1) & (code[p] != OUTSIDE)
            code[p][occ] = OCCLUDED
    return code
