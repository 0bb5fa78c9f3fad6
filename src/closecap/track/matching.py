"""Cross-view evidence for the paper's spatial tracking (Eq. 5-7) on wide baselines.

Eq. 5-7 compare two person boxes of different views by the share of one box's
image features that are matched into the other. The paper matched with
DeepMatching; this module offers the measured alternatives behind one interface
(:class:`CrossViewEvidence`, built once per frame):

* ``"parts"`` (the paper mode's default): **body-part colour samples, guided by the
  epipolar geometry**. Every detection gets a fixed set of sample points on its
  skeleton (a 3x3 grid on the torso, two or three points on each upper and lower
  limb; :data:`SAMPLES`), each described by the mean CIE Lab colour and the
  lightness spread of a patch around it (radius ``radius_frac`` x the person's
  height). These are the box's "features" ``m_i``. Sample ``i`` of a person in
  view v is matched into a person of view k when the same sample there has a
  colour within ``colour_threshold`` (Lab units, lightness weighted by one half)
  and, with a calibration, the two sample positions are within ``band``
  (normalised units: pixels / focal) of each other's epipolar lines. Both
  pairings of the left and right sides are tried (a detector swaps them on a
  person seen from behind) and the better one counts.
* ``"sift"``, ``"asift"`` (affine-simulated SIFT, :class:`cv2.AffineFeature`) and
  ``"orb"``: keypoint features detected inside the person boxes, matched once per
  view pair (Lowe's ratio test for SIFT/ASIFT, cross-check for ORB), optionally
  kept only within ``band`` of their epipolar lines.

Either way :meth:`CrossViewEvidence.counts` gives, for a view pair (a, b), the
matched evidence between every detection of a and every detection of b together
with the evidence of each detection: Eq. 5 ``Bd`` divides by the second box's,
Eq. 6-7 by the first box's (:meth:`CrossViewEvidence.ratio`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from closecap import cameras as camlib
from closecap.cameras.epipolar import symmetric_distance
from closecap.keypoints import COCO23_FLIP
from closecap.track import orb

MATCHERS = ("parts", "sift", "asift", "orb")

# COCO23 indices
_LS, _RS, _LE, _RE, _LW, _RW, _LH, _RH, _LK, _RK, _LA, _RA = (
    5,
    6,
    7,
    8,
    9,
    10,
    11,
    12,
    13,
    14,
    15,
    16,
)


def _sample_weights(num_keypoints: int = 23) -> np.ndarray:
    """(S, K) convex weights: each sample point is a fixed blend of keypoints."""
    rows = []

    def add(weights: dict[int, float]) -> None:
        w = np.zeros(num_keypoints)
        for k, x in weights.items():
            w[k] += x
        rows.append(w)

    for s in (0.2, 0.5, 0.8):  # torso grid: shoulders (s=0) to hips (s=1)
        for u in (0.25, 0.5, 0.75):  # left (u=0) to right (u=1)
            add(
                {
                    _LS: (1 - s) * (1 - u),
                    _RS: (1 - s) * u,
                    _LH: s * (1 - u),
                    _RH: s * u,
                }
            )
    limbs = [
        ((_LS, _LE), (0.35, 0.7)),  # upper arms
        ((_RS, _RE), (0.35, 0.7)),
        ((_LE, _LW), (0.3, 0.65)),  # forearms
        ((_RE, _RW), (0.3, 0.65)),
        ((_LH, _LK), (0.25, 0.5, 0.75)),  # thighs
        ((_RH, _RK), (0.25, 0.5, 0.75)),
        ((_LK, _LA), (0.3, 0.6)),  # shins
        ((_RK, _RA), (0.3, 0.6)),
    ]
    for (i, j), ts in limbs:
        for t in ts:
            add({i: 1 - t, j: t})
    return np.array(rows)


SAMPLES = _sample_weights()  # (S, 23)


def _mirror_index(weights: np.ndarray) -> np.ndarray:
    """(S,) index of each sample's mirror image (left and right keypoints swapped)."""
    flipped = weights[:, list(COCO23_FLIP)]
    d = np.abs(flipped[:, None, :] - weights[None, :, :]).sum(-1)
    out = d.argmin(1)
    assert np.allclose(d[np.arange(len(out)), out], 0.0)
    return out


