"""The :class:`Rig`: V calibrated cameras with every stacked constant their batched geometry
needs (projection, undistortion, epipolar geometry, triangulation), computed once."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from itertools import combinations
from typing import Literal

import numpy as np

from closecap.cameras import triangulation as tri
from closecap.cameras.camera import Camera
from closecap.cameras.epipolar import fundamental_matrix, symmetric_distance
from closecap.cameras.lens import (
    _distort_fisheye,
    _distort_pinhole,
    _pinhole_coeffs,
    _undistort_fisheye,
    _undistort_pinhole,
)

Method = Literal["dlt", "ransac", "trimmed"]


@dataclass(frozen=True, eq=False)
class Rig:
    """V calibrated cameras and their stacked parameters (OpenCV convention, world metres).

    Build it once per calibration, ``Rig.from_cameras(cams)`` (or ``Rig(cams)``); every
    array is read-only and derived from ``cameras`` in the constructor (no state is kept
    anywhere else).

    cameras: the V cameras, in view order. names: their names.
    K: (V, 3, 3) intrinsics. Rt: (V, 3, 4) world-to-camera ``[R | t]``.
    focal: (V,) mean focal length ``(fx + fy) / 2`` in pixels (pixel errors = normalized
        errors x focal).
    M, m: (V, 3, 3) ``K R`` and (V, 3) ``K t``, the ideal pinhole projection
        ``p = M X + m``, ideal pixel ``p[:2] / p[2]`` (what the fit's Jacobian uses).
    F: (V, V, 3, 3) fundamental matrices for ideal pixels, ``x_b^T F[a, b] x_a = 0``, each
        of unit Frobenius norm (``F[a, a] = 0``).
    distorted: (Vd,) indices of the views with lens distortion.
    basis: (V, 4, 12) constants of the DLT normal equations
        (:func:`~closecap.cameras.triangulation.dlt_basis`).
    pairs: (C, 2) all view pairs ``a < b``, in lexicographic order.
    P_cat: (4, 3 V) with ``(X @ P_cat[:3] + P_cat[3]).reshape(N, 3, V)`` the camera
        coordinates of points X (N, 3) in every view (one product; x, y and z each a
        contiguous (N, V) block). trimmed_basis: (4 V, 12) ``basis`` in the layout of
        :func:`~closecap.cameras.triangulation.trimmed`.
    """

    cameras: tuple[Camera, ...]
    names: tuple[str, ...] = field(init=False)
    K: np.ndarray = field(init=False, repr=False)
    Rt: np.ndarray = field(init=False, repr=False)
    focal: np.ndarray = field(init=False, repr=False)
    M: np.ndarray = field(init=False, repr=False)
    m: np.ndarray = field(init=False, repr=False)
    F: np.ndarray = field(init=False, repr=False)
    distorted: np.ndarray = field(init=False, repr=False)
    basis: np.ndarray = field(init=False, repr=False)
    pairs: np.ndarray = field(init=False, repr=False)
    # (V, 2) principal points and focal lengths, (V,) skew / fx, for pixels <-> normalized
    _center: np.ndarray = field(init=False, repr=False)
    _fxy: np.ndarray = field(init=False, repr=False)
    _skew: np.ndarray = field(init=False, repr=False)
    _has_skew: bool = field(init=False, repr=False)
    # (V, 8) pinhole coefficients (zero for undistorted and fisheye views), the distorted
    # pinhole and the fisheye views
    _coeffs: np.ndarray = field(init=False, repr=False)
    _pinhole: np.ndarray = field(init=False, repr=False)
    _pin_coeffs: np.ndarray = field(init=False, repr=False)
    _is_pinhole: np.ndarray = field(init=False, repr=False)
    _fisheye: tuple[int, ...] = field(init=False, repr=False)
    # (V, 3, 3) R^T and (V, 1, 3) t, for points in rows
    _R_T: np.ndarray = field(init=False, repr=False)
    _t: np.ndarray = field(init=False, repr=False)
    P_cat: np.ndarray = field(init=False, repr=False)
    trimmed_basis: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        cams = tuple(self.cameras)
        if not cams or not all(isinstance(c, Camera) for c in cams):
            raise ValueError("a Rig needs one or more closecap.cameras.Camera")
        V = len(cams)
        K = np.stack([c.K for c in cams])
        Rt = np.stack([np.hstack([c.R, c.t[:, None]]) for c in cams])
        F = np.zeros((V, V, 3, 3))
        for a, b in combinations(range(V), 2):
            F[a, b] = fundamental_matrix(cams[a], cams[b])
            F[b, a] = fundamental_matrix(cams[b], cams[a])
        pin = [v for v, c in enumerate(cams) if c.model == "pinhole" and c.dist.any()]
        fish = tuple(v for v, c in enumerate(cams) if c.model == "fisheye")
        coeffs = np.zeros((V, 8))
        for v in pin:
            coeffs[v] = _pinhole_coeffs(cams[v].dist)
        basis = tri.dlt_basis(Rt)
        values = dict(
            names=tuple(c.name for c in cams),
            K=K,
            Rt=Rt,
            focal=0.5 * (K[:, 0, 0] + K[:, 1, 1]),
            M=K @ Rt[:, :, :3],
            m=(K @ Rt[:, :, 3:])[..., 0],
            F=F,
            distorted=np.array(sorted(pin + list(fish)), dtype=int),
            basis=basis,
            pairs=np.array(list(combinations(range(V), 2)), dtype=int).reshape(-1, 2),
            _center=np.ascontiguousarray(K[:, :2, 2]),
            _fxy=np.stack([K[:, 0, 0], K[:, 1, 1]], 1),
            _skew=K[:, 0, 1] / K[:, 0, 0],
            _has_skew=bool(K[:, 0, 1].any()),
            _coeffs=coeffs,
            _pinhole=np.array(pin, dtype=int),
            _pin_coeffs=coeffs[pin].reshape(len(pin), 1, 8),
            _is_pinhole=np.isin(np.arange(V), pin),
            _fisheye=fish,
            _R_T=np.ascontiguousarray(Rt[:, :, :3].transpose(0, 2, 1)),
            _t=Rt[:, None, :, 3].copy(),
            P_cat=np.ascontiguousarray(Rt.transpose(2, 1, 0).reshape(4, 3 * V)),
            trimmed_basis=tri.trimmed_layout(basis),
        )
        object.__setattr__(self, "cameras", cams)
        for key, value in values.items():
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            object.__setattr__(self, key, value)

    @classmethod
    def from_cameras(cls, cams: Rig | Sequence[Camera]) -> Rig:
        """The rig of the cameras ``cams`` (``cams`` itself if it is a Rig already)."""
        return cams if isinstance(cams, Rig) else cls(tuple(cams))

    def __len__(self) -> int:
        return len(self.cameras)

    def __iter__(self) -> Iterator[Camera]:
        return iter(self.cameras)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Rig):
            return NotImplemented
        return self.cameras == other.cameras

    __hash__ = None  # type: ignore[assignment]

    # ------------------------------------------------------------------ pixels
    def _rows(self, a: np.ndarray, views: np.ndarray | None, nd: int) -> np.ndarray:
        """Per-view constants a (V, *tail) for the rows of an array of nd dims ending in tail."""
        a = a if views is None else a[views]
        return a.reshape((len(a),) + (1,) * (nd - a.ndim) + a.shape[1:])

    def normalize(
        self, px: np.ndarray, views: np.ndarray | None = None, distorted: bool = True
    ) -> np.ndarray:
        """Pixels -> ideal normalized coordinates ``(x_cam / z, y_cam / z)``.

        px: (V, ..., 2), one row per view, or with ``views`` (R,) the view of each row of
        px (R, ..., 2). distorted: the pixels are distorted image pixels (lens distortion
        is removed, Newton's method); False: they are ideal pixels already.
        """
        px = np.asarray(px, dtype=np.float64)
        self._check_rows(px, views)
        out = (px - self._rows(self._center, views, px.ndim)) / self._rows(
            self._fxy, views, px.ndim
        )
        if self._has_skew:
            out[..., 0] -= self._rows(self._skew, views, px.ndim - 1) * out[..., 1]
        if not distorted or not self.distorted.size:
            return out
        if views is None:
            pin, c = self._pinhole, self._pin_coeffs
        else:
            views = np.asarray(views)
            pin = np.flatnonzero(self._is_pinhole[views])
            c = self._coeffs[views[pin]]
        if pin.size:
            # one batched Newton solve for every row of a distorted pinhole view
            c = c.reshape((pin.size,) + (1,) * (px.ndim - 2) + (8,))
            out[pin] = _undistort_pinhole(out[pin], c)
        for v in self._fisheye:
            rows = v if views is None else views == v
            out[rows] = _undistort_fisheye(out[rows], self.cameras[v].dist)
        return out

    def to_pixels(self, xy: np.ndarray, views: np.ndarray | None = None) -> np.ndarray:
        """Ideal normalized coordinates (V, ..., 2) (or rows of ``views``) -> ideal pixels."""
        xy = np.asarray(xy, dtype=np.float64)
        f, c = self._rows(self._fxy, views, xy.ndim), self._rows(self._center, views, xy.ndim)
        out = xy * f + c
        if self._has_skew:
            s = self._rows(self._skew * self._fxy[:, 0], views, xy.ndim - 1)
            out[..., 0] += s * xy[..., 1]
        return out

    def undistort(self, px: np.ndarray, views: np.ndarray | None = None) -> np.ndarray:
        """Distorted pixels (V, ..., 2) (or rows of ``views``) -> ideal pixels, each view
        with its own K and no distortion (as :func:`~closecap.cameras.undistort_pixels`)."""
        px = np.asarray(px, dtype=np.float64)
        if not self.distorted.size:
            self._check_rows(px, views)
            return px.copy()
        return self.to_pixels(self.normalize(px, views), views)

    def _check_rows(self, px: np.ndarray, views: np.ndarray | None) -> None:
        rows = len(self) if views is None else len(views)
        if px.ndim < 2 or px.shape[0] != rows or px.shape[-1] != 2:
            raise ValueError(f"pixels must have shape ({rows}, ..., 2), got {px.shape}")

    def project(self, X: np.ndarray, distorted: bool = True) -> np.ndarray:
        """World points (..., N, 3), metres -> pixels (..., V, N, 2) in every view.

        distorted: image pixels through each lens (as :func:`~closecap.cameras.project`);
        False: ideal pinhole pixels ``K [R | t] X``. NaN for points on or behind a camera
        plane.
        """
        X = np.asarray(X, dtype=np.float64)
        Xc = X[..., None, :, :] @ self._R_T + self._t  # (..., V, N, 3)
        z = Xc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = Xc[..., :2] / np.where(z > 0, z, np.nan)[..., None]
        if distorted and self._pinhole.size:  # views on axis -3
            pin = self._pinhole
            xy[..., pin, :, :] = _distort_pinhole(xy[..., pin, :, :], self._pin_coeffs)
        for v in self._fisheye if distorted else ():
            xy[..., v, :, :] = _distort_fisheye(xy[..., v, :, :], self.cameras[v].dist)
        px = xy * self._fxy[:, None] + self._center[:, None]
        if self._has_skew:
            px[..., 0] += (self._skew * self._fxy[:, 0])[:, None] * xy[..., 1]
        return px

    def reprojection_errors(self, X: np.ndarray, points2d: np.ndarray) -> np.ndarray:
        """Pixel distance (V, N) between the projections of X (N, 3+) and points2d
        (V, N, 2+), distorted pixels; NaN where the point is behind a camera or not finite."""
        proj = self.project(np.asarray(X)[:, :3])
        return np.linalg.norm(proj - np.asarray(points2d)[..., :2], axis=-1)

    # ------------------------------------------------------------- epipolar
    def fundamental(self, a: int, b: int) -> np.ndarray:
        """(3, 3) fundamental matrix of views a, b for ideal pixels: ``x_b^T F x_a = 0``."""
        return self.F[a, b]

    def epipolar_distance(
        self, a: int, b: int, xa: np.ndarray, xb: np.ndarray, normalized: bool = False
    ) -> np.ndarray:
        """Symmetric point-to-epipolar-line distance (...,) of xa (..., 2) in view a and
        xb (..., 2) in view b, both ideal (undistorted) pixels: the mean of the distance of
        xb to the line ``F xa`` and of xa to the line ``F^T xb``. Pixels, or with
        ``normalized`` each distance divided by the focal length of its view."""
        if normalized:
            return symmetric_distance(self.F[a, b], xa, xb, 1 / self.focal[a], 1 / self.focal[b])
        return symmetric_distance(self.F[a, b], xa, xb)

    # --------------------------------------------------------- triangulation
    def triangulate(
        self,
        points2d: np.ndarray,
        method: Method = "dlt",
        threshold_px: float = 20.0,
        sigma_px: float = 10.0,
        iterations: int = 2,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Triangulate N points seen in the V views.

        points2d: (V, N, 3) x, y in distorted pixels and a confidence; views with
        confidence <= 0 (or non-finite values) are unused, others weighted by it.
        method: ``"dlt"`` confidence-weighted linear triangulation of every view;
        ``"ransac"`` rejects outlier views exhaustively over view pairs
        (:func:`~closecap.cameras.triangulation.ransac`); ``"trimmed"`` drops the worst
        view up to ``iterations`` times while it is farther than ``threshold_px``
        (:func:`~closecap.cameras.triangulation.trimmed`: cheaper, for data whose gross
        outliers are gone).

        Returns (N, 4): xyz in world metres and a quality in [0, 1], the mean confidence
        of the inlier views times ``exp(-rms^2 / (2 sigma_px^2))`` of their reprojection
        error (pixels, on the undistorted image), 0 where the point lies behind an inlier
        camera; and the inliers (V, N) bool. A point with fewer than two (inlier) views
        gets xyz NaN, quality 0 and no inliers.
        """
        points2d = np.asarray(points2d, dtype=np.float64)
        if points2d.ndim != 3 or points2d.shape[2] != 3 or points2d.shape[0] != len(self):
            raise ValueError(
                f"points2d must have shape (V={len(self)}, N, 3), got {points2d.shape}"
            )
        finite = np.isfinite(points2d).all(-1)
        conf = np.where(finite, np.clip(points2d[..., 2], 0.0, None), 0.0)
        nxy = self.normalize(np.where(finite[..., None], points2d[..., :2], 0.0))
        return self.triangulate_normalized(
            nxy, conf, method, threshold_px, sigma_px, iterations, layout="views"
        )

    def triangulate_normalized(
        self,
        nxy: np.ndarray,
        conf: np.ndarray,
        method: Method = "dlt",
        threshold_px: float = 20.0,
        sigma_px: float = 10.0,
        iterations: int = 2,
        layout: Literal["views", "points"] = "views",
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`triangulate` from ideal normalized coordinates (:meth:`normalize`).

        layout ``"views"``: nxy (V, N, 2), conf (V, N), inliers (V, N) as
        :meth:`triangulate`; ``"points"``: nxy (N, V, 2), conf (N, V), inliers (N, V) (the
        layout trimmed triangulation works in). nxy must be finite where conf > 0.
        """
        native = "points" if method == "trimmed" else "views"  # the kernel's layout
        if layout != native:
            nxy, conf = nxy.transpose(1, 0, 2), conf.T
        if method == "trimmed":
            X, inl = tri.trimmed(self, nxy, conf, threshold_px, iterations, sigma_px)
        elif method == "ransac":
            X, inl = tri.ransac(self, nxy, conf, threshold_px, sigma_px)
        elif method == "dlt":
            X, inl = tri.dlt(self, nxy, conf, sigma_px)
        else:
            raise ValueError(f"unknown triangulation method {method!r}")
        return X, (inl if layout == native else inl.T)
