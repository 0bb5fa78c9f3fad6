"""The :class:`Camera` type and single-camera geometry: projection, undistortion, rays.

Conventions: see :mod:`closecap.cameras`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from closecap.cameras.lens import _apply_K, _apply_K_inv, _distort, _undistort
from closecap.errors import CalibrationError

_PINHOLE_DIST_SIZES = (0, 4, 5, 8)
# A rotation is accepted when |R R^T - I| and |det R - 1| stay below this; calibration
# files often print rotations with 6-8 significant digits, so exact orthonormality is
# too strict. Accepted rotations are snapped to the nearest rotation (SVD).
_ROTATION_TOL = 1e-4
# Largest accepted image width or height, pixels (no camera or image format comes close).
MAX_IMAGE_SIDE = 100_000


def _printable(text: str) -> str:
    """Text with control characters escaped (error messages stay on one line)."""
    return "".join(ch if ch.isprintable() else ascii(ch)[1:-1] for ch in text)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Camera:
    """One calibrated camera (OpenCV convention, world in metres).

    name: the view name (matches a video / keypoint folder).
    K: (3, 3) intrinsics in pixels ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``.
    dist: (D,) distortion, OpenCV order (see module docstring); D in 0, 4, 5, 8 for
        ``"pinhole"``, 4 for ``"fisheye"``.
    R: (3, 3) world-to-camera rotation (orthonormal, det +1).
    t: (3,) world-to-camera translation, metres.
    width, height: image size in pixels, integers in 1..MAX_IMAGE_SIDE.
    model: ``"pinhole"`` or ``"fisheye"``.

    Invalid values raise :class:`closecap.errors.CalibrationError` naming the camera.
    Arrays are stored as read-only float64 copies.
    """

    name: str
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    model: str = "pinhole"

    def __post_init__(self) -> None:
        name = str(self.name)
        shown = _printable(name)

        def fail(msg: str, fix: str) -> CalibrationError:
            return CalibrationError(f"camera '{shown}': {_printable(msg)}", fix=fix)

        try:
            K = np.array(self.K, dtype=np.float64)
            dist = np.array(self.dist, dtype=np.float64).reshape(-1)
            R = np.array(self.R, dtype=np.float64)
            t = np.array(self.t, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError, OverflowError) as err:
            raise fail(f"non-numeric calibration values ({err})", "check the file") from err
        if K.shape != (3, 3):
            raise fail(f"K has shape {K.shape}, expected (3, 3)", "give a 3x3 camera matrix")
        if R.shape != (3, 3):
            raise fail(f"R has shape {R.shape}, expected (3, 3)", "give a 3x3 rotation")
        if t.shape != (3,):
            raise fail(f"t has shape {t.shape}, expected (3,)", "give a 3-vector translation")
        if self.model not in ("pinhole", "fisheye"):
            raise fail(f"unknown camera model '{self.model}'", "use 'pinhole' or 'fisheye'")
        sizes = _PINHOLE_DIST_SIZES if self.model == "pinhole" else (4,)
        if dist.size not in sizes:
            raise fail(
                f"{dist.size} distortion coefficients for a {self.model} camera",
                f"give {' or '.join(map(str, sizes))} coefficients",
            )
        for label, arr in (("K", K), ("dist", dist), ("R", R), ("t", t)):
            if not np.all(np.isfinite(arr)):
                raise fail(f"{label} contains NaN or infinite values", "recalibrate or fix it")
        if not (K[0, 0] > 0 and K[1, 1] > 0):
            raise fail("focal lengths must be positive", "check K")
        if abs(K[1, 0]) + abs(K[2, 0]) + abs(K[2, 1]) > 1e-9 or abs(K[2, 2] - 1) > 1e-9:
            raise fail("K must be upper triangular with K[2, 2] = 1", "check K")
        dev = np.abs(R @ R.T - np.eye(3)).max()
        det = np.linalg.det(R)
        if dev > _ROTATION_TOL or abs(det - 1) > _ROTATION_TOL:
            raise fail(
                f"R is not a rotation (|R R^T - I| = {dev:.2g}, det = {det:.4f})",
                "give an orthonormal world-to-camera rotation with det +1",
            )
        if dev > 1e-12:
            u, _, vt = np.linalg.svd(R)
            R = u @ vt
        try:
            width, height = int(self.width), int(self.height)
        except (TypeError, ValueError, OverflowError) as err:
            raise fail("image size is not an integer", "give width and height") from err
        if (
            not (0 < width <= MAX_IMAGE_SIDE and 0 < height <= MAX_IMAGE_SIDE)
            or width != self.width
            or height != self.height
        ):
            raise fail(
                f"bad image size {self.width}x{self.height}",
                f"give integers between 1 and {MAX_IMAGE_SIDE}",
            )
        object.__setattr__(self, "name", name)
        object.__setattr__(self, "K", _readonly(K))
        object.__setattr__(self, "dist", _readonly(dist))
        object.__setattr__(self, "R", _readonly(R))
        object.__setattr__(self, "t", _readonly(t))
        object.__setattr__(self, "width", width)
        object.__setattr__(self, "height", height)

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates, metres: ``-R^T t``."""
        return -self.R.T @ self.t

    @property
    def P(self) -> np.ndarray:
        """(3, 4) projection matrix ``K [R | t]`` (ideal, undistorted pixels)."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    @property
    def viewing_direction(self) -> np.ndarray:
        """(3,) unit optical axis (camera +z) in world coordinates."""
        return self.R[2].copy()

    @cached_property
    def K_inv(self) -> np.ndarray:
        """(3, 3) inverse of K."""
        return _readonly(np.linalg.inv(self.K))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Camera):
            return NotImplemented
        return (
            self.name == other.name
            and self.model == other.model
            and (self.width, self.height) == (other.width, other.height)
            and all(
                np.array_equal(getattr(self, k), getattr(other, k)) for k in ("K", "dist", "R", "t")
            )
        )

    __hash__ = None  # type: ignore[assignment]


def world_to_camera(cam: Camera, X: np.ndarray) -> np.ndarray:
    """World points (..., 3) metres -> camera coordinates (..., 3) metres."""
    X = np.asarray(X, dtype=np.float64)
    return X @ cam.R.T + cam.t


def project(cam: Camera, X: np.ndarray) -> np.ndarray:
    """Project world points (..., 3), metres, to distorted pixels (..., 2).

    Points on or behind the camera plane (z <= 0) give NaN.
    """
    Xc = world_to_camera(cam, X)
    z = Xc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = Xc[..., :2] / np.where(z > 0, z, np.nan)[..., None]
    return _apply_K(cam.K, _distort(cam, xy))


def undistort_pixels(cam: Camera, px: np.ndarray) -> np.ndarray:
    """Distorted pixels (..., 2) -> ideal pixels (..., 2) of the same K without distortion."""
    px = np.asarray(px, dtype=np.float64)
    if cam.model == "pinhole" and (cam.dist.size == 0 or not cam.dist.any()):
        return px.copy()
    return _apply_K(cam.K, _undistort(cam, _apply_K_inv(cam.K, px)))


def pixel_rays(cam: Camera, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rays through distorted pixels (..., 2).

    Returns origins (..., 3) (the camera centre, metres) and unit directions (..., 3)
    in world coordinates.
    """
    px = np.asarray(px, dtype=np.float64)
    xy = _undistort(cam, _apply_K_inv(cam.K, px))
    d_cam = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
    d = d_cam @ cam.R  # R^T applied to row vectors
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    origins = np.broadcast_to(cam.center, d.shape).copy()
    return origins, d
