"""Priors for feet the detector does not see (beyond the paper).

A COCO-17 detector (YOLO) gives ankles but no toes or heels: the rotations of the ankle
and of the toe joint then change no observed keypoint and only the priors place the
foot. With the generic pose prior alone (0.5 rad per component) the foot wobbles (toe
direction +-30 degrees on the Pose2Sim demo) and follows small changes of the rest
(two calibrations of the same take: toes 10-13 cm apart).

:class:`NeutralFootPrior`: for a foot none of whose toe and heel points (COCO23 17-19,
20-22) has a detection in any view, the ankle's and the toe joint's axis-angle
components get Gaussian rows ``theta / sigma`` (``PriorConfig.foot_pose_sigma``, radians)
on top of the pose prior, at the pose prior's stage weight: the foot keeps its rest
angle to the shin (pointing along the shin's plane, no twist).

:class:`LegPlaneTerm`: such a foot points along the plane of its hip, knee and ankle: a
row ``sqrt(w) (thigh x shin) . foot / (|thigh| |shin| |foot|)`` (``PriorConfig.
foot_plane_weight``), the sine of the knee's bend times the sine of the foot's angle to the
plane, through the ankle and toe joints' columns only (the foot turns into the leg's plane;
the leg does not turn to the foot). A straight leg has no plane and no pull. The sequence
fitter adds it to the per-frame (warm) fits only.

:class:`FlatFootTerm`: a planted foot (:func:`closecap.fit.motion.planted_points`) whose
toes and heel are not detected keeps its sole parallel to the floor: rows ``sqrt(w)
((X_toe - X_heel) . up - d_rest)`` for its big and small toe, ``d_rest`` the same height
difference on the rest body standing upright (the toe points lie about 2 cm below the
heel point on the default model), metres.
"""

from __future__ import annotations

import numpy as np

from closecap.body.height import up_axis_index
from closecap.fit.motion import FEET
from closecap.keypoints import COCO23_NAMES

# per foot (left, right): the COCO23 toe and heel points, the heel last (fit.motion.FEET
# without the ankle)
FOOT_POINTS = tuple(foot[1:] for foot in FEET)
# per foot: the SMPL joints whose rotations move only these points
FOOT_JOINTS = (("left_ankle", "left_foot"), ("right_ankle", "right_foot"))


def unseen_feet(conf: np.ndarray) -> np.ndarray:
    """(B, 2) bool: per unit the feet (left, right) none of whose toe and heel points is
    detected in any view; conf (B, V, K) the units' confidences (0 = unused)."""
    c = np.asarray(conf, float)
    if c.shape[-1] <= FOOT_POINTS[1][-1]:
        return np.ones((len(c), 2), bool)
    return np.stack([~(c[:, :, list(pts)] > 0).any(axis=(1, 2)) for pts in FOOT_POINTS], axis=1)


def foot_pose_columns(joint_names) -> list[np.ndarray] | None:
    """Per foot the pose_body columns (6,) of its ankle and toe joints (pose_body leaves
    out the root), or None when the model lacks these joints."""
    names = list(joint_names)
    out = []
    for pair in FOOT_JOINTS:
        if not all(n in names for n in pair):
            return None
        out.append(np.concatenate([np.arange(3) + 3 * (names.index(n) - 1) for n in pair]))
    return out


class NeutralFootPrior:
    """Gaussian rows on the ankle and toe joint rotations of unseen feet (module docstring).

    mask (B, D): 1 on the pose_body columns of the unseen feet's joints, else 0; sigma:
    radians; ``block``: the width of a unit block (D + 6).
    """

    name = "foot_pose_prior"

    def __init__(self, mask: np.ndarray, sigma: float, block: int):
        self.mask, self.sigma, self.block = np.asarray(mask, float), float(sigma), int(block)

    @classmethod
    def for_units(cls, joint_names, conf: np.ndarray, sigma: float, block: int):
        """The prior of units with confidences conf (B, V, K), or None when no foot is
        unseen, sigma is 0 or the model has no ankle and toe joints."""
        cols = foot_pose_columns(joint_names)
        if sigma <= 0 or cols is None:
            return None
        unseen = unseen_feet(conf)
        if not unseen.any():
            return None
        mask = np.zeros((len(unseen), block - 6))
        for f, c in enumerate(cols):
            mask[np.ix_(unseen[:, f], c)] = 1.0
        return cls(mask, sigma, block)

    def weight(self, stage) -> float:
        return stage.pose_prior_weight

    def add(self, at, weight: float, ne) -> float:
        pw = np.zeros((len(self.mask), self.block))
        pw[:, : self.mask.shape[1]] = (weight / self.sigma**2) * self.mask
        pg = pw * at.blocks
        if ne is not None:
            ne.add_diagonal(pw, pg)
        return 0.5 * float(np.sum(pg * at.blocks))


def rest_sole(model) -> np.ndarray:
    """(2, 2) metres: per foot (left, right), its big and small toe points' height above
    its heel point on the mean-shape rest body (zero pose, the model's up axis)."""
    nj = int(model.num_joints)
    X = np.asarray(
        model.keypoints(
            np.zeros((1, nj * 3)),
            np.zeros((1, model.num_betas)),
            np.zeros((1, 3)),
            np.zeros((1, 3)),
        )[0],
        float,
    )
    axis = up_axis_index(model)
    return np.array([[X[t, axis] - X[pts[-1], axis] for t in pts[:-1]] for pts in FOOT_POINTS])


