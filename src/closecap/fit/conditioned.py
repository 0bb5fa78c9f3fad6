"""The triangulated skeleton as a data term for people seen by few views, weighted by how
well each joint's rays determine it (beyond the paper).

With two or three views the 2D data term alone leaves the fitted body free to slide along
the directions the rays do not see (along the baseline of two opposite cameras), and the
warm-started fit drifts there with the temporal prior; the tracker's triangulated points
hold the same information, but as fixed targets they anchor the well-seen directions of
every joint at once. Each joint's target is therefore weighted by the geometry of its
rays: for the views v that see keypoint k (confidence ``c_v``), the information of the
triangulated point is ``M_k = sum_v c_v (I - u_v u_v^T) / d_v^2`` (``u_v`` the unit ray
from camera v's centre to the point, ``d_v`` its length in metres, i.e. the inverse
covariance of the point for isotropic pixel noise up to a factor). Its eigenvalues
``lambda_i`` relative to the largest give a per-direction weight
``min(1, lambda_i / (rel * lambda_max))``: directions seen about as well as the best one
keep the full weight, a direction the rays leave open (nearly parallel rays, or one view:
its ray) gets a weight in proportion to its information, down to 0.

Rows: ``sqrt(w c_k) L_k rho(X_k - S_k)`` with ``L_k = V diag(sqrt(weights)) V^T`` (the
eigenvectors V of ``M_k``), ``rho`` the Geman-McClure square-root residual (sigma metres)
and ``c_k`` the skeleton point's confidence; ``w`` per squared metre. Only units with
1 to ``FitConfig.sparse.skeleton_max_views`` views get rows, and only in stages that fit
the 2D data (``data_weight > 0``). :class:`RaySkeletonTarget` gives the same units the same
rows in the pure 3D stage instead of the isotropic skeleton term
(``FitConfig.sparse.skeleton_rays_init``).
"""

from __future__ import annotations

import numpy as np

from closecap.fit.config import Stage
from closecap.fit.robust import gm_sqrt_residual
from closecap.fit.terms import push_through


def ray_metric(points: np.ndarray, centers: np.ndarray, conf: np.ndarray, rel: float) -> np.ndarray:
    """Per-keypoint square-root weights L (B, K, 3, 3) (module docstring).

    points: (B, K, 3) triangulated keypoints, metres (world); centers: (V, 3) camera
    centres, metres; conf: (B, V, K) the views' confidences (0 = not seen); rel: the
    fraction of the largest eigenvalue from which a direction has the full weight.
    A keypoint no view sees gets L = 0.
    """
    d = points[:, None] - centers[None, :, None]  # (B, V, K, 3)
    n2 = np.maximum(np.einsum("bvki,bvki->bvk", d, d), 1e-12)
    u = d / np.sqrt(n2)[..., None]
    c = np.where(conf > 0, conf, 0.0) / n2  # (B, V, K)
    eye = np.eye(3)
    M = np.einsum("bvk,bvkij->bkij", c, eye - u[..., :, None] * u[..., None, :])
    lam, vec = np.linalg.eigh(M)  # ascending
    top = lam[..., -1:]
    w = np.where(top > 0, np.clip(lam / np.maximum(rel * top, 1e-300), 0.0, 1.0), 0.0)
    return np.einsum("bkij,bkj,bklj->bkil", vec, np.sqrt(w), vec)


class ConditionedSkeletonTerm:
    """Skeleton targets weighted by their rays' geometry (module docstring).

    skeleton: (B, K, 4) metres + confidence (0 = missing, also for units without rows);
    metric: (B, K, 3, 3) from :func:`ray_metric`; sigma_m: Geman-McClure sigma, metres;
    w: weight per squared metre, in the stages that fit the 2D data.
    """

    name = "conditioned_skeleton"

    def __init__(self, skeleton: np.ndarray, metric: np.ndarray, sigma_m: float, w: float):
        self.points, self.conf = skeleton[..., :3], skeleton[..., 3]
        self.L, self.sigma_m, self.w = metric, float(sigma_m), float(w)

    def weight(self, stage: Stage) -> float:
        return self.w if stage.data_weight > 0 else 0.0

    def add(self, at, weight: float, ne) -> float:
        r3, G3 = gm_sqrt_residual(at.X - self.points, self.sigma_m)
        s = np.sqrt(weight * self.conf)[..., None, None] * self.L
        r = np.matmul(s, r3[..., None])[..., 0]
        if ne is None:
            return 0.5 * float(np.sum(r * r))
        G = np.matmul(s, G3)
        C = np.matmul(G.transpose(0, 1, 3, 2), G)
        c = np.matmul(G.transpose(0, 1, 3, 2), r[..., None])[..., 0]
        assert at.dX is not None  # ne given: the derivatives were computed
        ne.add_local(*push_through(C, c, at.dX))
        return 0.5 * float(np.sum(r * r))


class RaySkeletonTarget(ConditionedSkeletonTerm):
    """The pure 3D stage's skeleton target (``Stage.skeleton_weight``, the stage that
    places a person fitted from scratch and the sequence shape's samples) with each joint
    weighted by its rays' geometry as above, for the units seen by few views: the depth the
    rays leave open (along the baseline of two opposite cameras) is not pulled onto the
    triangulation's error there (0.05-0.15 m), which can put a limb on the wrong side along
    it; the pose prior holds that direction instead. Same arguments; ``w`` is unused (the
    stage's weight applies)."""

    name = "skeleton_rays"

    def weight(self, stage: Stage) -> float:
        return stage.skeleton_weight
