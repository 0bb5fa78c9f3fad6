"""A detector-like 2D noise model: what a multi-person 2D pose detector would list.

Input: the true 2D keypoints of every person in one view and their visibility codes
(:mod:`closecap.eval.occlusion`). Output: the unordered list of detections (``Person2D``)
and, for evaluation, the true identity of each listed detection (-1 = false positive).

Per person and view, in this order (all rates are probabilities, see :class:`NoiseConfig`):

1. A person with fewer than ``min_visible_keypoints`` keypoints inside the image, or
   dropped with ``miss_rate``, is not listed.
2. Every keypoint gets Gaussian noise with std ``sigma * size * kappa_k`` where ``size``
   is the person's 2D height (box of the true keypoints, pixels) and ``kappa_k`` the
   COCO per-keypoint OKS sigmas normalised to mean 1 (hips noisier than eyes).
3. Visible keypoints get confidence ~ U(conf_visible); self-occluded keypoints keep
   their position but get U(conf_self); keypoints occluded by another person are
   shifted by ``occluded_shift * size`` (std) and get U(conf_occluded), or are missing
   (confidence 0) with ``occluded_drop``; keypoints outside the image are missing.
4. Outliers: with ``outlier_rate`` per keypoint, the keypoint jumps to a uniform point
   of the person's box grown by 50 % (a wrong limb), keeping a plausible confidence.
5. Left/right swap of the whole person with ``swap_rate`` (``COCO23_FLIP``).
6. False positives: ``false_positive_rate`` per view is the expected number of extra
   people: a copy of one listed person's pose, shrunk and moved elsewhere in the image,
   with low confidence.
7. The list is shuffled (``shuffle``).

Deterministic given the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from closecap.eval.occlusion import OCCLUDED, OUTSIDE, SELF_OCCLUDED, VISIBLE
from closecap.keypoints import COCO23_FLIP, NUM_KEYPOINTS
from closecap.types import Person2D

# COCO OKS sigmas (nose, eyes, ears, shoulders, elbows, wrists, hips, knees, ankles) and
# the COCO-WholeBody foot sigmas (big toe, small toe, heel).
_OKS = np.array(
    [
        0.026,
        0.025,
        0.025,
        0.035,
        0.035,
        0.079,
        0.079,
        0.072,
        0.072,
        0.062,
        0.062,
        0.107,
        0.107,
        0.087,
        0.087,
        0.089,
        0.089,
        0.068,
        0.066,
        0.066,
        0.068,
        0.066,
        0.066,
    ]
)
KAPPA = _OKS / _OKS.mean()


@dataclass(frozen=True)
class NoiseConfig:
    """Parameters of the 2D noise model (see the module docstring for their use)."""

    sigma: float = 0.012  # keypoint noise std as a fraction of person height
    conf_visible: tuple[float, float] = (0.65, 0.95)
    conf_self: tuple[float, float] = (0.35, 0.75)
    conf_occluded: tuple[float, float] = (0.05, 0.35)
    occluded_shift: float = 0.06  # fraction of person height
    occluded_drop: float = 0.3
    outlier_rate: float = 0.01
    swap_rate: float = 0.02
    miss_rate: float = 0.02
    false_positive_rate: float = 0.05
    min_visible_keypoints: int = 4
    shuffle: bool = True

    @classmethod
    def clean(cls) -> NoiseConfig:
        """No noise at all: true positions, confidence 1 where visible, fixed order."""
        return cls(
            sigma=0.0,
            conf_visible=(1.0, 1.0),
            conf_self=(1.0, 1.0),
            conf_occluded=(1.0, 1.0),
            occluded_shift=0.0,
            occluded_drop=0.0,
            outlier_rate=0.0,
            swap_rate=0.0,
            miss_rate=0.0,
            false_positive_rate=0.0,
            min_visible_keypoints=1,
            shuffle=False,
        )

    @classmethod
    def preset(cls, name: str) -> NoiseConfig:
        """ "clean", "default" or "hard" (twice the rates and noise)."""
        if name == "clean":
            return cls.clean()
        if name == "default":
            return cls()
        if name == "hard":
            return cls(
                sigma=0.02,
                occluded_drop=0.4,
                outlier_rate=0.03,
                swap_rate=0.05,
                miss_rate=0.05,
                false_positive_rate=0.15,
            )
        raise ValueError(f"unknown noise preset {name!r} (clean, default, hard)")


def _box(xy: np.ndarray) -> np.ndarray:
    return np.concatenate([xy.min(0), xy.max(0)])


def noisy_person(
    xy: np.ndarray, vis: np.ndarray, cfg: NoiseConfig, rng: np.random.Generator
) -> np.ndarray | None:
    """One person's detected keypoints (K, 3) from true pixels xy (K, 2) and codes vis (K,).

    Returns None when the person is not listed (too few keypoints in the image, or missed).
    """
    K = len(xy)
    inside = vis != OUTSIDE
    if inside.sum() < cfg.min_visible_keypoints or rng.random() < cfg.miss_rate:
        return None
    box = _box(xy[inside])
    size = max(box[3] - box[1], box[2] - box[0], 1.0)
    kappa = KAPPA[:K] if K <= len(KAPPA) else np.ones(K)
    out = np.zeros((K, 3))
    out[:, :2] = xy + rng.normal(size=(K, 2)) * (cfg.sigma * size * kappa)[:, None]
    conf = np.zeros(K)
    for code, rngs in (
        (VISIBLE, cfg.conf_visible),
        (SELF_OCCLUDED, cfg.conf_self),
        (OCCLUDED, cfg.conf_occluded),
    ):
        m = vis == code
        conf[m] = rng.uniform(*rngs, size=m.sum())
    occ = vis == OCCLUDED
    out[occ, :2] += rng.normal(size=(occ.sum(), 2)) * cfg.occluded_shift * size
    drop = occ & (rng.random(K) < cfg.occluded_drop)
    conf[drop] = 0.0
    conf[~inside] = 0.0
    out_l = (rng.random(K) < cfg.outlier_rate) & (conf > 0)
    if out_l.any():
        c = 0.5 * (box[:2] + box[2:])
        half = 0.75 * (box[2:] - box[:2]) + 1.0
        out[out_l, :2] = c + rng.uniform(-1, 1, size=(out_l.sum(), 2)) * half
        conf[out_l] = rng.uniform(*cfg.conf_self, size=out_l.sum())
    out[:, 2] = conf
    if rng.random() < cfg.swap_rate and K == NUM_KEYPOINTS:
        out = out[list(COCO23_FLIP)]
    out[out[:, 2] == 0, :2] = 0.0  # missing keypoints: x, y meaningless, write zeros
    return out


def false_positive(
    template: np.ndarray, width: int, height: int, rng: np.random.Generator
) -> np.ndarray:
    """A fake person: a listed person's pose, scaled by 0.4-0.8, moved to a random place."""
    kp = template.copy()
    ok = kp[:, 2] > 0
    if not ok.any():
        return kp
    c = kp[ok, :2].mean(0)
    s = rng.uniform(0.4, 0.8)
    dest = rng.uniform([0.1 * width, 0.1 * height], [0.9 * width, 0.9 * height])
    kp[ok, :2] = (kp[ok, :2] - c) * s + dest
    kp[ok, 2] = rng.uniform(0.05, 0.4, size=ok.sum())
    return kp


