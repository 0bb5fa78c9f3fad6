"""Pose priors with the residual forms least-squares solvers use.

Pose prior: a Gaussian mixture over the body joints' axis-angle rotations
(``pose_body`` = ``poses[:, 3:]``, the root excluded: ``D = 3 (J - 1)``), as in
SMPLify. Components ``k`` have weight ``w_k``, mean ``mu_k`` and precision
``P_k = L_k L_k^T`` (``L_k`` lower-triangular Cholesky factor). Per sample:

- :meth:`GMMPosePrior.energy` is the exact negative log-likelihood ``-log p``.
- :meth:`GMMPosePrior.residuals_and_jacobian` is the *max-mixture* residual:
  the best component ``k`` (lowest ``-log(w_k N_k)``) gives ``r = [L_k^T (theta -
  mu_k), sqrt(2 (c_k - c_min))]`` with ``c_k = -log w_k - log det L_k``, so
  ``0.5 |r|^2 = -log(w_k N(theta; mu_k, Sigma_k)) - c_min - D/2 log(2 pi)``: the
  component's negative log-likelihood up to one global constant. Its Jacobian is
  ``[L_k^T; 0]``; the choice of ``k`` is piecewise constant, as in SMPLify.

The default prior (``GMMPosePrior.load("default")``) was trained by
``tools/train_pose_prior.py`` on CMU mocap retargeted onto the default body
model; it only fits that model (the file records the model it was trained on).
SMPLify's ``gmm_08.pkl`` (keys ``means``, ``covars``, ``weights``; 69-D, SMPL)
loads with the same call for SMPL models, through a restricted unpickler that
admits NumPy arrays and plain containers only (``docs/security.md``); ``.npz``
files are read with ``allow_pickle=False``.

Joint-limit prior: hinge residuals on the flexion component of the knees' and
elbows' axis-angle (see :class:`JointLimitPrior`). The shape prior of Eq. 9 is
:class:`closecap.fit.energy.ShapePrior`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING
from zipfile import BadZipFile

import numpy as np

from closecap.errors import InputError
from closecap.safe_pickle import BYTES_GLOBALS, NUMPY_GLOBALS, load_restricted

if TYPE_CHECKING:  # annotations only: body.model needs no prior
    from closecap.body.model import BodyModel

ASSETS = Path(__file__).resolve().parent / "assets"
DEFAULT_POSE_PRIOR = ASSETS / "pose_prior_gmm8.npz"
# What a GMM pickle may name: NumPy arrays (and the latin1 bytes inside them);
# dicts, lists and numbers need no globals (docs/security.md).
GMM_PICKLE_GLOBALS = {**NUMPY_GLOBALS, **BYTES_GLOBALS}


@dataclass(frozen=True, eq=False)
class GMMPosePrior:
    """Gaussian mixture over body-joint axis-angles (module docstring).

    weights: (K,) summing to 1; means: (K, D) radians; precisions_cholesky: (K, D, D)
    lower-triangular ``L_k`` with precision ``L_k L_k^T``; meta: provenance.
    """

    weights: np.ndarray
    means: np.ndarray
    precisions_cholesky: np.ndarray
    meta: dict = field(default_factory=dict)

    @property
    def dim(self) -> int:
        return int(self.means.shape[1])

    @property
    def num_components(self) -> int:
        return int(self.means.shape[0])

    # ---- construction ------------------------------------------------------------------
    @classmethod
    def from_covariances(cls, weights, means, covariances, meta: dict | None = None):
        """Build from covariances (K, D, D) (each symmetric positive definite)."""
        cov = np.asarray(covariances, dtype=float)
        prec = np.linalg.inv(cov)
        prec = 0.5 * (prec + np.swapaxes(prec, 1, 2))
        L = np.linalg.cholesky(prec)
        w = np.asarray(weights, dtype=float)
        return cls(w / w.sum(), np.asarray(means, dtype=float), L, dict(meta or {}))

    @classmethod
    def load(cls, source: str | Path = "default") -> GMMPosePrior:
        """``"default"`` (the shipped prior), an ``.npz`` written by :meth:`save`, or
        SMPLify's ``gmm_08.pkl`` (``means``, ``covars``, ``weights``)."""
        path = DEFAULT_POSE_PRIOR if str(source) == "default" else Path(source)
        if not path.exists():
            raise InputError(
                "pose prior file not found",
                path=path,
                fix="pass 'default' or the path of a .npz / gmm_08.pkl prior",
            )
        if path.suffix == ".pkl":
            return cls._load_pkl(path)
        try:
            with np.load(path, allow_pickle=False) as d:
                meta = json.loads(str(d["meta"])) if "meta" in d else {}
                return cls(d["weights"], d["means"], d["precisions_cholesky"], meta)
        except (OSError, ValueError, KeyError, TypeError, AttributeError, BadZipFile) as err:
            raise InputError(
                f"cannot read pose prior: {err}",
                path=path,
                fix="expected keys weights, means, precisions_cholesky",
            ) from err

    @classmethod
    def _load_pkl(cls, path: Path) -> GMMPosePrior:
        """SMPLify's GMM pickle through a restricted unpickler (docs/security.md)."""
        fix = "expected a dict with means (K, D), covars (K, D, D), weights (K,)"
        data = load_restricted(path, GMM_PICKLE_GLOBALS, "SMPLify GMM pickle", fix)
        if not isinstance(data, dict):
            raise InputError("SMPLify GMM pickle does not hold a dict", path=path, fix=fix)
        data = {k.decode("latin1") if isinstance(k, bytes) else k: v for k, v in data.items()}
        try:
            w, mu, cov = (np.asarray(data[k], dtype=float) for k in ("weights", "means", "covars"))
            K, D = mu.shape
            if w.shape != (K,) or cov.shape != (K, D, D):
                raise ValueError(
                    f"weights {w.shape}, means {mu.shape}, covars {cov.shape} do not agree"
                )
            return cls.from_covariances(
                w, mu, cov, {"source": str(path), "format": "smplify gmm pkl"}
            )
        except (KeyError, TypeError, ValueError, np.linalg.LinAlgError) as err:
            raise InputError(f"cannot read SMPLify GMM pickle: {err}", path=path, fix=fix) from None

    def save(self, path: str | Path) -> None:
        """Write the ``.npz`` read by :meth:`load` (meta as a JSON string)."""
        np.savez(
            path,
            weights=self.weights,
            means=self.means,
            precisions_cholesky=self.precisions_cholesky,
            meta=json.dumps(self.meta, sort_keys=True),
        )

    def check_model(self, num_joints: int) -> None:
        """Raise when this prior does not fit a model with ``num_joints`` joints."""
        if self.dim != 3 * (num_joints - 1):
            raise InputError(
                f"pose prior is {self.dim}-D but the body model has {num_joints} joints "
                f"(needs {3 * (num_joints - 1)})",
                fix="use the prior trained for this body model, or none",
            )

    # ---- evaluation --------------------------------------------------------------------
    def _component_nll(self, pose_body: np.ndarray):
        """(B, K) per-component ``-log(w_k N_k)`` and (B, K, D) whitened offsets."""
        x = self._check(pose_body)
        L_all, muL, c = self._stacked
        # z_k = L_k^T (x - mu_k) = (x @ L_k - mu_k @ L_k) as rows: one BLAS call for all k
        z = (x @ L_all).reshape(len(x), self.num_components, self.dim) - muL  # (B, K, D)
        nll = 0.5 * np.einsum("bkd,bkd->bk", z, z) + c
        return nll, z

    @cached_property
    def _stacked(self):
        """(D, K*D) side-by-side ``L_k``, (K, D) ``mu_k @ L_k``, (K,) ``-log(w_k det L_k)``
        plus the Gaussian constant."""
        L = self.precisions_cholesky
        L_all = np.transpose(L, (1, 0, 2)).reshape(self.dim, -1)
        muL = np.einsum("kd,kde->ke", self.means, L)
        half_logdet = np.log(np.abs(np.diagonal(L, axis1=1, axis2=2))).sum(1)  # log det L_k
        c = -half_logdet - np.log(self.weights) + 0.5 * self.dim * np.log(2 * np.pi)
        return L_all, muL, c

    def log_likelihood(self, pose_body: np.ndarray) -> np.ndarray:
        """(B,) exact log-density of the mixture, nats."""
        nll, _ = self._component_nll(pose_body)
        m = (-nll).max(1, keepdims=True)
        return (m + np.log(np.exp(-nll - m).sum(1, keepdims=True)))[:, 0]

    def energy(self, pose_body: np.ndarray) -> np.ndarray:
        """(B,) negative log-likelihood ``-log p(theta)`` (exact mixture), nats."""
        return -self.log_likelihood(pose_body)

    def _offsets(self) -> np.ndarray:
        c = -np.log(self.weights) - np.log(
            np.abs(np.diagonal(self.precisions_cholesky, axis1=1, axis2=2))
        ).sum(1)
        return c - c.min()

    def best_component(self, pose_body: np.ndarray) -> np.ndarray:
        """(B,) index of the component with the lowest ``-log(w_k N_k)``."""
        nll, _ = self._component_nll(pose_body)
        return nll.argmin(1)

    def residuals_and_jacobian(self, pose_body: np.ndarray):
        """Max-mixture residuals (B, D + 1) and Jacobian (B, D + 1, D) (module docstring)."""
        nll, z = self._component_nll(pose_body)
        k = nll.argmin(1)
        B = z.shape[0]
        r = np.empty((B, self.dim + 1))
        r[:, : self.dim] = z[np.arange(B), k]
        r[:, self.dim] = np.sqrt(2.0 * self._offsets()[k])
        J = np.zeros((B, self.dim + 1, self.dim))
        J[:, : self.dim] = np.swapaxes(self.precisions_cholesky[k], 1, 2)
        return r, J

    def max_mixture_energy(self, pose_body: np.ndarray) -> np.ndarray:
        """(B,) ``min_k -log(w_k N_k)`` = ``0.5 |r|^2`` + the global constant."""
        nll, _ = self._component_nll(pose_body)
        return nll.min(1)

    def _check(self, pose_body) -> np.ndarray:
        x = np.asarray(pose_body, dtype=float)
        if x.ndim == 1:
            x = x[None]
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(f"pose_body must be (B, {self.dim}), got {x.shape}")
        return x


