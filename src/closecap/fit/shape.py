"""One body shape per person per sequence.

From a window of buffered frames, up to ``shape_samples`` frames of a person
are picked (spread over the window, among the frames with the most views) and
fitted *jointly*: every frame has its own pose, Rh and Th, and one shape vector
is shared by all of them. Poses differ between frames, so the shared shape is
far better constrained than any single frame's (bone lengths are seen from
several articulations and the noise of one frame averages out).
"""

from __future__ import annotations

import numpy as np

from closecap.body import BodyModel
from closecap.body.prior import JointLimitPrior
from closecap.cameras import Rig
from closecap.fit.config import FitConfig
from closecap.fit.energy import EnergyTerm
from closecap.fit.frame import PersonObs, fit_from_scratch


def select_samples(observations: list[PersonObs], count: int) -> list[PersonObs]:
    """Up to ``count`` observations spread over time, preferring those with many views."""
    if len(observations) <= count:
        return list(observations)
    best = max(p.num_views for p in observations)
    good = [p for p in observations if p.num_views >= best - 1]
    if len(good) < count:
        good = sorted(observations, key=lambda p: -p.num_views)[: max(count, 1)]
        good.sort(key=lambda p: p.frame)
    idx = np.linspace(0, len(good) - 1, count).round().astype(int)
    return [good[i] for i in sorted(set(idx.tolist()))]


def estimate_shape(
    model: BodyModel,
    rig: Rig,
    prior: EnergyTerm | None,
    observations: list[PersonObs],
    config: FitConfig,
    joint_limits: JointLimitPrior | None = None,
    height: float | None = None,
) -> tuple[np.ndarray, dict]:
    """Shared betas (nb,) of one person and the fitted blocks of the sampled frames.

    height: the person's standing height in metres when known (``--person-height``): the
    shape keeps it (:class:`closecap.fit.energy.ShapePrior`).

    Returns betas and {frame: block (D+6,)} for the frames used (handy warm starts).
    """
    samples = select_samples(observations, max(1, config.shape_samples))
    betas, blocks, _, _ = fit_from_scratch(
        model, rig, prior, samples, None, config, joint_limits=joint_limits, height=height
    )
    return betas, {p.frame: blocks[i] for i, p in enumerate(samples)}
