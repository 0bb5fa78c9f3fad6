"""Two calibrations of one rig compared on the same observations
(:func:`score_rig`): the reprojection errors that each one's own adjustment reports are
over the observations its own geometry paired, which differ from one calibration to
another; scored on the same linked people, with the points re-placed for each, they
compare like for like.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from closecap.calib.bundle import bundle_adjust
from closecap.calib.selfcal import (
    Observations,
    default_threshold,
    gather_observations,
    triangulate_points,
)
from closecap.cameras import Camera

__all__ = ["score_rig"]


def score_rig(
    cams: Sequence[Camera],
    obs: Observations,
    people: np.ndarray,
    thr_px: float | None = None,
    f_scale: float = 2.0,
) -> np.ndarray:
    """Reprojection errors (M,) in pixels of fixed cameras on every observation (confidence
    >= MIN_CONF) of the linked ``people`` (F, Q, V) seen by two or more cameras: each
    keypoint triangulated with ``cams`` and moved to its optimum under the adjustment's
    robust loss (soft L1, ``f_scale`` px), the cameras held; inf where a keypoint cannot
    be placed in front of them. Two calibrations scored on the same ``people`` are
    compared on the same observations with the same loss (their own adjustments report
    errors on the observations each one's geometry paired).
    """
    V = len(cams)
    if thr_px is None:
        thr_px = default_threshold(cams)
    pts = gather_observations(people, obs, range(V))
    views = list(range(V))
    seen = pts[..., 2] > 0
    cand = np.flatnonzero(seen.sum(0) >= 2)
    X = triangulate_points(list(cams), pts, views, np.inf)
    vv, pp = [], []
    for v in views:
        sel = cand[seen[v, cand]]
        vv.append(np.full(len(sel), v))
        pp.append(sel)
    view, pidx = np.concatenate(vv), np.concatenate(pp)
    err = np.full(len(view), np.inf)
    placed = np.isfinite(X[pidx, 0])
    finite = np.flatnonzero(np.isfinite(X[:, 0]))
    remap = -np.ones(len(X), dtype=np.intp)
    remap[finite] = np.arange(len(finite))
    if placed.any():
        res = bundle_adjust(
            list(cams),
            view[placed],
            remap[pidx[placed]],
            pts[view[placed], pidx[placed], :2],
            X[finite],
            pts[view[placed], pidx[placed], 2],
            fixed=tuple(views),
            loss="soft_l1",
            f_scale=f_scale,
            max_nfev=100,
        )
        err[placed] = np.nan_to_num(res.errors_after, nan=np.inf)
    return err
