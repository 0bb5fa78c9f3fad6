"""Cross-view association from camera geometry alone (our default mode).

Pieces, each a pure array function:

The camera constants (fundamental matrices of every view pair, focal lengths,
projection) come from the :class:`closecap.cameras.Rig`, built once per calibration.

* :func:`flatten_detections` - one frame's detections stacked, undistorted and
  normalized once.
* :func:`epipolar_costs` - the robust, confidence-weighted mean symmetric
  epipolar distance between every pair of detections of one frame, in one
  batched NumPy expression (no Python loop over pairs).
* :func:`reprojection_costs` - distance between projected 3D skeletons and
  detections (the "3D consistency" term).
* :func:`cluster_detections` - greedy average-linkage clustering of detections
  into people under the one-detection-per-view constraint. Clusters are
  equivalence classes, so the multi-view matching is cycle-consistent by
  construction (unlike chaining pairwise matches), and clusters may be seeded
  with the detections already explained by existing tracks.

Normalised distances are pixels divided by the focal length (see
:mod:`closecap.track.config`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from closecap.cameras import Rig
from closecap.cameras.triangulation import as_complex
from closecap.keypoints import COCO23_FLIP

# A left/right swap is taken only when it lowers a cost clearly: on degenerate view
# pairs (a baseline through the person) both pairings fit equally well.
FLIP_MARGIN = 0.75


@dataclass(frozen=True)
class FlatDetections:
    """All detections of one frame stacked into arrays.

    keypoints: (N, K, 3) distorted pixels and confidence (confidence zeroed
        below the configured minimum).
    undistorted: (N, K, 2) ideal pixels.
    normalized: (N, K, 2) undistorted normalized camera coordinates.
    view: (N,) view index. index: (N,) index within ``FrameDetections.views[v]``.
    """

    keypoints: np.ndarray
    undistorted: np.ndarray
    view: np.ndarray
    index: np.ndarray
    normalized: np.ndarray

    @property
    def n(self) -> int:
        return len(self.view)

    @cached_property
    def view_blocks(self) -> tuple[np.ndarray, np.ndarray]:
        """The views that have detections (Vn,) and the (Vn, N) bool of which detection
        is in which of them (for per-view assignments), computed once per frame."""
        return view_blocks(self.view)

    @cached_property
    def pairings(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-detection terms of :func:`reprojection_costs`, computed once per frame:
        normalized coordinates as complex numbers (N, 2, K), and confidences followed by
        their nonzero mask as floats (N, 2, 2, K); index 1 of the second axis is the
        left/right-swapped keypoint order."""
        perm = _pairings(self.keypoints.shape[1], True)
        cdnz = np.empty((self.n, 2, 2, self.keypoints.shape[1]))
        cd = cdnz[:, :, 0]
        cd[...] = self.keypoints[:, perm, 2]
        np.not_equal(cd, 0, out=cdnz[:, :, 1])
        return as_complex(self.normalized)[:, perm], cdnz