def view_detections(
    xy: np.ndarray,
    vis: np.ndarray,
    width: int,
    height: int,
    cfg: NoiseConfig,
    rng: np.random.Generator,
) -> tuple[tuple[Person2D, ...], np.ndarray]:
    """The detector's list for one view.

    xy: (P, K, 2) true pixels of the P people; vis: (P, K) visibility codes.
    Returns (people, true_ids): the listed detections in detector order and the true
    person index of each (-1 for a false positive), (D,) int.
    """
    listed: list[np.ndarray] = []
    ids: list[int] = []
    for p in range(len(xy)):
        kp = noisy_person(np.asarray(xy[p], float), np.asarray(vis[p]), cfg, rng)
        if kp is not None:
            listed.append(kp)
            ids.append(p)
    n_fp = rng.poisson(cfg.false_positive_rate) if cfg.false_positive_rate > 0 else 0
    for _ in range(n_fp if listed else 0):
        listed.append(false_positive(listed[rng.integers(len(listed))], width, height, rng))
        ids.append(-1)
    order = rng.permutation(len(listed)) if cfg.shuffle else np.arange(len(listed))
    people = []
    for i in order:
        kp = listed[i]
        ok = kp[:, 2] > 0
        box = _box(kp[ok, :2]) if ok.any() else np.zeros(4)
        pad = 0.1 * (box[2:] - box[:2])
        box = np.concatenate([box[:2] - pad, box[2:] + pad])
        score = float(kp[ok, 2].mean()) if ok.any() else 0.0
        people.append(Person2D(keypoints=kp, box=box, score=score))
    return tuple(people), np.asarray(ids, dtype=int)[order] if ids else np.zeros(0, int)
