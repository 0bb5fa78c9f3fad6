"""Push interpenetrating bodies apart while staying close to given parameters.

Used to make synthetic ground truth physically valid (mocap retargeted onto a thicker
body leaves hands inside the partner's back), and usable on any fitted frame.

For one frame of P people with fixed shapes, minimise over every person's
``[pose_body, Rh, Th]``

    0.5 * ( keypoint_weight * sum_k |X_k - X0_k|^2
          + pose_weight * |pose_body - pose_body0|^2
          + sum over surface contacts of contact_weight * depth^2 )

(:mod:`closecap.fit.contact` rows, both directions of every pair) with
Levenberg-Marquardt from the given parameters. Keypoints anchor where each body is;
the pose term keeps the unobserved twists (a hand turning about the wrist) near the
original. Units: metres, radians; weights per squared metre / radian.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from closecap.body import BodyModel
from closecap.fit import collision, contact
from closecap.fit.solver import levenberg_marquardt


@dataclass(frozen=True)
class SeparationConfig:
    """keypoint_weight (per m^2), pose_weight (per rad^2), contact_weight (per m^2 of depth
    and surface point), sphere_weight (per m^2 of overlap of the keypoint spheres of
    :mod:`closecap.fit.collision`, inscribed in the body: they give deep penetrations, a
    forearm through a head, one consistent way out, where the surface rows of both sides
    of the limb cancel), margin (m): points are pushed this far outside; samples: surface
    points per body; iterations: at most this many solver steps per frame."""

    keypoint_weight: float = 1.0e3
    pose_weight: float = 100.0
    contact_weight: float = 1.0e6
    sphere_weight: float = 1.0e6
    margin: float = 0.004
    samples: int = 3000
    max_depth: float = 0.08
    iterations: int = 30


@dataclass(frozen=True)
class Separation:
    """Result for one frame: poses (P, J*3), Rh (P, 3), Th (P, 3); proxy depth before/after
    (metres); keypoint motion (P, 23) metres; solver iterations."""

    poses: np.ndarray
    Rh: np.ndarray
    Th: np.ndarray
    depth_before: float
    depth_after: float
    keypoint_motion: np.ndarray
    iterations: int


def _max_depth(proxy, posed, num: int) -> float:
    return max(
        (
            contact.max_penetration(proxy, posed, a, b)
            for a in range(num)
            for b in range(a + 1, num)
        ),
        default=0.0,
    )


def separate_bodies(
    model: BodyModel,
    poses,
    betas,
    Rh,
    Th,
    config: SeparationConfig | None = None,
    start: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> Separation:
    """Separate the P bodies of one frame; poses (P, J*3), betas (P, nb), Rh, Th (P, 3).

    start: (poses, Rh, Th) to start the solver from instead of the given parameters (e.g.
    the previous frame's correction applied to this frame: deep penetrations are easier
    to leave the way they came in). The root joint's rotation (poses[:, :3]) is kept as
    given. Frames without contact (from either point) return the input unchanged.
    """
    cfg = config or SeparationConfig()
    poses, betas, Rh, Th = (np.atleast_2d(np.asarray(a, float)) for a in (poses, betas, Rh, Th))
    P, J3 = poses.shape
    nb = betas.shape[1]
    D = J3 - 3
    blk = D + 6
    proxy = contact.surface_proxy(model, cfg.samples)
    posed0 = contact.pose_surface(proxy, poses, betas, Rh, Th)
    before = _max_depth(proxy, posed0, P)
    X0 = np.asarray(model.keypoints(poses, betas, Rh, Th))
    if before <= 0.0:
        return Separation(poses, Rh, Th, 0.0, 0.0, np.zeros(X0.shape[:2]), 0)
    if start is None:
        start = (poses, Rh, Th)
    # local columns [pose_body, Rh, Th] of the model's [poses, betas, Rh, Th]
    cols = np.r_[3:J3, J3 + nb : J3 + nb + 6]
    root = poses[:, :3]
    radii = collision.model_radii(model)
    pose0 = poses[:, 3:]

    def unpack(x):
        b = x.reshape(P, blk)
        return np.concatenate([root, b[:, :D]], axis=1), b[:, D : D + 3], b[:, D + 3 :]

    def evaluate(x):
        ps, rh, th = unpack(x)
        X, dX = model.keypoints_jacobian(ps, betas, rh, th)
        dX = np.asarray(dX)[..., cols]  # (P, K, 3, blk)
        H = np.zeros((P * blk, P * blk))
        g = np.zeros(P * blk)
        e = np.asarray(X) - X0
        wk, wp = cfg.keypoint_weight, cfg.pose_weight
        cost = 0.5 * wk * float(np.sum(e * e)) + 0.5 * wp * float(np.sum((ps[:, 3:] - pose0) ** 2))
        for u in range(P):
            s = slice(u * blk, (u + 1) * blk)
            Ju = dX[u].reshape(-1, blk)
            H[s, s] += wk * Ju.T @ Ju
            g[s] += wk * Ju.T @ e[u].reshape(-1)
            idx = np.arange(u * blk, u * blk + D)
            H[idx, idx] += wp
            g[idx] += wp * (ps[u, 3:] - pose0[u])
        posed = contact.pose_surface(proxy, ps, betas, rh, th)
        centres, dcentres = collision.sphere_centres(np.asarray(X), dX)
        for a in range(P):
            for b in range(a + 1, P):
                r, Ja, Jb = contact.contact_rows(
                    proxy,
                    posed,
                    a,
                    b,
                    cfg.contact_weight,
                    cfg.margin,
                    cfg.max_depth,
                    False,
                    False,
                    gate=False,
                )
                rs, Jas, Jbs = collision.collision_rows(
                    centres[a], dcentres[a], centres[b], dcentres[b], cfg.sphere_weight, radii=radii
                )
                r = np.concatenate([r, rs])
                if r.size == 0:
                    continue
                Ja = np.concatenate([Ja[:, cols], Jas])
                Jb = np.concatenate([Jb[:, cols], Jbs])
                sa, sb = slice(a * blk, (a + 1) * blk), slice(b * blk, (b + 1) * blk)
                H[sa, sa] += Ja.T @ Ja
                H[sb, sb] += Jb.T @ Jb
                H[sa, sb] += Ja.T @ Jb
                H[sb, sa] += Jb.T @ Ja
                g[sa] += Ja.T @ r
                g[sb] += Jb.T @ r
                cost += 0.5 * float(r @ r)
        return cost, H, g

    x0 = np.concatenate([np.atleast_2d(start[0])[:, 3:], start[1], start[2]], axis=1).reshape(-1)
    res = levenberg_marquardt(
        evaluate, x0, max_iterations=cfg.iterations, step_tol=1e-7, cost_rtol=1e-6
    )
    ps, rh, th = unpack(res.x)
    after = _max_depth(proxy, contact.pose_surface(proxy, ps, betas, rh, th), P)
    X = np.asarray(model.keypoints(ps, betas, rh, th))
    return Separation(ps, rh, th, before, after, np.linalg.norm(X - X0, axis=-1), res.iterations)


def separate_motion(model: BodyModel, poses, betas, Rh, Th, config: SeparationConfig | None = None):
    """Separate P bodies over F frames, frame by frame, each frame's solver started from the
    previous frame's correction (rotation vectors and translations added: corrections are
    small). poses (P, F, J*3), betas (P, nb), Rh and Th (P, F, 3).

    Returns corrected (poses, Rh, Th) of the same shapes and the per-frame
    :class:`Separation` list.
    """
    poses, Rh, Th = (np.array(a, dtype=float) for a in (poses, Rh, Th))
    betas = np.asarray(betas, float)
    out_p, out_r, out_t = poses.copy(), Rh.copy(), Th.copy()
    delta = None
    results = []
    for f in range(poses.shape[1]):
        start = None
        if delta is not None:
            start = (poses[:, f] + delta[0], Rh[:, f] + delta[1], Th[:, f] + delta[2])
        res = separate_bodies(model, poses[:, f], betas, Rh[:, f], Th[:, f], config, start)
        out_p[:, f], out_r[:, f], out_t[:, f] = res.poses, res.Rh, res.Th
        moved = res.iterations > 0
        delta = (res.poses - poses[:, f], res.Rh - Rh[:, f], res.Th - Th[:, f]) if moved else None
        results.append(res)
    return out_p, out_r, out_t, results
