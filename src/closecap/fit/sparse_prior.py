"""The pose prior chosen per person-frame by the number of views that see it (beyond the
paper).

The default mode's zero-mean Gaussian prior keeps the limb twist that keypoints do not see
at rest, which is right while the views pin every joint's position; with two views the
depth of a joint that one view alone sees (one dancer hidden by the partner in the other
view), or the depth along the baseline of two opposite cameras, is left to the prior, and
the Gaussian pulls every joint towards the rest pose equally, plausible or not. The GMM
(:class:`closecap.body.prior.GMMPosePrior`, the paper's E_theta, trained on the default
model's joints) scores how people actually bend, so the person-frames seen by at most
``FitConfig.sparse.gmm_max_views`` views get its rows, and all others keep the (per unit
scaled) Gaussian.
"""

from __future__ import annotations

import numpy as np

from closecap.body.prior import GMMPosePrior
from closecap.errors import CloseCapError
from closecap.fit.config import FitConfig, Stage
from closecap.fit.energy import EnergyTerm, GaussianPosePrior, ResidualPosePrior


class ViewSwitchedPosePrior:
    """Gaussian rows (``dense``) for some units and a residual prior's rows (``sparse``,
    e.g. the GMM) for the others, the units of one problem chosen by their view count.

    dense: the Gaussian prior; sparse: the prior of the units seen by at most
    ``max_views`` views; few: (B,) bool, the units that take ``sparse`` (None until
    :meth:`for_units` binds the term to a problem's units: then every unit takes
    ``dense``); scales: (B,) the dense rows' per-unit factors, or None.
    """

    name = "pose_prior"

    def __init__(
        self,
        dense: GaussianPosePrior,
        sparse: ResidualPosePrior,
        max_views: int,
        few: np.ndarray | None = None,
        scales: np.ndarray | None = None,
    ):
        self.dense, self.sparse, self.max_views = dense, sparse, int(max_views)
        self.few = None if few is None else np.asarray(few, bool)
        self.scales = scales

    def for_units(self, views: np.ndarray, scales: np.ndarray) -> ViewSwitchedPosePrior:
        """The term for a problem whose units are seen by ``views`` (B,) views (0 =
        unknown: the dense prior), the dense rows scaled by ``scales`` (B,)."""
        views = np.asarray(views, int)
        few = (views > 0) & (views <= self.max_views)
        return ViewSwitchedPosePrior(self.dense, self.sparse, self.max_views, few, scales)

    def weight(self, stage: Stage) -> float:
        return stage.pose_prior_weight

    def add(self, at, weight: float, ne) -> float:
        B = at.blocks.shape[0]
        few = np.zeros(B, bool) if self.few is None else self.few
        base = np.ones(B) if self.scales is None else np.asarray(self.scales, float)
        cost = 0.0
        if not few.all():  # the Gaussian, switched off (scale 0) on the sparse units
            gauss = GaussianPosePrior(self.dense.dim, self.dense.sigma, np.where(few, 0.0, base))
            cost += gauss.add(at, weight, ne)
        if few.any():  # the residual prior's rows on the sparse units only
            cost += ResidualPosePrior(self.sparse.prior, np.nonzero(few)[0]).add(at, weight, ne)
        return cost


def sparse_pose_prior(config: FitConfig, base: EnergyTerm | None) -> EnergyTerm | None:
    """``base`` (the config's pose prior term) switched to the GMM for the person-frames
    seen by at most ``config.sparse.gmm_max_views`` views, where ``base`` is the Gaussian
    and the shipped GMM has its dimension (the default model's joints); else ``base`` itself."""
    n = config.sparse.gmm_max_views
    if n <= 0 or config.mode != "default" or not isinstance(base, GaussianPosePrior):
        return base
    try:
        gmm = GMMPosePrior.load("default")
    except CloseCapError:
        return base
    if gmm.dim != base.dim:
        return base
    return ViewSwitchedPosePrior(base, ResidualPosePrior(gmm), n)
