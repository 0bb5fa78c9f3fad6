"""The paper's marker-to-vertex error over a fixed set of 38 surface points.

The MHHI *Fight* ground truth is 38 PhaseSpace markers on one actor; the paper reports
the mean and standard deviation of the distance between each marker and "the
corresponding vertex" of the reconstructed model. In synthetic scenes the markers are
38 vertices of the true mesh and the error is measured at the same vertices of the
estimated mesh (same topology).

Marker vertices are chosen on any body model by named landmark rules
(:data:`MARKER_RULES`): at the model's rest mesh, each rule names an anchor built from
COCO23 keypoints, a direction in the body frame (forward F, left L, up U, found from
the keypoints, so no axis convention is assumed) and a reach. The marker is where a ray
from the anchor along the direction leaves the body: the first vertex along the ray
among those within 2 cm of it (the skin point a marker would sit on). On coarse meshes
where no vertex is that close, it is the vertex within the reach that lies farthest
along the direction. A vertex already taken by an earlier rule is skipped. Any other set
can be passed as a vertex list.

Statistics (:func:`marker_error_stats`): ``mean`` over all markers and frames, ``std``
over the per-frame means (the paper's "average distance with standard deviation ...
across all frames"), plus ``std_all`` over all marker-frame distances. mm.
"""

from __future__ import annotations

import numpy as np

from closecap.keypoints import COCO23_NAMES

_K = {n: i for i, n in enumerate(COCO23_NAMES)}

# name: (anchor = list of (keypoint or "mid:a+b", weight), direction (F, L, U), radius m)
# Keypoint shorthands: sho = mid shoulders, hip = mid hips, ear = mid ears, eye = mid eyes.
MARKER_RULES: dict[str, tuple[tuple[tuple[str, float], ...], tuple[float, float, float], float]] = {
    "head_top": ((("ear", 1.0),), (0, 0, 1), 0.15),
    "head_front": ((("eye", 1.0),), (1, 0, 0.3), 0.08),
    "head_left": ((("left_ear", 1.0),), (0, 1, 0), 0.07),
    "head_right": ((("right_ear", 1.0),), (0, -1, 0), 0.07),
    "neck_back": ((("sho", 0.8), ("ear", 0.2)), (-1, 0, 0), 0.1),
    "upper_back": ((("sho", 0.85), ("hip", 0.15)), (-1, 0, 0), 0.1),
    "sternum": ((("sho", 0.75), ("hip", 0.25)), (1, 0, 0), 0.1),
    "back_mid": ((("sho", 0.5), ("hip", 0.5)), (-1, 0, 0), 0.1),
    "navel": ((("sho", 0.2), ("hip", 0.8)), (1, 0, 0), 0.1),
    "sacrum": ((("hip", 1.0),), (-1, 0, 0), 0.12),
    "left_shoulder_top": ((("left_shoulder", 1.0),), (0, 0, 1), 0.08),
    "right_shoulder_top": ((("right_shoulder", 1.0),), (0, 0, 1), 0.08),
    "left_chest": ((("left_shoulder", 0.4), ("sho", 0.3), ("left_hip", 0.3)), (1, 0, 0), 0.15),
    "right_chest": ((("right_shoulder", 0.4), ("sho", 0.3), ("right_hip", 0.3)), (1, 0, 0), 0.15),
    "left_upper_arm": ((("left_shoulder", 0.5), ("left_elbow", 0.5)), (0, 1, 0), 0.07),
    "right_upper_arm": ((("right_shoulder", 0.5), ("right_elbow", 0.5)), (0, -1, 0), 0.07),
    "left_elbow": ((("left_elbow", 1.0),), (-1, 0, 0), 0.06),
    "right_elbow": ((("right_elbow", 1.0),), (-1, 0, 0), 0.06),
    "left_forearm": ((("left_elbow", 0.5), ("left_wrist", 0.5)), (0, 1, 0), 0.06),
    "right_forearm": ((("right_elbow", 0.5), ("right_wrist", 0.5)), (0, -1, 0), 0.06),
    "left_wrist_out": ((("left_wrist", 1.0),), (0, 1, 0), 0.05),
    "right_wrist_out": ((("right_wrist", 1.0),), (0, -1, 0), 0.05),
    "left_wrist_in": ((("left_wrist", 1.0),), (0, -1, 0), 0.05),
    "right_wrist_in": ((("right_wrist", 1.0),), (0, 1, 0), 0.05),
    "left_hip_front": ((("left_hip", 1.0),), (1, 0.5, 0), 0.1),
    "right_hip_front": ((("right_hip", 1.0),), (1, -0.5, 0), 0.1),
    "left_thigh": ((("left_hip", 0.5), ("left_knee", 0.5)), (0, 1, 0), 0.09),
    "right_thigh": ((("right_hip", 0.5), ("right_knee", 0.5)), (0, -1, 0), 0.09),
    "left_knee": ((("left_knee", 1.0),), (1, 0, 0), 0.07),
    "right_knee": ((("right_knee", 1.0),), (1, 0, 0), 0.07),
    "left_shin": ((("left_knee", 0.5), ("left_ankle", 0.5)), (1, 0, 0), 0.07),
    "right_shin": ((("right_knee", 0.5), ("right_ankle", 0.5)), (1, 0, 0), 0.07),
    "left_ankle_out": ((("left_ankle", 1.0),), (0, 1, 0), 0.06),
    "right_ankle_out": ((("right_ankle", 1.0),), (0, -1, 0), 0.06),
    "left_heel": ((("left_heel", 1.0),), (-1, 0, 0), 0.06),
    "right_heel": ((("right_heel", 1.0),), (-1, 0, 0), 0.06),
    "left_toe": ((("left_big_toe", 1.0),), (1, 0, 0), 0.06),
    "right_toe": ((("right_big_toe", 1.0),), (1, 0, 0), 0.06),
}
MARKER_NAMES: tuple[str, ...] = tuple(MARKER_RULES)

