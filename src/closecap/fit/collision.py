"""Interpenetration between people: spheres attached to the body keypoints.

Each body is approximated by ``S`` spheres whose centres are fixed linear
combinations of the model's COCO23 keypoints (points along the limbs, two
points beyond each wrist for the hand, a grid over the torso quad, the head),
so their Jacobians come straight from the
keypoint Jacobian: ``dc = W dX``. Radii are chosen a little *inside* an adult
body (metres), so that bodies may touch and only real overlap is penalised.

For two people ``a`` and ``b`` every sphere pair with overlap
``o = r_i + r_j - margin - |c_i - c_j| > 0`` gives one residual row
``sqrt(w) * o`` with Jacobians ``-sqrt(w) n^T dc_i`` (for a) and
``+sqrt(w) n^T dc_j`` (for b), ``n = (c_i - c_j) / |c_i - c_j|``. The squared
hinge is C1, which Gauss-Newton handles well.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from closecap.body import BodyModel
from closecap.keypoints import COCO23_NAMES, NUM_KEYPOINTS

_IDX = {n: i for i, n in enumerate(COCO23_NAMES)}


def _sphere_table() -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    rows: list[dict[int, float]] = []
    radii: list[float] = []
    names: list[str] = []

    def add(name: str, weights: dict[str, float], radius: float) -> None:
        rows.append({_IDX[k]: w for k, w in weights.items()})
        radii.append(radius)
        names.append(name)

    add("head", {"left_ear": 0.5, "right_ear": 0.5}, 0.085)
    add("neck", {"left_shoulder": 0.5, "right_shoulder": 0.5}, 0.07)
    # torso: bilinear grid over the shoulders-hips quad
    for a in (0.2, 0.5, 0.8):  # left -> right
        for b in (0.2, 0.5, 0.8):  # shoulders -> hips
            add(
                f"torso_{a}_{b}",
                {
                    "left_shoulder": (1 - a) * (1 - b),
                    "right_shoulder": a * (1 - b),
                    "left_hip": (1 - a) * b,
                    "right_hip": a * b,
                },
                0.09,
            )
    for side in ("left", "right"):
        sh, el, wr = f"{side}_shoulder", f"{side}_elbow", f"{side}_wrist"
        hp, kn, an = f"{side}_hip", f"{side}_knee", f"{side}_ankle"
        for t in (0.3, 0.65):
            add(f"{side}_upper_arm_{t}", {sh: 1 - t, el: t}, 0.045)
        for t, r in ((0.0, 0.04), (0.35, 0.035), (0.7, 0.032), (1.0, 0.03)):
            add(f"{side}_forearm_{t}", {el: 1 - t, wr: t}, r)
        # the hand has no keypoint: extrapolate along the forearm (weights sum to 1)
        for t, r in ((1.2, 0.035), (1.4, 0.035)):
            add(f"{side}_hand_{t}", {el: 1 - t, wr: t}, r)
        for t, r in ((0.2, 0.075), (0.45, 0.065), (0.7, 0.058), (0.95, 0.05)):
            add(f"{side}_thigh_{t}", {hp: 1 - t, kn: t}, r)
        for t, r in ((0.25, 0.048), (0.5, 0.043), (0.75, 0.037)):
            add(f"{side}_calf_{t}", {kn: 1 - t, an: t}, r)
        add(f"{side}_foot", {f"{side}_heel": 0.5, f"{side}_big_toe": 0.5}, 0.035)
    W = np.zeros((len(rows), NUM_KEYPOINTS))
    for s, row in enumerate(rows):
        for k, w in row.items():
            W[s, k] = w
    return W, np.asarray(radii), tuple(names)


SPHERE_WEIGHTS, SPHERE_RADII, SPHERE_NAMES = _sphere_table()
"""(S, 23) keypoint weights of each sphere centre, (S,) radii in metres, names."""


def sphere_centres(X: np.ndarray, dX: np.ndarray | None = None):
    """Sphere centres: X (B, 23, 3) -> (B, S, 3) [and dX (B, 23, 3, P) -> (B, S, 3, P)]."""
    c = np.matmul(SPHERE_WEIGHTS, X)
    if dX is None:
        return c
    b, k, _, p = dX.shape
    dc = np.matmul(SPHERE_WEIGHTS, dX.reshape(b, k, 3 * p)).reshape(b, -1, 3, p)
    return c, dc


def model_radii(model: BodyModel, shrink: float = 0.005, min_fraction: float = 0.6) -> np.ndarray:
    """Sphere radii (S,) fitted to a body model's mean-shape rest mesh, metres.

    Each default radius is reduced to the distance from the sphere centre to the
    nearest mesh vertex minus ``shrink`` (so the sphere stays inside that body), but
    not below ``min_fraction`` of the default (inner geometry such as eyes or teeth
    makes the nearest vertex of the head misleadingly close). Measured on the default
    model (1.67 m): the defaults poked out by 0.4-1.8 cm on limbs and feet.
    """

    J, nb = int(model.num_joints), int(model.num_betas)
    out = model.forward(np.zeros((1, J * 3)), np.zeros((1, nb)), np.zeros((1, 3)), np.zeros((1, 3)))
    assert out.vertices is not None  # forward(vertices=True)
    verts = np.asarray(out.vertices[0])
    centres = sphere_centres(np.asarray(out.keypoints))[0]
    depth, _ = cKDTree(verts).query(centres)
    return np.clip(depth - shrink, min_fraction * SPHERE_RADII, SPHERE_RADII)


def overlap_pairs(
    ca: np.ndarray, cb: np.ndarray, margin: float = 0.0, radii: np.ndarray | None = None
):
    """Overlapping sphere pairs of two bodies with centres ca, cb (S, 3).

    radii: (S,) sphere radii (default :data:`SPHERE_RADII`).
    Returns (i, j, overlap (A,), n (A, 3) unit vectors from cb[j] to ca[i]).
    """
    rad = SPHERE_RADII if radii is None else radii
    diff = ca[:, None, :] - cb[None, :, :]
    d = np.linalg.norm(diff, axis=-1)
    over = rad[:, None] + rad[None, :] - margin - d
    i, j = np.nonzero(over > 0)
    dd = np.maximum(d[i, j], 1e-9)
    return i, j, over[i, j], diff[i, j] / dd[:, None]


def collision_rows(
    ca: np.ndarray,
    dca: np.ndarray,
    cb: np.ndarray,
    dcb: np.ndarray,
    weight: float,
    margin: float = 0.0,
    radii: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residual rows of the overlap penalty between two bodies.

    ca, cb: (S, 3) sphere centres; dca, dcb: (S, 3, P) their Jacobians w.r.t. each body's
    parameters. Returns r (A,), Ja (A, P), Jb (A, P); A = number of overlapping pairs.
    """
    i, j, over, n = overlap_pairs(ca, cb, margin, radii)
    sw = np.sqrt(weight)
    r = sw * over
    Ja = -sw * np.einsum("ad,adp->ap", n, dca[i])
    Jb = sw * np.einsum("ad,adp->ap", n, dcb[j])
    return r, Ja, Jb


def max_overlap(
    Xa: np.ndarray, Xb: np.ndarray, margin: float = 0.0, radii: np.ndarray | None = None
) -> float:
    """Deepest sphere overlap (metres, 0 if none) between bodies with keypoints (23, 3)."""
    ca = sphere_centres(Xa[None])[0]
    cb = sphere_centres(Xb[None])[0]
    _, _, over, _ = overlap_pairs(ca, cb, margin, radii)
    return float(over.max()) if over.size else 0.0