def view_blocks(view: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct views (Vn,) of ``view`` (N,) and the (Vn, N) bool of membership."""
    views = np.flatnonzero(np.bincount(view))
    return views, view == views[:, None]


def flatten_detections(views, rig: Rig, min_conf: float, num_keypoints: int = 23) -> FlatDetections:
    """Stack ``FrameDetections.views`` into a :class:`FlatDetections`."""
    kps, vids, idxs = [], [], []
    for v, people in enumerate(views):
        for i, p in enumerate(people):
            kps.append(p.keypoints)
            vids.append(v)
            idxs.append(i)
    if not kps:
        e = np.zeros((0, num_keypoints, 3))
        z = np.zeros(0, dtype=int)
        return FlatDetections(e, e[..., :2], z, z, e[..., :2])
    vid = np.array(vids)
    idx = np.array(idxs)
    try:  # one call when every person has the same keypoint array shape (the usual case)
        kp = np.array(kps, dtype=float)
    except ValueError:  # ragged
        kp = None
    if kp is not None and kp.ndim == 3 and kp.shape[1] >= num_keypoints:
        kp = kp[:, :num_keypoints]
    else:
        kp = np.stack([np.asarray(k, dtype=float)[:num_keypoints] for k in kps])
    c = kp[..., 2]
    if np.isfinite(kp.sum()):  # the usual case: one check instead of three masks
        kp[..., 2] = np.where(c >= min_conf, c, 0.0)
    else:
        kp[..., 2] = np.where((c >= min_conf) & np.isfinite(kp[..., :2]).all(-1), c, 0.0)
        kp[..., :2] = np.nan_to_num(kp[..., :2])
    und = rig.undistort(kp[..., :2], vid) if rig.distorted.size else kp[..., :2]
    return FlatDetections(kp, und, vid, idx, rig.normalize(und, vid, distorted=False))


def epipolar_costs(
    det: FlatDetections,
    rig: Rig,
    clip: float,
    min_shared: int,
    flips: bool = True,
    rows: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Robust mean symmetric epipolar distance between all detection pairs.

    Returns the (N, N) normalised distances, +inf for pairs in the same view or
    sharing fewer than ``min_shared`` confident keypoints, and an (N, N) bool
    that is True where the pair agrees better with one detection's left and
    right sides swapped (2D detectors often swap them on people seen from
    behind); the distance is then that of the swapped pairing. Each keypoint's
    distance is clipped at ``clip`` and weighted by the product of the two
    confidences. ``rows``: compute only the pairs involving these detections
    (the others are +inf), e.g. the detections no track explains.
    """
    n = det.n
    cost_full = np.full((n, n), np.inf)
    flip_full = np.zeros((n, n), dtype=bool)
    rows = np.arange(n) if rows is None else np.asarray(rows, dtype=int)
    if n == 0 or len(rows) == 0:
        return cost_full, flip_full
    K = det.keypoints.shape[1]
    xt = np.ones((n, 3, K))  # homogeneous undistorted pixels, (N, 3, K)
    xt[:, :2] = det.undistorted.transpose(0, 2, 1)
    xr = xt[rows]
    vr = det.view[rows]

    def lines_and_scale(x, src_views, dst_views):
        # epipolar lines (S, D, 3, K) in views ``dst_views`` (D,) of the keypoints x (S, 3, K)
        # seen in ``src_views`` (S,): one batched product with the pairs' F only;
        # and 1 / (line norm * focal)
        lines = rig.F[src_views[:, None], dst_views] @ x[:, None]
        den = np.sqrt(lines[:, :, 0] ** 2 + lines[:, :, 1] ** 2)
        return lines, 1.0 / (np.maximum(den, 1e-12) * rig.focal[dst_views][:, None])

    l_rn, s_rn = lines_and_scale(xr, vr, det.view)  # rows' lines in every detection's view
    if len(rows) == n:
        l_nr, s_nr = l_rn, s_rn
    else:
        l_nr, s_nr = lines_and_scale(xt, det.view, vr)  # every detection's lines in the rows'
    c = det.keypoints[..., 2]
    cr = c[rows]
    bad = vr[:, None] == det.view[None, :]

    # both pairings at once: row r's keypoint k with m's keypoint perm_s[k], s = plain and
    # (with flips) left/right swapped. d_rn[r, m, s, k] is the distance of m's keypoint
    # perm_s[k] to the line of r's keypoint k (in m's image), d_nr[m, r, s, j] that of r's
    # keypoint perm_s[j] to the line of m's keypoint j. Permuting the small point arrays
    # (not the lines) keeps one pass over the lines.
    perms = _pairings(K, flips)  # (S, K)
    d_rn = np.abs((l_rn[:, :, :, None] * xt[None, :, :, perms]).sum(2)) * s_rn[:, :, None]
    d_nr = np.abs((l_nr[:, :, :, None] * xr[None, :, :, perms]).sum(2)) * s_nr[:, :, None]
    d_nr = d_nr.transpose(1, 0, 2, 3)[:, :, np.arange(len(perms))[:, None], perms]
    d = np.minimum(0.5 * (d_rn + d_nr), clip)  # (R, N, S, K)
    w = cr[:, None, None, :] * c[:, perms][None]
    shared = (w != 0).sum(-1)
    cost = (w * d).sum(-1) / np.maximum(w.sum(-1), 1e-12)  # (R, N, S)
    cost[(shared < min_shared) | bad[..., None]] = np.inf
    flipped = np.zeros(cost.shape[:2], dtype=bool)
    if flips:
        flipped = cost[..., 1] < FLIP_MARGIN * cost[..., 0]
        cost = np.where(flipped, cost[..., 1], cost[..., 0])
    else:
        cost = cost[..., 0]
    cost_full[rows] = cost
    cost_full[:, rows] = cost.T
    flip_full[rows] = flipped
    flip_full[:, rows] = flipped.T
    return cost_full, flip_full


def _pairings(K: int, flips: bool) -> np.ndarray:
    """(S, K) keypoint orders compared: plain, and left/right swapped when ``flips``."""
    key = (K, flips)
    if key not in _PAIRINGS:
        perms = [np.arange(K)] + ([np.asarray(COCO23_FLIP[:K])] if flips else [])
        _PAIRINGS[key] = np.stack(perms)
    return _PAIRINGS[key]


_PAIRINGS: dict[tuple[int, bool], np.ndarray] = {}


def reprojection_costs(
    points3d: np.ndarray,
    det: FlatDetections,
    rig: Rig,
    clip: float,
    min_shared: int,
    flips: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Robust mean distance between projected skeletons and detections.

    points3d: (P, K, 4) world metres + confidence (0 = missing).
    Returns (P, N) normalised distances, measured between undistorted
    normalized coordinates (no distortion model needed: the detections were
    undistorted once), +inf where fewer than ``min_shared`` keypoints are
    shared; and (P, N) bool, True where the detection fits better with its
    left and right sides swapped (the distance is then the swapped one).
    Each keypoint's distance is clipped at ``clip`` and weighted by the product
    of the two confidences.
    """
    P, K = points3d.shape[:2]
    N = det.n
    if P == 0 or N == 0:
        return np.full((P, N), np.inf), np.zeros((P, N), dtype=bool)
    V = len(rig)
    c3 = points3d[..., 3]  # (P, K)
    xyz = np.where(c3[..., None] > 0, points3d[..., :3], 0.0).reshape(P * K, 3)
    # camera coordinates (3, V, P K) in one product, then complex projections (V, P, K)
    Xc = (rig.P_cat[:3].T @ xyz.T + rig.P_cat[3][:, None]).reshape(3, V, P * K)
    z = Xc[2]
    zz = np.where(z > 1e-6, z, np.nan)  # NaN behind the camera
    proj = np.empty((V, P * K), dtype=np.complex128)
    np.divide(Xc[0], zz, out=proj.real)
    np.divide(Xc[1], zz, out=proj.imag)
    pv = proj.reshape(V, P, K)[det.view]  # (N, P, K)
    # plain and left/right-swapped pairings in one pass: (N, S, P, K), S = 1 or 2
    xc, cdnz = det.pairings  # (N, 2, K), (N, 2, 2, K)
    if not flips:
        xc, cdnz = xc[:, :1], cdnz[:, :1]
    S = xc.shape[1]
    err = np.abs(xc[:, :, None] - pv[:, None])
    np.fmin(err, clip, out=err)  # NaN (behind the camera) -> clip too
    err *= c3
    # confidence-weighted sums over the keypoints as matrix products: the numerator, and
    # in one product both the weight sums and the shared keypoint counts
    num = (err @ cdnz[:, :, 0, :, None])[..., 0]  # (N, S, P)
    sums = (cdnz.reshape(N * 2 * S, K) @ np.concatenate([c3, c3 != 0]).T).reshape(N, 2 * S, 2 * P)
    den = sums[:, 0::2, :P]
    shared = sums[:, 1::2, P:]
    cost = np.where(shared >= min_shared, num / np.maximum(den, 1e-12), np.inf)
    cost = cost.transpose(1, 2, 0)  # (S, P, N)
    if not flips:
        return cost[0], np.zeros(cost.shape[1:], dtype=bool)
    flipped = cost[1] < FLIP_MARGIN * cost[0]
    return np.where(flipped, cost[1], cost[0]), flipped


def oriented(det: FlatDetections, flip: np.ndarray) -> FlatDetections:
    """The detections with left and right swapped where ``flip`` (N,) is True."""
    if not flip.any():
        return det
    perm = np.asarray(COCO23_FLIP[: det.keypoints.shape[1]])

    def sw(a):
        return np.where(flip[:, None, None], a[:, perm], a)

    return FlatDetections(
        sw(det.keypoints), sw(det.undistorted), det.view, det.index, sw(det.normalized)
    )


# Left/right keypoint pairs of COCO-17 a detector swaps one at a time (the wrists of
# crossed or joined hands, an ankle pair mid-stride): (left, right) indices.
LR_PAIRS = tuple((i, COCO23_FLIP[i]) for i in range(17) if COCO23_FLIP[i] > i)


def swap_pairs(
    det: FlatDetections,
    owner: np.ndarray,
    members: np.ndarray,
    X: np.ndarray,
    rig: Rig,
    min_px: float = 15.0,
    margin: float = 0.5,
) -> FlatDetections:
    """The detections with single left/right pairs (:data:`LR_PAIRS`) swapped where the
    swap clearly fits their person's skeleton better.

    owner, members: (M,) skeleton index and flat detection index of each member; X:
    (P, K, 4) the skeletons (quality 0: not triangulated). A pair of member m is swapped
    when both keypoints and both 3D points exist, the summed ideal-pixel distance of the
    pair to the skeleton's projection exceeds ``min_px`` per keypoint, and the swapped
    pair's is below ``margin`` times it. Returns ``det`` itself when nothing is swapped.
    """
    if not len(members):
        return det
    K = det.keypoints.shape[1]
    pairs = np.array([p for p in LR_PAIRS if p[1] < K], dtype=int).reshape(-1, 2)
    if not len(pairs):
        return det
    proj = rig.project(X[..., :3], distorted=False)  # (P, V, K, 2)
    p = proj[owner, det.view[members]]  # (M, K, 2)
    x = det.undistorted[members]
    ok = (det.keypoints[members][:, :, 2] > 0) & (X[owner][:, :, 3] > 0) & np.isfinite(p).all(-1)
    left, right = pairs[:, 0], pairs[:, 1]

    def dist(a, b):
        return np.linalg.norm(x[:, a] - p[:, b], axis=-1)  # (M, pairs)

    same = dist(left, left) + dist(right, right)
    swapped = dist(left, right) + dist(right, left)
    swap = ok[:, left] & ok[:, right] & (same > 2 * min_px) & (swapped < margin * same)
    if not swap.any():
        return det
    perm = np.tile(np.arange(K), (len(members), 1))
    rows, cols = np.nonzero(swap)
    perm[rows, left[cols]] = right[cols]
    perm[rows, right[cols]] = left[cols]

    def sw(a):
        out = a.copy()
        out[members] = np.take_along_axis(a[members], perm[:, :, None], axis=1)
        return out

    return FlatDetections(
        sw(det.keypoints), sw(det.undistorted), det.view, det.index, sw(det.normalized)
    )


def cluster_detections(
    cost: np.ndarray,
    view: np.ndarray,
    gate: float,
    seeds: list[list[int]] | None = None,
    max_gate: float | None = None,
) -> list[list[int]]:
    """Greedy average-linkage clustering under one detection per view.

    cost: (N, N) symmetric pair costs (+inf = incompatible); view: (N,).
    seeds: initial clusters (e.g. detections explained by existing tracks);
        two seeded clusters are never merged with each other.
    Two clusters merge while the mean cost over their member pairs is below
    ``gate``, their views are disjoint and no member pair exceeds ``max_gate``
    (default ``3 * gate``; limits chaining). Returns the clusters (lists of
    detection indices), seeded clusters first and in seed order.
    """
    n = len(view)
    max_gate = 3.0 * gate if max_gate is None else max_gate
    seeds = [list(s) for s in (seeds or []) if s]
    used = {i for s in seeds for i in s}
    members = seeds + [[i] for i in range(n) if i not in used]
    m = len(members)
    if m == 0:
        return []
    if len(members) == len(seeds):  # every detection is explained already
        return members
    # a merge needs a mean pair cost below the gate, so some pair with an unseeded
    # detection below it: without one, nothing merges
    free = np.array([i for i in range(n) if i not in used], dtype=int)
    if not (cost[free] < gate).any():
        return members
    V = int(view.max()) + 1 if n else 0
    onehot = np.zeros((m, n))
    for ci, mem in enumerate(members):
        onehot[ci, mem] = 1.0
    finite = np.isfinite(cost)
    c0 = np.where(finite, cost, 0.0)
    big_pair = ((cost > max_gate) | ~finite).astype(float)
    np.fill_diagonal(big_pair, 0.0)
    S = onehot @ c0 @ onehot.T  # sum of pair costs between clusters
    size = onehot.sum(1)
    C = np.outer(size, size)  # pair counts (|a| * |b|)
    B = onehot @ big_pair @ onehot.T  # pairs over max_gate or incompatible
    vmask = np.zeros((m, V), dtype=bool)
    for ci, mem in enumerate(members):
        vmask[ci, view[mem]] = True
    seeded = np.zeros(m, dtype=bool)
    seeded[: len(seeds)] = True
    alive = np.ones(m, dtype=bool)
    while True:
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = S / C
        ok = (B == 0) & ~(vmask.astype(int) @ vmask.T.astype(int)).astype(bool)
        ok &= alive[:, None] & alive[None, :]
        ok &= ~(seeded[:, None] & seeded[None, :])
        np.fill_diagonal(ok, False)
        mean = np.where(ok, mean, np.inf)
        a, b = np.unravel_index(np.argmin(mean), mean.shape)
        if not mean[a, b] < gate:
            break
        if seeded[b] and not seeded[a]:
            a, b = b, a
        members[a] = members[a] + members[b]
        for M in (S, C, B):
            M[a, :] += M[b, :]
            M[:, a] += M[:, b]
        vmask[a] |= vmask[b]
        alive[b] = False
    out = [members[i] for i in range(m) if alive[i]]
    return out
