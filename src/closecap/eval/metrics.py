"""Pose and shape accuracy metrics: MPJPE, PA-MPJPE, PCK, PCP (Shelf/Campus), PVE.

All inputs are in metres; the ``mpjpe``-family returns millimetres (the unit the
literature reports). A ``valid`` mask marks the joints that have ground truth;
invalid joints are ignored, never counted as zero error.

Shapes: ``(..., K, 3)`` for keypoints (any leading batch shape), ``(..., N, 3)``
for vertices.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

# The Shelf tables live in io.joint_maps (with every other joint correspondence).
from closecap.io.joint_maps import COCO_TO_SHELF12, SHELF14_NAMES  # noqa: F401

MM = 1000.0

# The nine real limbs of the protocol plus the torso (hip centre - bottom head), which
# the evaluation code adds as a tenth part.
SHELF_LIMBS: tuple[tuple[int, int], ...] = (
    (0, 1),
    (1, 2),
    (3, 4),
    (4, 5),
    (6, 7),
    (7, 8),
    (9, 10),
    (10, 11),
    (12, 13),
)
SHELF_PART_NAMES: tuple[str, ...] = (
    "right_lower_leg",
    "right_upper_leg",
    "left_upper_leg",
    "left_lower_leg",
    "right_lower_arm",
    "right_upper_arm",
    "left_upper_arm",
    "left_lower_arm",
    "head",
    "torso",
)
# Groups the papers report (indices into SHELF_PART_NAMES).
SHELF_PART_GROUPS: dict[str, tuple[int, ...]] = {
    "head": (8,),
    "torso": (9,),
    "upper_arms": (5, 6),
    "lower_arms": (4, 7),
    "upper_legs": (1, 2),
    "lower_legs": (0, 3),
}


def _valid_mask(shape: tuple[int, ...], valid: np.ndarray | None) -> np.ndarray:
    if valid is None:
        return np.ones(shape, dtype=bool)
    return np.broadcast_to(np.asarray(valid, dtype=bool), shape)


def joint_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Euclidean error per joint; pred, gt (..., K, 3) metres -> (..., K) metres."""
    pred = np.asarray(pred, dtype=float)
    gt = np.asarray(gt, dtype=float)
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} differ in shape")
    return np.linalg.norm(pred - gt, axis=-1)