SAMPLE_MIRROR = _mirror_index(SAMPLES)


@dataclass(frozen=True)
class PartSamples:
    """Body-part samples of one view's detections.

    points: (D, S, 2) ideal (undistorted) pixels; valid: (D, S) bool (all the
    sample's keypoints confident and the point inside the image); desc: (D, S, 4)
    Lab mean (L*0.5, a, b) and lightness spread of the patch.
    """

    points: np.ndarray
    valid: np.ndarray
    desc: np.ndarray


def part_samples(
    image: np.ndarray | None,
    keypoints: np.ndarray,
    radius_frac: float = 0.03,
    scale: float = 0.5,
    min_conf: float = 0.1,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample positions (D, S, 2) in pixels, validity (D, S) and descriptors (D, S, 4).

    image: (H, W, 3) BGR uint8 (None: nothing valid); keypoints: (D, K, 3) pixels +
    confidence. Patches are averaged on the image resized by ``scale`` (only the
    people's crops are converted), with integral images.
    """
    kp = np.asarray(keypoints, dtype=float)
    D = len(kp)
    W = SAMPLES[:, : kp.shape[1]] if D else SAMPLES
    S = len(SAMPLES)
    pts = np.einsum("sk,dkc->dsc", W, kp[..., :2]) if D else np.zeros((0, S, 2))
    conf: np.ndarray = kp[..., 2] >= min_conf if D else np.zeros((0, W.shape[1]), bool)
    need = W > 0
    valid = np.asarray((conf[:, None, :] | ~need[None]).all(-1)) if D else np.zeros((0, S), bool)
    desc = np.zeros((D, S, 4))
    if image is None or D == 0:
        return pts, np.zeros_like(valid), desc
    h, w = image.shape[:2]
    for d in range(D):
        ok = valid[d]
        if not ok.any():
            continue
        good = kp[d, :, 2] >= min_conf
        xy = kp[d, good, :2]
        height = max(np.ptp(xy[:, 1]), np.ptp(xy[:, 0]), 8.0)
        r = max(1, round(radius_frac * height * scale))
        lo = np.floor(pts[d, ok].min(0) * scale).astype(int) - r - 1
        hi = np.ceil(pts[d, ok].max(0) * scale).astype(int) + r + 2
        sw, sh = round(w * scale), round(h * scale)
        lo = np.clip(lo, 0, [sw, sh])
        hi = np.clip(hi, 0, [sw, sh])
        if (hi - lo).min() < 2:
            valid[d] = False
            continue
        # the crop of the resized image: resize only the crop's region
        x0, y0 = (lo / scale).astype(int)
        x1, y1 = np.minimum(np.ceil(hi / scale).astype(int), [w, h])
        crop = image[y0:y1, x0:x1]
        size = (max(1, round((x1 - x0) * scale)), max(1, round((y1 - y0) * scale)))
        crop = cv2.resize(crop, size, interpolation=cv2.INTER_AREA) if scale != 1 else crop
        lab = np.asarray(
            cv2.cvtColor(crop.astype(np.float32) / 255.0, cv2.COLOR_BGR2Lab), dtype=np.float32
        )
        lab[..., 0] *= 0.5
        ii = cv2.integral(lab)  # (h+1, w+1, 3)
        ii2 = cv2.integral(np.ascontiguousarray(lab[..., 0] ** 2))
        c = np.rint((pts[d] - [x0, y0]) * scale).astype(int)
        inside = (c >= 0).all(-1) & (c[:, 0] < size[0]) & (c[:, 1] < size[1])
        valid[d] &= inside
        ax = np.clip(c[:, 0] - r, 0, size[0])
        bx = np.clip(c[:, 0] + r + 1, 0, size[0])
        ay = np.clip(c[:, 1] - r, 0, size[1])
        by = np.clip(c[:, 1] + r + 1, 0, size[1])
        area = np.maximum((bx - ax) * (by - ay), 1)[:, None]
        s1 = (ii[by, bx] - ii[ay, bx] - ii[by, ax] + ii[ay, ax]) / area
        s2 = (ii2[by, bx] - ii2[ay, bx] - ii2[by, ax] + ii2[ay, ax]) / area[:, 0]
        desc[d, :, :3] = s1
        desc[d, :, 3] = np.sqrt(np.maximum(s2 - s1[:, 0] ** 2, 0.0))
    return pts, valid, desc


def _part_counts(
    sa: PartSamples, sb: PartSamples, F: np.ndarray | None, band_px: np.ndarray | None, tau: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Matched samples (A, B) of every detection pair, the samples both have (A, B), and
    whether the best pairing swaps the left and right sides of b's detection (A, B).

    F: fundamental matrix of the ideal pixels, a -> b (None: no epipolar gate);
    band_px: (2,) the band in pixels of view a and view b.
    """
    A, B = len(sa.points), len(sb.points)
    if A == 0 or B == 0:
        return np.zeros((A, B)), np.zeros((A, B)), np.zeros((A, B), bool)
    best: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
    for perm in (np.arange(len(SAMPLES)), SAMPLE_MIRROR):
        pb, vb, db = sb.points[:, perm], sb.valid[:, perm], sb.desc[:, perm]
        both = sa.valid[:, None] & vb[None]  # (A, B, S) samples seen in both
        dd = sa.desc[:, None] - db[None]  # (A, B, S, 4)
        dcol = np.sqrt((dd[..., :3] ** 2).sum(-1) + (0.5 * dd[..., 3]) ** 2)
        ok = both & (dcol < tau)
        if F is not None:
            assert band_px is not None  # given with F
            ha = np.concatenate([sa.points, np.ones(sa.points.shape[:-1] + (1,))], -1)
            hb = np.concatenate([pb, np.ones(pb.shape[:-1] + (1,))], -1)
            la = ha @ F.T  # (A, S, 3) lines in b
            lb = hb @ F  # (B, S, 3) lines in a
            num = np.abs(np.einsum("asc,bsc->abs", la, hb))
            dist_b = num / np.maximum(np.hypot(la[..., 0], la[..., 1])[:, None], 1e-12)
            dist_a = num / np.maximum(np.hypot(lb[..., 0], lb[..., 1])[None], 1e-12)
            ok &= (dist_a < band_px[0]) & (dist_b < band_px[1])
        m, n = ok.sum(-1).astype(float), both.sum(-1).astype(float)
        r = np.divide(m, n, out=np.zeros_like(m), where=n > 0)
        if best is None:
            best = (m, n, r, np.zeros((A, B), bool))
        else:
            flip = r > best[2]
            best = (
                np.where(flip, m, best[0]),
                np.where(flip, n, best[1]),
                np.where(flip, r, best[2]),
                flip,
            )
    assert best is not None  # the loop ran at least once (both pairings)
    return best[0], best[1], best[3]


class CrossViewEvidence:
    """One frame's cross-view evidence between the detections of every view pair.

    Built by :func:`frame_evidence`; pairs are computed lazily and cached.
    """

    min_evidence = 1

    def __init__(self, n_views: int):
        self.V = n_views
        self._cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def _compute(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError

    def counts(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Matched evidence (A, B) between the detections of views a and b, and the
        evidence (A, B) of a's and of b's detection that the pair counts over."""
        if (a, b) not in self._cache:
            if (b, a) in self._cache:
                m, na, nb = self._cache[(b, a)]
                self._cache[(a, b)] = (m.T, nb.T, na.T)
            else:
                self._cache[(a, b)] = self._compute(a, b)
        return self._cache[(a, b)]

    def ratio(self, a: int, b: int, per: str = "a") -> np.ndarray:
        """(A, B) matched evidence over that of the detection in view a (``per="a"``,
        Eq. 6-7) or in view b (``per="b"``, Eq. 5 ``Bd`` with B1 in a, B2 in b).

        NaN where the pair has less than ``min_evidence`` to count over (no evidence:
        e.g. a person seen from the side, with the samples' keypoints hidden).
        """
        m, na, nb = self.counts(a, b)
        den = na if per == "a" else nb
        out = np.full(m.shape, np.nan)
        np.divide(m, den, out=out, where=den >= max(self.min_evidence, 1))
        return out


class PartEvidence(CrossViewEvidence):
    """Body-part colour samples compared across views (see the module docstring)."""

    min_evidence = 4  # samples

    def __init__(self, samples: list[PartSamples], F, band_px, tau: float):
        super().__init__(len(samples))
        self.samples = samples
        self.F = F
        self.band_px = band_px
        self.tau = tau

    def _compute(self, a: int, b: int):
        F = None if self.F is None else self.F[a][b]
        band = None if self.band_px is None else self.band_px[[a, b]]
        m, n, _ = _part_counts(self.samples[a], self.samples[b], F, band, self.tau)
        return m, n, n


class FeatureEvidence(CrossViewEvidence):
    """Keypoint features (SIFT, ASIFT, ORB) inside the person boxes, matched per view pair."""

    def __init__(self, feats, boxes, ratio_test, F, band_px, und):
        super().__init__(len(feats))
        self.feats = feats
        self.boxes = boxes
        self.ratio_test = ratio_test
        self.F = F
        self.band_px = band_px
        self.und = und

    def _compute(self, a: int, b: int):
        fa, fb = self.feats[a], self.feats[b]
        m = orb.match_features(fa, fb, self.ratio_test)
        if self.F is not None and len(m):
            d = symmetric_distance(self.F[a][b], self.und[a][m[:, 0]], self.und[b][m[:, 1]])
            m = m[d < 0.5 * (self.band_px[a] + self.band_px[b])]
        in_a = orb.points_in_boxes(fa.points, self.boxes[a])
        in_b = orb.points_in_boxes(fb.points, self.boxes[b])
        c = orb.pair_counts(in_a, in_b, m)
        na = np.broadcast_to(in_a.sum(-1).astype(float)[:, None], c.shape)
        nb = np.broadcast_to(in_b.sum(-1).astype(float)[None, :], c.shape)
        return c, na, nb


def fundamental_matrices(cams) -> list[list[np.ndarray | None]]:
    """F[a][b] (3, 3) for ideal pixels of every camera pair (None on the diagonal)."""
    V = len(cams)
    return [
        [None if a == b else camlib.fundamental_matrix(cams[a], cams[b]) for b in range(V)]
        for a in range(V)
    ]


def frame_evidence(
    matcher: str,
    images: list[np.ndarray | None],
    keypoints: list[np.ndarray],
    boxes: list[np.ndarray],
    cams=None,
    F=None,
    band: float | None = 0.02,
    colour_threshold: float = 12.0,
    radius_frac: float = 0.03,
    scale: float = 0.5,
    nfeatures: int = 3000,
    ratio_test: float = 0.8,
    min_conf: float = 0.1,
) -> CrossViewEvidence:
    """The cross-view evidence of one frame.

    images: V BGR images; keypoints: per view (D, K, 3) pixels + confidence;
    boxes: per view (D, 4). cams: the calibrated cameras (None: appearance only);
    F: their :func:`fundamental_matrices` (computed when None). band: epipolar gate
    in normalised units (None: off).
    """
    if matcher not in MATCHERS:
        raise ValueError(f"unknown matcher {matcher!r}")
    V = len(images)
    use_epi = cams is not None and band is not None
    if use_epi and F is None:
        F = fundamental_matrices(cams)
    band_px = (
        np.array([band * float(c.K[0, 0]) for c in cams])
        if cams is not None and band is not None
        else None
    )
    if matcher == "parts":
        samples = []
        for v in range(V):
            pts, valid, desc = part_samples(images[v], keypoints[v], radius_frac, scale, min_conf)
            if use_epi and len(pts):
                pts = camlib.undistort_pixels(cams[v], pts)
            samples.append(PartSamples(pts, valid, desc))
        return PartEvidence(samples, F if use_epi else None, band_px, colour_threshold)
    feats = [detect_box_features(images[v], boxes[v], matcher, nfeatures, scale) for v in range(V)]
    und = None
    if use_epi:
        und = [camlib.undistort_pixels(cams[v], f.points) for v, f in enumerate(feats)]
    ratio = None if matcher == "orb" else ratio_test
    return FeatureEvidence(feats, boxes, ratio, F if use_epi else None, band_px, und)


def detect_box_features(
    image, boxes: np.ndarray, kind: str, nfeatures: int, scale: float
) -> orb.Features:
    """SIFT / ORB (:func:`closecap.track.orb.detect_features`) or ASIFT features in the boxes."""
    if kind != "asift":
        return orb.detect_features(image, boxes, kind, nfeatures, scale)
    if image is None:
        return orb.Features(np.zeros((0, 2)), None, "sift")
    h, w = image.shape[:2]
    small = cv2.resize(image, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
    gray = cv2.cvtColor(small, cv2.COLOR_BGR2GRAY)
    mask = np.zeros(gray.shape, np.uint8)
    for b in np.asarray(boxes, float).reshape(-1, 4):
        x0, y0 = np.floor(b[:2] * scale).astype(int)
        x1, y1 = np.ceil(b[2:] * scale).astype(int)
        mask[max(y0, 0) : max(y1, 0), max(x0, 0) : max(x1, 0)] = 255
    det = cv2.AffineFeature.create(cv2.SIFT.create(nfeatures=max(nfeatures // 10, 100)))
    kps, desc = det.detectAndCompute(gray, mask)
    pts = np.array([k.pt for k in kps], float).reshape(-1, 2) / scale
    return orb.Features(points=pts, descriptors=desc, kind="sift")


def left_right_flips(
    cams, F, keypoints: np.ndarray, clip: float = 0.1, min_conf: float = 0.1
) -> np.ndarray:
    """(V,) True for the views whose detection of one person has left and right swapped.

    keypoints: (V, K, 3) the person's pixels + confidence per view (confidence 0: not
    seen). A view is swapped when its mirrored keypoints agree better with the other
    views: the confidence-weighted mean symmetric epipolar distance (normalised units,
    clipped at ``clip``) summed over the other views. Views are decided one at a time,
    the largest gain first, against the others as decided so far.
    """
    kp = np.asarray(keypoints, dtype=float)
    V, K = kp.shape[:2]
    flip_idx = list(COCO23_FLIP[:K])
    seen = (kp[..., 2] >= min_conf).sum(-1) >= 4
    if seen.sum() < 3:  # two views cannot tell which one is mirrored
        return np.zeros(V, bool)
    und = np.stack([camlib.undistort_pixels(cams[v], kp[v, :, :2]) for v in range(V)])
    focal = np.array([float(c.K[0, 0]) for c in cams])
    w = np.where(kp[..., 2] >= min_conf, kp[..., 2], 0.0)

    def cost(v: int, xy_v, w_v, k: int, xy_k, w_k) -> float:
        ww = w_v * w_k
        if ww.sum() <= 0:
            return 0.0
        d = symmetric_distance(F[v][k], xy_v, xy_k) * 2 / (focal[v] + focal[k])
        return float((np.minimum(d, clip) * ww).sum() / ww.sum())

    flips = np.zeros(V, bool)
    views = [v for v in range(V) if seen[v]]
    undecided = set(views)
    while undecided:
        gains = {}
        for v in undecided:
            same = flip = 0.0
            for k in views:
                if k == v:
                    continue
                xk = und[k][flip_idx] if flips[k] else und[k]
                wk = w[k][flip_idx] if flips[k] else w[k]
                same += cost(v, und[v], w[v], k, xk, wk)
                flip += cost(v, und[v][flip_idx], w[v][flip_idx], k, xk, wk)
            gains[v] = same - flip
        v = max(gains, key=gains.__getitem__)
        flips[v] = gains[v] > 0
        undecided.discard(v)
    return flips