# ---------------------------------------------------------------------- joint-limit prior


@dataclass(frozen=True)
class JointLimitPrior:
    """Knees and elbows bend one way: hinge residuals on their flexion component.

    For each limited joint j with unit flexion axis ``a_j`` (in the parent's frame,
    which for an SMPL-layout model at rest is the model frame), ``s_j = a_j . theta_j``
    is the flexion angle relative to the rest pose. A straight limb has
    ``s_j = -phi_j``, with ``phi_j`` the limb's bend in the rest pose (an A-pose
    model's elbows are bent); bending further back than ``lower_j = -phi_j - margin``
    costs ``r_j = weight * min(s_j - lower_j, 0)``.

    Axes come from the model's rest joints (:meth:`from_rest_joints`), with
    forward = left x up from the hips and the spine:

    - a limb bent at rest by more than 10 degrees forwards (the right way) uses the
      normal of its two bones, ``a ~ parent bone x child bone``;
    - otherwise knees use ``a ~ forward x shin`` (flexion moves the ankle backwards)
      and elbows ``a ~ forearm x forward`` (flexion moves the wrist forwards), and
      ``phi`` is the signed rest bend about that axis.
    """

    joints: np.ndarray  # (L,) joint indices
    axes: np.ndarray  # (L, 3) unit flexion axes
    lower: np.ndarray  # (L,) lowest allowed flexion component, radians
    names: tuple[str, ...]
    num_joints: int
    weight: float = 1.0

    @classmethod
    def from_rest_joints(
        cls, rest: np.ndarray, joint_names, weight: float = 1.0, margin: float = 0.1
    ):
        """Build from rest joints (J, 3) and SMPL joint names (``left_/right_`` hip, knee,
        ankle, shoulder, elbow, wrist and ``neck``); margin: radians of allowed
        hyperextension past straight."""
        idx = {n: i for i, n in enumerate(joint_names)}
        need = [
            "left_hip",
            "right_hip",
            "left_knee",
            "right_knee",
            "left_ankle",
            "right_ankle",
            "left_shoulder",
            "right_shoulder",
            "left_elbow",
            "right_elbow",
            "left_wrist",
            "right_wrist",
            "neck",
        ]
        missing = [n for n in need if n not in idx]
        if missing:
            raise ValueError(f"joint-limit prior needs joints {missing}")
        rest = np.asarray(rest, dtype=float)
        pelvis = 0.5 * (rest[idx["left_hip"]] + rest[idx["right_hip"]])
        up = _unit(rest[idx["neck"]] - pelvis)
        left = rest[idx["left_hip"]] - rest[idx["right_hip"]]
        left = _unit(left - up * (left @ up))
        fwd = np.cross(left, up)
        joints, axes, lower, names = [], [], [], []
        for side in ("left", "right"):
            for top, mid, end, is_knee in (
                ("hip", "knee", "ankle", True),
                ("shoulder", "elbow", "wrist", False),
            ):
                p = _unit(rest[idx[f"{side}_{mid}"]] - rest[idx[f"{side}_{top}"]])
                c = _unit(rest[idx[f"{side}_{end}"]] - rest[idx[f"{side}_{mid}"]])
                a = _unit(np.cross(fwd, c) if is_knee else np.cross(c, fwd))
                bend = np.cross(p, c)
                if np.linalg.norm(bend) > np.sin(np.radians(10)) and bend @ a > 0:
                    a = _unit(bend)
                phi = np.arctan2(bend @ a, p @ c)  # rest bend about a, radians
                joints.append(idx[f"{side}_{mid}"])
                axes.append(a)
                lower.append(-phi - margin)
                names.append(f"{side}_{mid}")
        return cls(
            np.array(joints),
            np.array(axes),
            np.array(lower),
            tuple(names),
            len(joint_names),
            weight,
        )

    @classmethod
    def from_model(
        cls, model: BodyModel, weight: float = 1.0, margin: float = 0.1
    ) -> JointLimitPrior:
        """Rest joints at mean shape from the model's own forward (zero pose)."""
        J, nb = model.num_joints, model.num_betas
        out = model.forward(
            np.zeros((1, J * 3)), np.zeros((1, nb)), np.zeros((1, 3)), np.zeros((1, 3))
        )
        return cls.from_rest_joints(out.joints[0], model.joint_names, weight, margin)

    def flexion(self, poses: np.ndarray) -> np.ndarray:
        """(B, L) flexion components (radians, relative to rest) of the limited joints;
        poses (B, J*3)."""
        p = np.atleast_2d(np.asarray(poses, dtype=float)).reshape(-1, self.num_joints, 3)
        return np.einsum("bld,ld->bl", p[:, self.joints], self.axes)

    def active(self, poses: np.ndarray):
        """The hinges that are on (bent the wrong way): batch index (n,), limit index (n,),
        residual (n,) and its derivative (n, 3) with respect to that joint's 3 pose entries
        (the only ones a row depends on)."""
        s = self.flexion(poses) - self.lower
        b, li = np.nonzero(s < 0)
        return b, li, self.weight * s[b, li], self.weight * self.axes[li]

    def residuals_and_jacobian(self, poses: np.ndarray):
        """Residuals (B, L) and Jacobian (B, L, J*3) with respect to ``poses``."""
        B = np.atleast_2d(np.asarray(poses)).shape[0]
        L = len(self.joints)
        b, li, rows, grads = self.active(poses)
        r = np.zeros((B, L))
        r[b, li] = rows
        J = np.zeros((B, L, self.num_joints, 3))
        J[b, li, self.joints[li]] = grads
        return r, J.reshape(B, L, -1)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)
