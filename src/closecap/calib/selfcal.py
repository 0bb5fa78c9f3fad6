"""Camera poses from the people in the scene (no board): initial poses from the people
matched across views (:mod:`closecap.calib.correspond`), then one global bundle
adjustment (:mod:`closecap.calib.bundle`); and the same adjustment started from an
existing calibration.

:func:`self_calibrate`: the pair of views with the most matched keypoints gives two poses
(``cv2.recoverPose``); the other views are registered by PnP (RANSAC, then iterative) on
the keypoints triangulated so far, the view seeing most of them first; then all cameras and
keypoints are adjusted together (robust loss, detector confidences as weights), a second
time without the observations beyond 3x the threshold; the people are then paired again
with that rig and the adjustment finished by :func:`refine_calibration`, the procedure
that refines an existing calibration. The nose and the shoulders are left
out of the adjustment by default (:class:`Levers`): a detector puts the shoulders on the
outline of the body as seen from each side and guesses the nose of a face turned away, biases
that differ between views facing a person's front, back and profile. The result is in the
frame of the first camera of the best pair, with an arbitrary scale;
:mod:`closecap.calib.worldframe` places it on the floor in metres.

:func:`refine_calibration`: people paired with the calibration's own epipolar geometry,
the same adjustment, the result brought back onto the input's world frame; then paired
again with the adjusted rig and adjusted again until the rig stops moving (at most
:data:`ROUNDS` rounds), so that the optimum does not depend on the pairing its start
gave: from Calib.qca.txt and from no start, Pose2Sim's demos end within 1 mm and 0.02
degree of each other.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from closecap.calib.bundle import BoneTerms, BundleResult, bundle_adjust, reprojection_errors
from closecap.calib.correspond import (
    MIN_CONF,
    MIN_PAIR_POINTS,
    Observations,
    PairMatch,
    _candidates,
    _score,
    link_people,
    match_pair,
    normalized,
    tracklets,
)
from closecap.calib.worldframe import LIMBS, person_tracks
from closecap.cameras import Camera, Rig, project, undistort_pixels
from closecap.errors import InputError

log = logging.getLogger(__name__)

__all__ = [
    "Levers",
    "Observations",
    "PairMatch",
    "SelfCalibration",
    "gather_observations",
    "match_pair",
    "link_people",
    "tracklets",
    "self_calibrate",
    "triangulate_points",
    "refine_calibration",
    "default_threshold",
    "rig_change",
]

MIN_FRAMES = 10  # frames with people in at least two views
MIN_PNP_POINTS = 30  # 3D-2D keypoints to register a view
# refine_calibration: at most this many rounds of pairing and adjustment, fewer once a
# round moves the rig by less than these (degrees; of the rig's size)
ROUNDS = 3
CONVERGED_DEG = 0.02
CONVERGED_REL = 2e-4


@dataclass(frozen=True)
class SelfCalibration:
    """cameras: the adjusted cameras (arbitrary world frame and scale).
    points: (F, Q, K, 3) triangulated keypoints of the linked people (NaN: none).
    people: (F, Q, V) person index per view (-1 absent), as :func:`link_people`.
    pairs: the view pairs that were matched. bundle: the final adjustment.
    support: (F, Q, K) number of cameras that saw each point (0 where none was
    triangulated), for :func:`closecap.calib.worldframe.to_world`.
    """

    cameras: tuple[Camera, ...]
    points: np.ndarray
    people: np.ndarray
    pairs: tuple[PairMatch, ...]
    bundle: BundleResult
    support: np.ndarray


def gather_observations(people: np.ndarray, obs: Observations, views: Sequence[int]) -> np.ndarray:
    """The observations of the linked ``people`` (F, Q, V: each view's detection index per
    frame and person, -1 where unseen) as (V, N, 3) pixel x, y and confidence per keypoint
    (N = F * Q * K, frame-major), zero where the view is not in ``views``, the person is unseen
    or the confidence is below MIN_CONF."""
    F, Q, V = people.shape
    K = obs.conf.shape[-1]
    pts = np.zeros((V, F * Q * K, 3))
    for v in views:
        idx = people[:, :, v]
        ok = idx >= 0
        xy = np.zeros((F, Q, K, 2))
        c = np.zeros((F, Q, K))
        fr = np.broadcast_to(np.arange(F)[:, None], idx.shape)
        xy[ok] = obs.xy[v][fr[ok], idx[ok]]
        c[ok] = obs.conf[v][fr[ok], idx[ok]]
        c[c < MIN_CONF] = 0
        pts[v, :, :2] = xy.reshape(-1, 2)
        pts[v, :, 2] = c.reshape(-1)
    return pts


def triangulate_points(
    cams: Sequence[Camera], pts: np.ndarray, views: Sequence[int], thr_px: float
) -> np.ndarray:
    """(N, 3) world points (the rig's units) triangulated from the observations ``pts``
    (V, N, 3) of :func:`gather_observations` in ``views``; NaN where fewer than two of those
    views see a point, it falls behind a camera, or any view's reprojection error exceeds
    4 * ``thr_px`` pixels."""
    X = np.full((pts.shape[1], 3), np.nan)
    sub = [cams[v] for v in views]
    p2 = pts[list(views)].copy()
    ok = (p2[..., 2] > 0).sum(0) >= 2
    if ok.any():
        q, _ = Rig.from_cameras(sub).triangulate(p2[:, ok])
        Xo = q[:, :3]
        good = q[:, 3] > 0
        err = np.stack(
            [np.linalg.norm(project(c, Xo) - p2[k, ok, :2], axis=1) for k, c in enumerate(sub)]
        )
        err[p2[:, ok, 2] <= 0] = 0
        good &= np.nan_to_num(err, nan=1e9).max(0) < 4 * thr_px
        Xo[~good] = np.nan
        X[ok] = Xo
    return X


def _pose(c: Camera, R, t) -> Camera:
    return Camera(c.name, c.K, c.dist, R, np.asarray(t).ravel(), c.width, c.height, c.model)


def self_calibrate(
    cams: Sequence[Camera],
    obs: Observations,
    thr_px: float | None = None,
    f_scale: float = 2.0,
    refine_intrinsics: bool = False,
    seed: int = 0,
    drop_unmatched: bool = False,
    levers: Levers | None = None,
) -> SelfCalibration:
    """Poses of ``cams`` (intrinsics used as given) from the people in ``obs``.

    thr_px: epipolar / reprojection inlier threshold, pixels (default 1.2 % of the
    image diagonal, which admits the few-percent biases of 2D detectors). f_scale: the robust
    loss's scale in pixels. drop_unmatched: leave out (with a warning) a camera that
    shares no people with the others instead of raising InputError. levers: what the
    final adjustment uses (:class:`Levers`; default: every keypoint but the nose and the
    shoulders).
    Raises InputError for too few frames, a camera that never sees anyone together
    with another camera, or degenerate motion.
    """
    V, F, P, K = obs.conf.shape
    names = obs.names
    if thr_px is None:
        thr_px = default_threshold(cams)
    seen = (obs.conf > MIN_CONF).sum(-1) >= 8  # (V, F, P)
    for v in range(V):
        if not seen[v].any():
            raise InputError(
                f"camera '{names[v]}' sees no person in any frame",
                fix="check its keypoints, or leave the camera out",
            )
    both = (seen.any(-1).sum(0) >= 2).sum()
    if both < MIN_FRAMES:
        raise InputError(
            f"only {both} frames have people in two or more views; extrinsics need at "
            f"least {MIN_FRAMES} (better 100 or more, people moving across the space)",
            fix="give more frames (--frames) with people seen by several cameras",
        )
    rng = np.random.default_rng(seed)
    n = normalized(cams, obs)
    focal = np.mean([np.sqrt(c.K[0, 0] * c.K[1, 1]) for c in cams])
    thr = thr_px / focal
    pairs = []
    for i in range(V):
        for j in range(i + 1, V):
            pm = match_pair(n, obs.conf, i, j, thr, rng, obs.xy)
            if pm is not None:
                pairs.append(pm)
                log.info(
                    "pair %s-%s: %d keypoints in %d person pairs",
                    names[i],
                    names[j],
                    pm.inliers,
                    len(pm.matches),
                )
    connected = {v for p in pairs for v in (p.i, p.j)}
    lonely = [v for v in range(V) if v not in connected]
    if not pairs:
        raise InputError(
            "no two cameras see the same people consistently",
            fix="check that the videos are synchronised and show the same people",
        )
    if lonely and not drop_unmatched:
        raise InputError(
            f"camera(s) {', '.join(names[v] for v in lonely)} never see anyone together "
            "with another camera",
            fix="check that camera's video and synchronisation, or leave it out (--drop-unmatched)",
        )
    for v in lonely:
        log.warning("camera %s shares no people with the others: left out", names[v])
    people = link_people(pairs, V, F, P)
    pts = gather_observations(people, obs, range(V))
    best = max(pairs, key=lambda p: p.inliers)
    work = list(cams)
    work[best.i] = _pose(cams[best.i], np.eye(3), np.zeros(3))
    work[best.j] = _pose(cams[best.j], best.R, best.t)
    registered = [best.i, best.j]
    X = triangulate_points(work, pts, registered, thr_px)
    _check_spread(X)
    while True:
        left = [v for v in range(V) if v not in registered and v not in lonely]
        if not left:
            break
        counts = {v: int((np.isfinite(X[:, 0]) & (pts[v, :, 2] > 0)).sum()) for v in left}
        v = max(counts, key=counts.get)
        sel = np.isfinite(X[:, 0]) & (pts[v, :, 2] > 0)
        if counts[v] < MIN_PNP_POINTS:
            msg = f"camera '{names[v]}' shares only {counts[v]} keypoints with the others"
            if not drop_unmatched:
                raise InputError(
                    msg, fix=f"{MIN_PNP_POINTS} are needed; check the camera, or --drop-unmatched"
                )
            log.warning("%s: left out", msg)
            lonely.append(v)
            continue
        c = cams[v]
        ideal = undistort_pixels(c, pts[v, sel, :2])
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            X[sel],
            ideal,
            c.K,
            None,
            reprojectionError=thr_px,
            iterationsCount=500,
            flags=cv2.SOLVEPNP_EPNP,
        )
        if not ok or inl is None or len(inl) < MIN_PNP_POINTS:
            raise InputError(
                f"camera '{names[v]}' could not be placed from the people it sees",
                fix="check its intrinsics and that its video is synchronised",
            )
        idx = inl.ravel()
        _, rvec, tvec = cv2.solvePnP(X[sel][idx], ideal[idx], c.K, None, rvec, tvec, True)
        work[v] = _pose(c, cv2.Rodrigues(rvec)[0], tvec)
        registered.append(v)
        X = triangulate_points(work, pts, registered, thr_px)
    views = sorted(registered)
    # a wider robust scale first: the chained initial poses can be several degrees off
    ba = _adjust(work, pts, X, views, best.i, max(8.0, 2 * f_scale), False, thr_px)
    # Pair the people again with the adjusted rig's own epipolar geometry (the first
    # pairing came from noisy pairwise estimates) and adjust once more from there.
    first = [ba.cameras[k] for k in range(len(views))]
    sub = Observations(tuple(names[v] for v in views), obs.xy[views], obs.conf[views])
    return refine_calibration(
        first, sub, thr_px, f_scale, refine_intrinsics, hold=views.index(best.i), levers=levers
    )


def _check_spread(X: np.ndarray) -> None:
    Xf = X[np.isfinite(X[:, 0])]
    if len(Xf) < MIN_PAIR_POINTS:
        raise InputError(
            f"only {len(Xf)} keypoints could be triangulated; at least {MIN_PAIR_POINTS} needed",
            fix="give more frames with people seen by several cameras",
        )
    s = np.linalg.svd(Xf - Xf.mean(0), compute_uv=False)
    if s[1] < 0.05 * s[0] or s[2] < 0.02 * s[0]:
        raise InputError(
            "degenerate motion: the keypoints lie near one "
            + ("line" if s[1] < 0.05 * s[0] else "plane"),
            fix="film people moving through the whole space, standing upright",
        )


@dataclass(frozen=True)
class Levers:
    """What the adjustment uses beyond the reprojection of every keypoint.

    drop_joints: keypoint indices (COCO order) left out of the adjustment; by default the
        nose and the shoulders, whose detected position depends on the side a person is
        seen from (the shoulders on the body's outline from the front, back or profile, the
        nose guessed from the head's outline when the face is turned away), so that no
        single 3D point explains all views.
    bone_weight: bone-length constancy residuals (one length per person and bone), their
        weight in pixels per unit of length relative to focal / depth (0: none).
    """

    drop_joints: tuple[int, ...] = (0, 5, 6)
    bone_weight: float = 0.0


BONES = (*LIMBS, (5, 6), (11, 12), (5, 11), (6, 12))


def _bone_terms(cams, X, layout, remap, weight, drop=()) -> BoneTerms | None:
    """Bone terms for the finite points X (N, 3) of layout (F, Q, K): people followed over
    frames by :func:`person_tracks`, one length per track and bone (none for the bones of
    the dropped joints)."""
    F, Q, K = layout
    P = X.reshape(F, Q, K, 3)
    with warnings.catch_warnings():  # people without points give NaN, as intended
        warnings.simplefilter("ignore", RuntimeWarning)
        extent = np.nanmax(np.linalg.norm(P - np.nanmean(P, 2, keepdims=True), axis=-1), -1)
        if not np.isfinite(extent).any():
            return None
        tracks = person_tracks(P, 0.5 * float(np.nanmedian(extent)))
    base = (np.arange(F)[:, None] * Q + np.arange(Q)[None]) * K  # (F, Q) first index
    a, b, bone = [], [], []
    for k, (i, j) in enumerate(BONES):
        if max(i, j) >= K or i in drop or j in drop:
            continue
        ia, ib = remap[base + i], remap[base + j]
        ok = (tracks >= 0) & (ia >= 0) & (ib >= 0)
        a.append(ia[ok])
        b.append(ib[ok])
        bone.append(tracks[ok] * len(BONES) + k)
    if not a or not sum(len(x) for x in a):
        return None
    bone_id = np.concatenate(bone)
    _, dense = np.unique(bone_id, return_inverse=True)
    focal = np.mean([np.sqrt(c.K[0, 0] * c.K[1, 1]) for c in cams])
    Xf = X[np.isfinite(X[:, 0])]
    depth = np.median([np.median((Xf @ c.R.T + c.t)[:, 2]) for c in cams])
    return BoneTerms(np.concatenate(a), np.concatenate(b), dense, weight * focal / abs(depth))


def _adjust(
    work, pts, X, views, ref, f_scale, refine, thr_px, free_all=False, layout=None, levers=None
) -> BundleResult:
    """Global adjustment of the registered views' poses and the finite points; two
    rounds, the second without observations beyond 3x the threshold.

    layout: (F, Q, K) of the points (frames, linked people, keypoints), needed by the
    levers; without it every keypoint is used and there are no bone terms. The errors
    after are those of every observation, the dropped joints' included (their points
    triangulated with the adjusted cameras)."""
    lv = levers or Levers()
    finite = np.flatnonzero(np.isfinite(X[:, 0]))
    remap = -np.ones(len(X), dtype=np.intp)
    remap[finite] = np.arange(len(finite))
    vv, pp = [], []
    for k, v in enumerate(views):
        sel = finite[pts[v, finite, 2] > 0]
        vv.append(np.full(len(sel), k))
        pp.append(sel)
    view = np.concatenate(vv)
    pidx = np.concatenate(pp)
    xy = pts[np.asarray(views)[view], pidx, :2]
    w = pts[np.asarray(views)[view], pidx, 2]
    cams = [work[v] for v in views]
    K = layout[2] if layout is not None else 1
    joint = pidx % K
    if lv.drop_joints and layout is not None:
        w = np.where(np.isin(joint, lv.drop_joints), 0.0, w)
    bones = None
    if lv.bone_weight > 0 and layout is not None:
        bones = _bone_terms(cams, X, layout, remap, lv.bone_weight, lv.drop_joints)
    fixed = () if free_all else (views.index(ref),)
    res = bundle_adjust(
        cams, view, remap[pidx], xy, X[finite], w, fixed, False, "soft_l1", f_scale, bones=bones
    )
    keep = (res.errors_after < 3 * thr_px) & (w > 0)
    res2 = bundle_adjust(
        list(res.cameras),
        view[keep],
        remap[pidx][keep],
        xy[keep],
        res.points,
        w[keep],
        fixed,
        refine,
        "soft_l1",
        f_scale,
        max_nfev=100,
        bones=bones,
    )
    points = res2.points
    if lv.drop_joints and layout is not None:
        # the left-out joints were not adjusted: triangulated again with the final cameras
        moved = list(work)
        for k, v in enumerate(views):
            moved[v] = res2.cameras[k]
        left = finite[np.isin(finite % K, lv.drop_joints)]
        Xt = triangulate_points(moved, pts, views, thr_px)[left]
        ok = np.isfinite(Xt[:, 0])
        points = points.copy()
        points[remap[left[ok]]] = Xt[ok]
    after = reprojection_errors(res2.cameras, view, remap[pidx], xy, points)
    # a point that an outlier left behind a camera projects nowhere: an infinite error
    after = np.nan_to_num(after, nan=np.inf)
    return BundleResult(res2.cameras, points, res.errors_before, after, view)


def default_threshold(cams: Sequence[Camera]) -> float:
    """The default epipolar / reprojection inlier threshold, pixels: 1.2 % of the mean
    image diagonal, which admits the few-percent biases of 2D detectors."""
    return 0.012 * float(np.mean([np.hypot(c.width, c.height) for c in cams]))


def refine_calibration(
    cams: Sequence[Camera],
    obs: Observations,
    thr_px: float | None = None,
    f_scale: float = 2.0,
    refine_intrinsics: bool = False,
    hold: int | None = None,
    levers: Levers | None = None,
    rounds: int = ROUNDS,
) -> SelfCalibration:
    """Bundle adjustment of an existing calibration to the people in ``obs``.

    People are paired across views with the calibration's own epipolar geometry, then
    linked, triangulated and adjusted with every camera free; the result is brought back
    onto the input's world frame by the similarity that best maps the adjusted camera
    centres onto the input ones (with fewer than three cameras the first camera is held).
    Then the people are paired again with the adjusted rig and the adjustment repeated
    from there, at most ``rounds`` times in all, until the rig moves less than
    :data:`CONVERGED_DEG` and :data:`CONVERGED_REL` of its size: the observations of
    the optimum are those its own geometry pairs, whatever calibration it started from.
    thr_px: inlier threshold in pixels (default :func:`default_threshold`).
    hold: instead, keep this camera's pose fixed (no similarity).
    levers: what the adjustment uses (:class:`Levers`; default: every keypoint but the
    nose and the shoulders).
    The result's ``bundle.errors_before`` are those of the input cameras on the
    observations of the last round (points triangulated with them).
    """
    if thr_px is None:
        thr_px = default_threshold(cams)
    current = list(cams)
    for k in range(max(1, rounds)):
        res = _refine_round(
            current, cams, obs, thr_px, f_scale, refine_intrinsics, hold, levers, k == 0
        )
        moved_deg, moved_rel = rig_change(current, res.cameras)
        log.info(
            "refine round %d: rig moved %.3f deg, %.2g of its size", k + 1, moved_deg, moved_rel
        )
        current = list(res.cameras)
        if k > 0 and moved_deg < CONVERGED_DEG and moved_rel < CONVERGED_REL:
            break
    return res


def _refine_round(cams, start, obs, thr_px, f_scale, refine_intrinsics, hold, levers, first):
    """One round of :func:`refine_calibration` from ``cams``; ``start``: the input
    calibration (the frame the result is aligned to, the cameras of errors_before)."""
    V = len(cams)
    n = normalized(cams, obs)
    _, F, P, _ = obs.conf.shape
    focal = np.mean([np.sqrt(c.K[0, 0] * c.K[1, 1]) for c in cams])
    thr = thr_px / focal
    pairs = []
    for i in range(V):
        for j in range(i + 1, V):
            R = cams[j].R @ cams[i].R.T
            t = cams[j].t - R @ cams[i].t
            E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ R
            f, a, b, xa, xb, m = _candidates(n[i], obs.conf[i], n[j], obs.conf[j])
            if len(f) == 0:
                continue
            sc, _, keep = _score(E, f, a, b, xa, xb, m, thr, P, thr)
            if keep.size:
                rows = np.stack([f[keep], a[keep], b[keep]], 1)
                pairs.append(PairMatch(i, j, E, R, t, rows, int(sc)))
    if not pairs:
        raise InputError(
            "no person is seen consistently by two cameras with this calibration",
            fix="check that the calibration belongs to these cameras and that the videos "
            "are synchronised",
        )
    people = link_people(pairs, V, F, P)
    pts = gather_observations(people, obs, range(V))
    views = list(range(V))
    X = triangulate_points(list(cams), pts, views, thr_px)
    free_all = hold is None and V >= 3
    ref = 0 if hold is None else hold
    layout = (F, people.shape[1], obs.conf.shape[-1])
    ba = _adjust(
        list(cams), pts, X, views, ref, f_scale, refine_intrinsics, thr_px, free_all, layout, levers
    )
    adjusted = list(ba.cameras)
    if free_all:
        adjusted = _align_to(adjusted, start)
    if not first:
        # errors before: the input calibration's, on this round's observations
        X0 = triangulate_points(list(start), pts, views, np.inf)
        ba = BundleResult(
            ba.cameras, ba.points, _errors_of(start, pts, X, X0, views), ba.errors_after, ba.view
        )
    Xf = triangulate_points(adjusted, pts, views, thr_px)
    K = obs.conf.shape[-1]
    support = np.where(np.isfinite(Xf[:, 0]), (pts[..., 2] > 0).sum(0), 0)
    return SelfCalibration(
        tuple(adjusted),
        Xf.reshape(F, -1, K, 3),
        people,
        tuple(pairs),
        ba,
        support.reshape(F, -1, K),
    )


def _errors_of(cams, pts, X, X0, views) -> np.ndarray:
    """Reprojection errors (M,) of cams with points X0, on the observations that
    :func:`_adjust` scores for the points X (the finite ones; its order); inf where X0
    has no point."""
    finite = np.flatnonzero(np.isfinite(X[:, 0]))
    vv, pp = [], []
    for k, v in enumerate(views):
        sel = finite[pts[v, finite, 2] > 0]
        vv.append(np.full(len(sel), k))
        pp.append(sel)
    view, pidx = np.concatenate(vv), np.concatenate(pp)
    xy = pts[np.asarray(views)[view], pidx, :2]
    e = reprojection_errors([cams[v] for v in views], view, pidx, xy, X0)
    return np.nan_to_num(e, nan=np.inf)


def rig_change(a: Sequence[Camera], b: Sequence[Camera]) -> tuple[float, float]:
    """How far rig ``b`` is from rig ``a`` whatever their world frames: the largest change
    of a camera's orientation relative to the first camera (degrees) and of its centre in
    the first camera's frame, relative to the rig's size (mean centre distance from the
    first camera); (0, 0) for one camera."""
    if len(a) < 2:
        return 0.0, 0.0

    def relative(cams):
        c0 = cams[0]
        rot = [c.R @ c0.R.T for c in cams[1:]]
        cen = np.array([c0.R @ (c.center - c0.center) for c in cams[1:]])
        return rot, cen / max(float(np.mean(np.linalg.norm(cen, axis=1))), 1e-12)

    ra, ca = relative(a)
    rb, cb = relative(b)
    deg = max(
        float(np.degrees(np.arccos(np.clip((np.trace(x @ y.T) - 1) / 2, -1, 1))))
        for x, y in zip(ra, rb, strict=True)
    )
    return deg, float(np.linalg.norm(ca - cb, axis=1).max())


def _align_to(cams: Sequence[Camera], ref: Sequence[Camera]) -> list[Camera]:
    """cams moved by the similarity taking their centres closest to ref's centres."""
    A = np.array([c.center for c in cams])
    B = np.array([c.center for c in ref])
    ma, mb = A.mean(0), B.mean(0)
    U, S, Vt = np.linalg.svd((B - mb).T @ (A - ma))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    Rs = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / np.sum((A - ma) ** 2))
    tr = mb - s * Rs @ ma
    out = []
    for c in cams:
        # X_new = s Rs X + tr  =>  x_cam ~ R Rs^T (X_new - tr) / s
        R = c.R @ Rs.T
        t = s * c.t - R @ tr
        out.append(Camera(c.name, c.K, c.dist, R, t, c.width, c.height, c.model))
    return out