# Marker vertex ids computed by :func:`select_marker_vertices` for the embedded default
# model, keyed by its vertex count (a different model gets computed ids).
STORED_MARKERS: dict[int, tuple[int, ...]] = {
    13718: (
        1024,
        7803,
        12091,
        5508,
        1491,
        1598,
        1875,
        4000,
        4351,
        4216,
        8053,
        1377,
        8448,
        1792,
        8350,
        1694,
        9988,
        3336,
        10100,
        3448,
        10517,
        3868,
        10550,
        3901,
        10930,
        4320,
        11083,
        4481,
        11217,
        4615,
        11350,
        4748,
        12937,
        6356,
        12921,
        6340,
        11579,
        4977,
    ),
}


def _named_point(kp: np.ndarray, name: str) -> np.ndarray:
    pairs = {
        "sho": ("left_shoulder", "right_shoulder"),
        "hip": ("left_hip", "right_hip"),
        "ear": ("left_ear", "right_ear"),
        "eye": ("left_eye", "right_eye"),
    }
    if name in pairs:
        a, b = pairs[name]
        return 0.5 * (kp[_K[a]] + kp[_K[b]])
    return kp[_K[name]]


def body_frame(keypoints: np.ndarray) -> np.ndarray:
    """Rows F (forward), L (left), U (up) of a person from COCO23 keypoints (23, 3)."""
    kp = np.asarray(keypoints, dtype=float)
    top = 0.5 * (_named_point(kp, "sho") + _named_point(kp, "ear"))
    feet = 0.5 * (kp[_K["left_ankle"]] + kp[_K["right_ankle"]])
    up = top - feet
    up /= np.linalg.norm(up)
    left = (
        kp[_K["left_hip"]]
        - kp[_K["right_hip"]]
        + kp[_K["left_shoulder"]]
        - kp[_K["right_shoulder"]]
    )
    left -= up * (left @ up)
    left /= np.linalg.norm(left)
    fwd = kp[_K["nose"]] - _named_point(kp, "ear")
    fwd -= up * (fwd @ up) + left * (fwd @ left)
    fwd /= np.linalg.norm(fwd)
    return np.stack([fwd, left, up])


def select_marker_vertices(
    vertices: np.ndarray, keypoints: np.ndarray, ray_tolerance: float = 0.02
) -> np.ndarray:
    """Marker vertex ids (38,) on a mesh (V, 3) with its COCO23 keypoints (23, 3) by rule.

    ray_tolerance: metres; vertices this close to the ray count as on it (dense meshes).
    """
    v = np.asarray(vertices, dtype=float)
    kp = np.asarray(keypoints, dtype=float)
    frame = body_frame(kp)
    out = []
    for anchor_terms, direction, radius in MARKER_RULES.values():
        anchor = sum(w * _named_point(kp, n) for n, w in anchor_terms)
        d = np.asarray(direction, float) @ frame
        d /= np.linalg.norm(d)
        rel = v - anchor
        proj = rel @ d
        perp = np.linalg.norm(rel - proj[:, None] * d, axis=1)
        # 1) where a ray from the anchor along d first leaves the body: the nearest vertex
        #    (along the ray) among those close to the ray, within reach
        on_ray = (proj > 0) & (proj <= max(radius, 0.2)) & (perp <= ray_tolerance)
        on_ray[out] = False
        if on_ray.any():
            out.append(int(np.flatnonzero(on_ray)[np.argmin(proj[on_ray])]))
            continue
        # 2) coarse meshes: the vertex within ``radius`` lying farthest along d
        dist = np.linalg.norm(rel, axis=1)
        near = dist <= radius
        if not near.any():
            near = dist <= dist.min() * 1.5
        score = np.where(near, proj, -np.inf)
        score[out] = -np.inf  # two rules may want one vertex
        out.append(int(np.argmax(score)))
    return np.asarray(out, dtype=np.int64)


def model_marker_vertices(model) -> np.ndarray:
    """The 38 marker vertex ids of a body model (stored for the default, else by rule)."""
    stored = STORED_MARKERS.get(model.num_vertices)
    if stored is not None and getattr(model, "name", "") == "default":
        return np.asarray(stored, dtype=np.int64)
    p, b, r, t = model.zero_params(1)
    out = model.forward(p, b, r, t)
    return select_marker_vertices(out.vertices[0], out.keypoints[0])


def marker_errors(
    pred_vertices: np.ndarray, gt_markers: np.ndarray, vertex_ids: np.ndarray
) -> np.ndarray:
    """Distance (..., M) metres from the true markers (..., M, 3) to pred_vertices[..., ids]."""
    pv = np.asarray(pred_vertices, dtype=float)[..., np.asarray(vertex_ids), :]
    return np.linalg.norm(pv - np.asarray(gt_markers, dtype=float), axis=-1)


def marker_error_stats(errors: np.ndarray) -> dict:
    """Mean and std in mm from per-frame marker errors (F, M) metres (NaN rows skipped)."""
    e = np.asarray(errors, dtype=float).reshape(len(errors), -1) * 1000.0
    e = e[np.isfinite(e).all(1)]
    if len(e) == 0:
        return {"mean": float("nan"), "std": float("nan"), "std_all": float("nan"), "frames": 0}
    per_frame = e.mean(1)
    return {
        "mean": float(e.mean()),
        "std": float(per_frame.std()),
        "std_all": float(e.std()),
        "frames": int(len(e)),
    }
