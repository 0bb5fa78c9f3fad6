"""Stacked parameters of a rig of V cameras, for batched projection and triangulation."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from closecap.cameras.camera import Camera, project
from closecap.cameras.lens import (
    _distort_fisheye,
    _distort_pinhole,
    _pinhole_coeffs,
    _undistort_fisheye,
    _undistort_pinhole,
)


@dataclass(frozen=True)
class _Rig:
    """Stacked camera parameters of V views for batched triangulation."""

    Rt: np.ndarray  # (V, 3, 4) world -> camera
    Kp: np.ndarray  # (5, V, 1) fx, fy, cx, cy, skew
    focal: np.ndarray  # (V, 1) mean focal length: normalized -> pixel error scale
    pinhole: np.ndarray  # (Vd,) indices of distorted pinhole views
    coeffs: np.ndarray  # (Vd, 1, 8) their coefficients
    fisheye: tuple[int, ...]


# Stacked parameters of recently used rigs, keyed by the cameras' identities. Cameras
# are immutable (frozen, read-only arrays) and the entry holds them, so an id cannot be
# reused while cached. Stacking 12 cameras costs more than triangulating 23 points.
_RIG_CACHE: dict[tuple[int, ...], tuple[tuple[Camera, ...], _Rig]] = {}
_RIG_CACHE_SIZE = 16


def _rig(cams: Sequence[Camera]) -> _Rig:
    key = tuple(map(id, cams))
    hit = _RIG_CACHE.get(key)
    if hit is not None:
        return hit[1]
    rig = _stack_rig(cams)
    if len(_RIG_CACHE) >= _RIG_CACHE_SIZE:
        _RIG_CACHE.pop(next(iter(_RIG_CACHE)))
    _RIG_CACHE[key] = (tuple(cams), rig)
    return rig


def _stack_rig(cams: Sequence[Camera]) -> _Rig:
    Rt = np.stack([np.hstack([c.R, c.t[:, None]]) for c in cams])
    Ks = np.stack([c.K for c in cams])
    Kp = np.stack([Ks[:, 0, 0], Ks[:, 1, 1], Ks[:, 0, 2], Ks[:, 1, 2], Ks[:, 0, 1]])[..., None]
    pin = [i for i, c in enumerate(cams) if c.model == "pinhole" and c.dist.any()]
    coeffs = np.array([_pinhole_coeffs(cams[i].dist) for i in pin]).reshape(len(pin), 1, 8)
    fish = tuple(i for i, c in enumerate(cams) if c.model == "fisheye")
    focal = 0.5 * (Kp[0] + Kp[1])
    for a in (Rt, Kp, focal, coeffs):
        a.setflags(write=False)
    return _Rig(Rt, Kp, focal, np.array(pin, dtype=int), coeffs, fish)


def _normalized(cams: Sequence[Camera], rig: _Rig, px: np.ndarray) -> np.ndarray:
    """(V, N, 2) distorted pixels -> ideal normalized coordinates (V, N, 2)."""
    fx, fy, cx, cy, s = rig.Kp
    y = (px[..., 1] - cy) / fy
    x = (px[..., 0] - cx - s * y) / fx
    out = np.stack([x, y], axis=-1)
    if rig.pinhole.size:
        # one batched Newton solve for every distorted pinhole view at once
        out[rig.pinhole] = _undistort_pinhole(out[rig.pinhole], rig.coeffs)
    for i in rig.fisheye:
        out[i] = _undistort_fisheye(out[i], cams[i].dist)
    return out


def project_rig(cams: Sequence[Camera], X: np.ndarray) -> np.ndarray:
    """Project world points X (N, 3) into every camera: (V, N, 2) pixels (NaN behind).

    All views in one batch: the same numbers as :func:`project` per camera.
    """
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or len(cams) == 0:
        return np.stack([project(c, X) for c in cams])
    rig = _rig(cams)
    Xc = X @ np.swapaxes(rig.Rt[:, :, :3], 1, 2) + rig.Rt[:, None, :, 3]  # (V, N, 3)
    z = Xc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = Xc[..., :2] / np.where(z > 0, z, np.nan)[..., None]
    if rig.pinhole.size:
        xy[rig.pinhole] = _distort_pinhole(xy[rig.pinhole], rig.coeffs)
    for i in rig.fisheye:
        xy[i] = _distort_fisheye(xy[i], cams[i].dist)
    fx, fy, cx, cy, sk = rig.Kp
    return np.stack([fx * xy[..., 0] + sk * xy[..., 1] + cx, fy * xy[..., 1] + cy], axis=-1)


def undistort_rig(cams: Sequence[Camera], px: np.ndarray) -> np.ndarray:
    """Distorted pixels (V, N, 2) of V views -> ideal pixels (V, N, 2), each view with its
    own K and no distortion; all views in one batch (as :func:`undistort_pixels` per view).
    """
    px = np.asarray(px, dtype=np.float64)
    if px.ndim != 3 or px.shape[0] != len(cams) or px.shape[2] != 2:
        raise ValueError(f"px must have shape (V={len(cams)}, N, 2), got {px.shape}")
    rig = _rig(cams)
    xy = _normalized(cams, rig, px)
    fx, fy, cx, cy, sk = rig.Kp
    return np.stack([fx * xy[..., 0] + sk * xy[..., 1] + cx, fy * xy[..., 1] + cy], axis=-1)