class FlatFootTerm:
    """Soles of planted unseen feet parallel to the floor (module docstring).

    feet (B, 2) bool: the feet held flat; up (3,) world up; rest (2, 2) metres
    (:func:`rest_sole`); w: weight per squared metre; cols: per foot the pose_body columns
    of its ankle and toe joints (:func:`foot_pose_columns`), the only columns the rows move
    (the foot turns flat, the leg does not tilt to it), or None for all columns.
    """

    name = "foot_flat"

    def __init__(self, feet: np.ndarray, up: np.ndarray, rest: np.ndarray, w: float, cols=None):
        self.feet, self.up, self.rest, self.w = np.asarray(feet, bool), up, rest, float(w)
        self.cols = cols

    def weight(self, stage) -> float:
        return self.w if stage.data_weight > 0 else 0.0

    def add(self, at, weight: float, ne) -> float:
        cost = 0.0
        H = g = None
        for f, pts in enumerate(FOOT_POINTS):
            on = self.feet[:, f]
            if not on.any():
                continue
            heel = pts[-1]
            s = np.sqrt(weight) * on  # (B,)
            for i, toe in enumerate(pts[:-1]):
                r = s * ((at.X[:, toe] - at.X[:, heel]) @ self.up - self.rest[f, i])  # (B,)
                cost += 0.5 * float(np.sum(r * r))
                if ne is None:
                    continue
                J = s[:, None] * np.einsum("j,bjp->bp", self.up, at.dX[:, toe] - at.dX[:, heel])
                if self.cols is not None:
                    keep = np.zeros(J.shape[1], bool)
                    keep[self.cols[f]] = True
                    J = np.where(keep, J, 0.0)
                dH, dg = J[:, :, None] * J[:, None, :], J * r[:, None]
                H, g = (dH, dg) if H is None else (H + dH, g + dg)
        if ne is not None and H is not None:
            ne.add_local(H, g)
        return cost


# per foot: hip, knee, ankle, big toe, small toe, heel (COCO23)
LEG_POINTS = tuple(
    (COCO23_NAMES.index(f"{side}_hip"), COCO23_NAMES.index(f"{side}_knee"), *foot)
    for side, foot in zip(("left", "right"), FEET, strict=True)
)


class LegPlaneTerm:
    """Unseen feet point along the plane of their leg (module docstring).

    feet (B, 2) bool: the feet (left, right) with rows; cols: per foot the pose_body
    columns of its ankle and toe joints (:func:`foot_pose_columns`), the only columns the
    rows move (the leg is taken as given: the foot turns into its plane, the leg does not
    turn to the foot); w: weight. The rows are divided by |thigh| |shin| |foot|, taken at
    the first point evaluated (the lengths are the shape's: they do not change with the
    pose).
    """

    name = "leg_plane"

    def __init__(self, feet: np.ndarray, cols: list[np.ndarray], w: float):
        self.feet, self.cols, self.w = np.asarray(feet, bool), cols, float(w)
        self.scale: np.ndarray | None = None

    @classmethod
    def for_units(cls, joint_names, conf: np.ndarray, w: float):
        """The term of units with confidences conf (B, V, K); None when off, no foot is
        unseen or the model has no ankle and toe joints."""
        feet = unseen_feet(conf)
        cols = foot_pose_columns(joint_names)
        if w <= 0 or not feet.any() or cols is None:
            return None
        return cls(feet, cols, w)

    def _lengths(self, X: np.ndarray) -> np.ndarray:
        scale = np.ones(self.feet.shape)
        for f, (hip, knee, ankle, big, small, heel) in enumerate(LEG_POINTS):
            a = np.linalg.norm(X[:, knee] - X[:, hip], axis=1)
            b = np.linalg.norm(X[:, ankle] - X[:, knee], axis=1)
            c = np.linalg.norm(0.5 * (X[:, big] + X[:, small]) - X[:, heel], axis=1)
            scale[:, f] = 1.0 / np.maximum(a * b * c, 1e-6)
        return scale

    def weight(self, stage) -> float:
        return self.w if stage.data_weight > 0 else 0.0

    def add(self, at, weight: float, ne) -> float:
        if self.scale is None:
            self.scale = self._lengths(at.X)
        cost = 0.0
        H = g = None
        for f, (hip, knee, ankle, big, small, heel) in enumerate(LEG_POINTS):
            on = self.feet[:, f]
            if not on.any():
                continue
            X = at.X
            a, b = X[:, knee] - X[:, hip], X[:, ankle] - X[:, knee]
            c = 0.5 * (X[:, big] + X[:, small]) - X[:, heel]
            s = np.sqrt(weight) * on * self.scale[:, f]  # (B,)
            r = s * np.einsum("bi,bi->b", np.cross(a, b), c)  # sin(bend) sin(angle to the plane)
            cost += 0.5 * float(np.sum(r * r))
            if ne is None:
                continue
            dc = np.cross(a, b)  # d (a x b).c / d c; the ankle and toe joints move c only
            cols = self.cols[f]
            dX = (0.5 * (at.dX[:, big] + at.dX[:, small]) - at.dX[:, heel])[..., cols]  # (B, 3, 6)
            J = np.zeros(at.dX.shape[::3])
            J[:, cols] = s[:, None] * np.einsum("bi,bip->bp", dc, dX)
            dH, dg = J[:, :, None] * J[:, None, :], J * r[:, None]
            H, g = (dH, dg) if H is None else (H + dH, g + dg)
        if ne is not None and H is not None:
            ne.add_local(H, g)
        return cost