def mpjpe(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Mean per-joint position error in mm over all valid joints of all samples.

    pred, gt: (..., K, 3) metres. valid: (..., K) bool or None (all valid).
    Returns NaN when nothing is valid.
    """
    err = joint_errors(pred, gt)
    mask = _valid_mask(err.shape, valid)
    if not mask.any():
        return float("nan")
    return float(err[mask].mean() * MM)


def procrustes_align(
    pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None, scale: bool = True
) -> np.ndarray:
    """Similarity transform (rotation, translation, optional scale) of pred onto gt.

    Least squares over the valid joints (Umeyama 1991), per sample.
    pred, gt: (..., K, 3); valid: (..., K). Returns the aligned pred (..., K, 3);
    invalid joints are transformed too (with the transform of the valid ones).
    """
    pred = np.asarray(pred, dtype=float)
    gt = np.asarray(gt, dtype=float)
    lead = pred.shape[:-2]
    k = pred.shape[-2]
    p = pred.reshape(-1, k, 3)
    g = gt.reshape(-1, k, 3)
    w = _valid_mask(pred.shape[:-1], valid).reshape(-1, k).astype(float)
    n = np.maximum(w.sum(1), 1.0)[:, None]
    mu_p = (w[..., None] * p).sum(1) / n
    mu_g = (w[..., None] * g).sum(1) / n
    pc = (p - mu_p[:, None]) * w[..., None]
    gc = (g - mu_g[:, None]) * w[..., None]
    cov = np.einsum("bki,bkj->bij", gc, pc) / n[..., None]  # (B, 3, 3) = sum g p^T
    u, s, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt))
    fix = np.ones((len(d), 3))
    fix[:, 2] = d  # avoid reflections
    rot = u @ (fix[:, :, None] * vt)
    if scale:
        var_p = (pc**2).sum((1, 2)) / n[:, 0]
        c = (s * fix).sum(1) / np.maximum(var_p, 1e-300)
    else:
        c = np.ones(len(d))
    out = c[:, None, None] * np.einsum("bij,bkj->bki", rot, p - mu_p[:, None]) + mu_g[:, None]
    return out.reshape(*lead, k, 3)


def pa_mpjpe(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> float:
    """MPJPE in mm after per-sample Procrustes alignment with scale; see :func:`mpjpe`."""
    return mpjpe(procrustes_align(pred, gt, valid, scale=True), gt, valid)


def pck(
    pred: np.ndarray,
    gt: np.ndarray,
    thresholds_mm: tuple[float, ...] | np.ndarray = (50.0, 100.0, 150.0),
    valid: np.ndarray | None = None,
) -> np.ndarray:
    """Percentage of correct keypoints: share of valid joints with error <= t, per threshold.

    pred, gt: (..., K, 3) metres. Returns (T,) fractions in [0, 1] (NaN if none valid).
    """
    err = joint_errors(pred, gt) * MM
    mask = _valid_mask(err.shape, valid)
    t = np.asarray(thresholds_mm, dtype=float)
    if not mask.any():
        return np.full(t.shape, np.nan)
    e = err[mask]
    return (e[None, :] <= t[:, None]).mean(1)


def pve(pred_vertices: np.ndarray, gt_vertices: np.ndarray, align: str = "none") -> float:
    """Per-vertex error in mm: mean vertex distance of corresponding meshes.

    pred_vertices, gt_vertices: (..., N, 3) metres, same topology.
    align: "none", "translation" (remove the mean offset per sample) or "procrustes".
    """
    p = np.asarray(pred_vertices, dtype=float)
    g = np.asarray(gt_vertices, dtype=float)
    if align == "translation":
        p = p - p.mean(-2, keepdims=True) + g.mean(-2, keepdims=True)
    elif align == "procrustes":
        p = procrustes_align(p, g, scale=True)
    elif align != "none":
        raise ValueError(f"unknown align {align!r}")
    return mpjpe(p, g)


def coco_to_shelf14(kps: np.ndarray) -> np.ndarray:
    """Convert COCO-17/COCO23 keypoints to the 14 Shelf/Campus joints.

    kps: (..., K>=17, C) with C = 3 (xyz) or 4 (xyz + confidence). Returns (..., 14, C).
    Joints 0..11 are copied from COCO (:data:`COCO_TO_SHELF12`). The head follows the
    rule of the common evaluation code (VoxelPose's ``coco2shelf3D``):
    ``bottom_head = (mid_shoulders + mid_ears) / 2`` and
    ``top_head = bottom_head + 2 * (mid_ears - bottom_head)``; a confidence column of
    the synthesised joints is the minimum over the joints used.
    """
    kps = np.asarray(kps, dtype=float)
    out = np.zeros(kps.shape[:-2] + (14, kps.shape[-1]))
    out[..., :12, :] = kps[..., list(COCO_TO_SHELF12), :]
    xyz = kps[..., :3]
    mid_sho = 0.5 * (xyz[..., 5, :] + xyz[..., 6, :])
    mid_ear = 0.5 * (xyz[..., 3, :] + xyz[..., 4, :])
    bottom = 0.5 * (mid_sho + mid_ear)
    top = bottom + 2.0 * (mid_ear - bottom)
    out[..., 12, :3] = bottom
    out[..., 13, :3] = top
    if kps.shape[-1] > 3:
        conf = np.minimum.reduce([kps[..., i, 3] for i in (3, 4, 5, 6)])
        out[..., 12, 3] = conf
        out[..., 13, 3] = conf
    return out


def _segment_correct(ps, pe, gs, ge, alpha: float) -> np.ndarray:
    err = 0.5 * (np.linalg.norm(ps - gs, axis=-1) + np.linalg.norm(pe - ge, axis=-1))
    return err <= alpha * np.linalg.norm(gs - ge, axis=-1)


def pcp_parts(pred14: np.ndarray, gt14: np.ndarray, alpha: float = 0.5) -> np.ndarray:
    """Which of the 10 Shelf parts are correct; pred14, gt14 (..., 14, 3) -> (..., 10) bool.

    A part is correct when the MEAN of its two endpoint errors is at most ``alpha`` (0.5)
    times the true part length. Part 10 is the torso from the hip centre to the bottom head.
    """
    p = np.asarray(pred14, dtype=float)[..., :3]
    g = np.asarray(gt14, dtype=float)[..., :3]
    out = [
        _segment_correct(p[..., a, :], p[..., b, :], g[..., a, :], g[..., b, :], alpha)
        for a, b in SHELF_LIMBS
    ]
    p_hip = 0.5 * (p[..., 2, :] + p[..., 3, :])
    g_hip = 0.5 * (g[..., 2, :] + g[..., 3, :])
    out.append(_segment_correct(p_hip, p[..., 12, :], g_hip, g[..., 12, :], alpha))
    return np.stack(out, axis=-1)


def pcp_shelf(
    pred_frames: list[np.ndarray], gt_frames: list[np.ndarray], alpha: float = 0.5
) -> dict:
    """Shelf/Campus PCP over a sequence, per true person (actor).

    pred_frames[f]: (Pp, 14, 3) predictions; gt_frames[f]: (Pg, 14, 3) ground truth with
    NaN rows for actors absent in that frame (actor order fixed over frames).
    Each true actor takes the prediction with the smallest mean joint error (as the
    common code does; one prediction may serve two actors); no prediction = all wrong.
    Returns {"per_actor": (Pg,) PCP in [0, 1], "per_part": (Pg, 10), "groups": {name:
    (Pg,)}, "average": mean over actors}.
    """
    num_actors = max((len(g) for g in gt_frames), default=0)
    correct = np.zeros((num_actors, 10))
    total = np.zeros(num_actors)
    for pred, gt in zip(pred_frames, gt_frames, strict=True):
        for a in range(len(gt)):
            g = np.asarray(gt[a], dtype=float)[:, :3]
            if not np.isfinite(g).all():
                continue
            total[a] += 1
            if len(pred) == 0:
                continue
            pr = np.asarray(pred, dtype=float)[..., :3]
            best = int(np.argmin(np.linalg.norm(pr - g[None], axis=-1).mean(1)))
            correct[a] += pcp_parts(pr[best], g)
    per_part = correct / np.maximum(total, 1)[:, None]
    groups = {k: per_part[:, list(v)].mean(1) for k, v in SHELF_PART_GROUPS.items()}
    per_actor = per_part.mean(1)
    return {
        "per_actor": per_actor,
        "per_part": per_part,
        "groups": groups,
        "average": float(per_actor.mean()) if num_actors else float("nan"),
    }


def match_people(
    pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None, max_dist: float = np.inf
) -> tuple[np.ndarray, np.ndarray]:
    """Hungarian matching of predicted to true people by mean joint distance.

    pred: (Pp, K, 3), gt: (Pg, K, 3) metres; valid: (Pg, K) true joints to use.
    Returns index arrays (rows into gt, cols into pred) of matched pairs whose mean
    distance is below ``max_dist`` metres.
    """

    pred = np.asarray(pred, dtype=float).reshape(-1, *np.shape(gt)[1:]) if len(pred) else pred
    if len(pred) == 0 or len(gt) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    d = np.linalg.norm(np.asarray(gt)[:, None] - pred[None], axis=-1)  # (Pg, Pp, K)
    w = _valid_mask((len(gt), np.shape(gt)[1]), valid).astype(float)[:, None, :]
    d = np.where(w > 0, d, 0.0)
    cost = d.sum(-1) / np.maximum(w.sum(-1), 1)
    cost = np.where(np.isfinite(cost), cost, 1e9)
    rows, cols = linear_sum_assignment(cost)
    ok = cost[rows, cols] < max_dist
    return rows[ok], cols[ok]
