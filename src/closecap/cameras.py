"""Cameras: the :class:`Camera` type, projection, undistortion, rays, epipolar
geometry and triangulation.

Coordinate spaces (OpenCV convention, used everywhere in closecap):

- **world**: metres, the calibration's frame.
- **camera**: ``x_cam = R @ X_world + t``; +z looks forward, +x right, +y down.
- **normalized**: ``(x_cam / z, y_cam / z)`` before lens distortion.
- **pixels**: distorted image pixels, ``(u, v)`` with the origin at the centre of
  the top-left pixel: ``u = fx * x_d + s * y_d + cx``, ``v = fy * y_d + cy``
  where ``(x_d, y_d)`` are the distorted normalized coordinates.

Distortion models (coefficient order as in OpenCV):

- ``"pinhole"``: ``k1 k2 p1 p2 [k3 [k4 k5 k6]]`` (0, 4, 5 or 8 coefficients), the
  rational radial model ``(1 + k1 r2 + k2 r4 + k3 r6) / (1 + k4 r2 + k5 r4 + k6 r6)``
  plus tangential terms, as ``cv2.projectPoints``.
- ``"fisheye"``: ``k1 k2 k3 k4``, the equidistant model of ``cv2.fisheye``:
  ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``.

Array functions take any leading batch shape ``(..., 2)`` / ``(..., 3)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from itertools import combinations

import numpy as np

from closecap.errors import CalibrationError

__all__ = [
    "Camera",
    "project",
    "project_rig",
    "world_to_camera",
    "undistort_pixels",
    "pixel_rays",
    "fundamental_matrix",
    "epipolar_distance",
    "triangulate",
    "triangulate_robust",
    "reprojection_errors",
]

_PINHOLE_DIST_SIZES = (0, 4, 5, 8)
# A rotation is accepted when |R R^T - I| and |det R - 1| stay below this; calibration
# files often print rotations with 6-8 significant digits, so exact orthonormality is
# too strict. Accepted rotations are snapped to the nearest rotation (SVD).
_ROTATION_TOL = 1e-4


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
    width, height: image size in pixels.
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

        def fail(msg: str, fix: str) -> CalibrationError:
            return CalibrationError(f"camera '{name}': {msg}", fix=fix)

        try:
            K = np.array(self.K, dtype=np.float64)
            dist = np.array(self.dist, dtype=np.float64).reshape(-1)
            R = np.array(self.R, dtype=np.float64)
            t = np.array(self.t, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as err:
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
        except (TypeError, ValueError) as err:
            raise fail("image size is not an integer", "give width and height") from err
        if width <= 0 or height <= 0 or width != self.width or height != self.height:
            raise fail(f"bad image size {self.width}x{self.height}", "give positive integers")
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


# --------------------------------------------------------------------------- distortion


def _pinhole_coeffs(dist: np.ndarray) -> np.ndarray:
    """(8,) k1 k2 p1 p2 k3 k4 k5 k6 with missing ones zero."""
    out = np.zeros(8)
    out[: dist.size] = dist
    return out


def _distort_pinhole(xy: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Normalized ideal (..., 2) -> distorted normalized; c (8,) or broadcastable (..., 8).

    NumPy scalars for constants (see the speed note of :func:`_undistort_pinhole`); the
    rational denominator is skipped when k4 = k5 = k6 = 0.
    """
    x, y = xy[..., 0], xy[..., 1]
    k1, k2, p1, p2, k3, k4, k5, k6 = (c[..., i] for i in range(8))
    one, two = np.float64(1.0), np.float64(2.0)
    x2, y2, xy2 = x * x, y * y, two * x * y
    r2 = x2 + y2
    radial = one + r2 * (k1 + r2 * (k2 + r2 * k3))
    if np.any(k4) or np.any(k5) or np.any(k6):
        radial = radial / (one + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + p1 * xy2 + p2 * (r2 + two * x2)
    yd = y * radial + p1 * (r2 + two * y2) + p2 * xy2
    return np.stack([xd, yd], axis=-1)


def _undistort_pinhole(xyd: np.ndarray, c: np.ndarray, iters: int = 20) -> np.ndarray:
    """Invert :func:`_distort_pinhole` by Newton's method (analytic 2x2 Jacobian).

    xyd: (..., 2) distorted normalized; c: (8,) or broadcastable (..., 8) coefficients.
    Returns the ideal normalized coordinates (..., 2).

    Newton converges quadratically from the distorted point for any realistic lens
    (error ~1e-6 after one step and ~1e-13 after two for |k1| ~ 0.1). After a step of
    size ``d`` the remaining error is about ``c d^2`` with ``c`` of the order of the
    distortion coefficients, so we stop after the first step below 1e-5 (remaining error
    ~1e-10 in normalized units, ~1e-7 px).

    Speed note: triangulation calls this on a few hundred points, where NumPy's cost is
    per operation, not per element. So every operand is a contiguous array of the same
    shape (broadcasting a (V, 1) coefficient against (V, N) costs ~4x more) and constants
    are NumPy scalars (Python floats take a slower promotion path).
    """
    shape = xyd.shape[:-1]
    n = int(np.prod(shape))
    cf = np.ascontiguousarray(np.broadcast_to(c, shape + (8,)).reshape(n, 8).T)
    k1, k2, p1, p2, k3, k4, k5, k6 = cf
    rational = bool(np.any(np.asarray(c)[..., 5:8]))
    one, two, three = np.float64(1.0), np.float64(2.0), np.float64(3.0)
    k2x2, k3x3, p1x2, p2x2 = two * k2, three * k3, two * p1, two * p2
    p1x6, p2x6 = three * p1x2, three * p2x2
    if rational:
        k5x2, k6x3 = two * k5, three * k6
    xd = np.ascontiguousarray(xyd[..., 0]).reshape(n)
    yd = np.ascontiguousarray(xyd[..., 1]).reshape(n)
    x, y = xd.copy(), yd.copy()
    for it in range(iters):
        x2, y2, xy = x * x, y * y, x * y
        r2 = x2 + y2
        a = one + r2 * (k1 + r2 * (k2 + r2 * k3))
        da = k1 + r2 * (k2x2 + r2 * k3x3)  # d a / d r2
        if rational:
            den = one + r2 * (k4 + r2 * (k5 + r2 * k6))
            a = a / den
            da = (da - a * (k4 + r2 * (k5x2 + r2 * k6x3))) / den
        tx2, ty2, txy = x2 + x2, y2 + y2, xy + xy
        fx = x * a + p1x2 * xy + p2 * (r2 + tx2) - xd
        fy = y * a + p1 * (r2 + ty2) + p2x2 * xy - yd
        j11 = a + tx2 * da + p1x2 * y + p2x6 * x
        j12 = txy * da + p1x2 * x + p2x2 * y
        j22 = a + ty2 * da + p1x6 * y + p2x2 * x
        det = j11 * j22 - j12 * j12
        dx = (j22 * fx - j12 * fy) / det
        dy = (j11 * fy - j12 * fx) / det
        x -= dx
        y -= dy
        if it >= 1 and np.nanmax(np.abs(dx) + np.abs(dy), initial=0.0) < 1e-5:
            break
    return np.stack([x, y], axis=-1).reshape(shape + (2,))


def _distort_fisheye(xy: np.ndarray, k: np.ndarray) -> np.ndarray:
    r = np.hypot(xy[..., 0], xy[..., 1])
    theta = np.arctan(r)
    t2 = theta * theta
    theta_d = theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
    # scale -> 1 as r -> 0 (theta_d / r); avoid 0/0 at the optical axis
    safe = np.where(r > 1e-12, r, 1.0)
    scale = np.where(r > 1e-12, theta_d / safe, 1.0)
    return xy * scale[..., None]


def _undistort_fisheye(xyd: np.ndarray, k: np.ndarray, iters: int = 20) -> np.ndarray:
    theta_d = np.hypot(xyd[..., 0], xyd[..., 1])
    theta = theta_d.copy()
    for _ in range(iters):
        t2 = theta * theta
        f = theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))) - theta_d
        df = 1 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))
        step = f / df
        theta = theta - step
        if np.nanmax(np.abs(step), initial=0.0) < 1e-14:
            break
    safe = np.where(theta_d > 1e-12, theta_d, 1.0)
    scale = np.where(theta_d > 1e-12, np.tan(theta) / safe, 1.0)
    return xyd * scale[..., None]


def _distort(cam: Camera, xy: np.ndarray) -> np.ndarray:
    if cam.model == "fisheye":
        return _distort_fisheye(xy, cam.dist)
    if cam.dist.size == 0 or not cam.dist.any():
        return xy
    return _distort_pinhole(xy, _pinhole_coeffs(cam.dist))


def _undistort(cam: Camera, xyd: np.ndarray) -> np.ndarray:
    if cam.model == "fisheye":
        return _undistort_fisheye(xyd, cam.dist)
    if cam.dist.size == 0 or not cam.dist.any():
        return xyd
    return _undistort_pinhole(xyd, _pinhole_coeffs(cam.dist))


def _apply_K(K: np.ndarray, xy: np.ndarray) -> np.ndarray:
    u = K[0, 0] * xy[..., 0] + K[0, 1] * xy[..., 1] + K[0, 2]
    v = K[1, 1] * xy[..., 1] + K[1, 2]
    return np.stack([u, v], axis=-1)


def _apply_K_inv(K: np.ndarray, px: np.ndarray) -> np.ndarray:
    y = (px[..., 1] - K[1, 2]) / K[1, 1]
    x = (px[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x, y], axis=-1)


# --------------------------------------------------------------------------- projection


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


# --------------------------------------------------------------------------- epipolar


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def fundamental_matrix(cam_a: Camera, cam_b: Camera) -> np.ndarray:
    """(3, 3) fundamental matrix for ideal (undistorted) pixels: ``x_b^T F x_a = 0``.

    Normalised to unit Frobenius norm.
    """
    R_ab = cam_b.R @ cam_a.R.T
    t_ab = cam_b.t - R_ab @ cam_a.t
    E = _skew(t_ab) @ R_ab
    F = cam_b.K_inv.T @ E @ cam_a.K_inv
    return F / np.linalg.norm(F)


def epipolar_distance(F: np.ndarray, xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """Symmetric point-to-epipolar-line distance in pixels, (...,).

    xa (..., 2) in view a, xb (..., 2) in view b, both ideal (undistorted) pixels. The
    result is the mean of the distance of xb to the line ``F xa`` and of xa to the
    line ``F^T xb``.
    """
    xa = np.asarray(xa, dtype=np.float64)
    xb = np.asarray(xb, dtype=np.float64)
    ha = np.concatenate([xa, np.ones(xa.shape[:-1] + (1,))], axis=-1)
    hb = np.concatenate([xb, np.ones(xb.shape[:-1] + (1,))], axis=-1)
    la = ha @ F.T  # lines in b
    lb = hb @ F  # lines in a
    num = np.abs(np.sum(hb * la, axis=-1))
    with np.errstate(divide="ignore", invalid="ignore"):
        db = num / np.hypot(la[..., 0], la[..., 1])
        da = num / np.hypot(lb[..., 0], lb[..., 1])
    return 0.5 * (da + db)


# --------------------------------------------------------------------------- triangulation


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


def _check_points(cams: Sequence[Camera], points2d: np.ndarray) -> np.ndarray:
    points2d = np.asarray(points2d, dtype=np.float64)
    if points2d.ndim != 3 or points2d.shape[2] != 3 or points2d.shape[0] != len(cams):
        raise ValueError(
            f"points2d must have shape (V={len(cams)}, N, 3), got {points2d.shape}"
        )
    return points2d


def _split(points2d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(V, N, 3) -> pixels (V, N, 2) with NaN replaced, confidences (V, N) >= 0."""
    finite = np.isfinite(points2d).all(-1)
    conf = np.where(finite, np.clip(points2d[..., 2], 0.0, None), 0.0)
    return np.where(finite[..., None], points2d[..., :2], 0.0), conf


def _solve_sym3(M: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Solve symmetric 3x3 systems M (..., 3, 3) x = g (..., 3) by the adjugate.

    Closed form instead of ``np.linalg.solve``: for thousands of tiny systems the
    elementwise formula is several times faster. Singular systems give inf/NaN.
    """
    m00, m01, m02 = M[..., 0, 0], M[..., 0, 1], M[..., 0, 2]
    m11, m12, m22 = M[..., 1, 1], M[..., 1, 2], M[..., 2, 2]
    c00 = m11 * m22 - m12 * m12
    c01 = m02 * m12 - m01 * m22
    c02 = m01 * m12 - m02 * m11
    c11 = m00 * m22 - m02 * m02
    c12 = m01 * m02 - m00 * m12
    c22 = m00 * m11 - m01 * m01
    det = m00 * c00 + m01 * c01 + m02 * c02
    g0, g1, g2 = g[..., 0], g[..., 1], g[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        return np.stack(
            [
                (c00 * g0 + c01 * g1 + c02 * g2) * inv,
                (c01 * g0 + c11 * g1 + c12 * g2) * inv,
                (c02 * g0 + c12 * g1 + c22 * g2) * inv,
            ],
            axis=-1,
        )


def _dlt(Rt: np.ndarray, xy: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted linear (DLT) triangulation in normalized coordinates.

    Rt (..., V, 3, 4), xy (..., V, N, 2), w (..., V, N) -> X (..., N, 3).
    Each view gives two rows ``w (x r3 - r1) . [X, 1] = 0``, ``w (y r3 - r2) . [X, 1] = 0``
    (``r_i`` the rows of ``[R | t]``); with the homogeneous coordinate fixed to 1 this is
    a 3x3 least-squares problem per point (Hartley & Sturm's "linear-LS"), whose normal
    equations are read off the 4x4 matrix ``A^T A`` and solved in closed form.
    Normalized coordinates keep the rows well scaled.
    """
    r = Rt[..., None, :, :]  # (..., V, 1, 3, 4)
    wx = w[..., None]
    ax = (xy[..., 0:1] * r[..., 2, :] - r[..., 0, :]) * wx  # (..., V, N, 4)
    ay = (xy[..., 1:2] * r[..., 2, :] - r[..., 1, :]) * wx
    A = np.swapaxes(np.concatenate([ax, ay], axis=-3), -3, -2)  # (..., N, 2V, 4)
    M = np.swapaxes(A, -1, -2) @ A  # (..., N, 4, 4)
    return _solve_sym3(M[..., :3, :3], -M[..., :3, 3])


def _normalized_errors(Rt: np.ndarray, X: np.ndarray, xy: np.ndarray) -> tuple:
    """Reprojection residual norm in normalized units (V, N) and depth (V, N).

    Rt (V, 3, 4), X (..., N, 3), xy (V, N, 2); a leading batch of X broadcasts to
    (..., V, N).
    """
    Xh = np.concatenate([X, np.ones(X.shape[:-1] + (1,))], axis=-1)[..., None, :, :]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # X is NaN / inf for points without two views; their errors are NaN and unused
        Xc = Xh @ np.swapaxes(Rt, -1, -2)  # (..., V, N, 3)
        z = Xc[..., 2]
        ex = Xc[..., 0] / z - xy[..., 0]
        ey = Xc[..., 1] / z - xy[..., 1]
    return np.sqrt(ex * ex + ey * ey), z


def _quality(conf: np.ndarray, err_px: np.ndarray, z: np.ndarray, sigma_px: float) -> np.ndarray:
    """(N,) quality in [0, 1]: mean confidence of the used views x exp(-(rms/sigma)^2 / 2).

    Zero where fewer than two views have confidence or the point lies behind a used camera.
    """
    used = conf > 0
    n = used.sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_conf = conf.sum(0) / np.maximum(n, 1)
        rms = np.sqrt(np.where(used, err_px * err_px, 0.0).sum(0) / np.maximum(n, 1))
    q = np.clip(mean_conf, 0.0, 1.0) * np.exp(-0.5 * (rms / sigma_px) ** 2)
    bad = (n < 2) | np.any(used & ~(z > 0), axis=0) | ~np.isfinite(q)
    return np.where(bad, 0.0, q)


def triangulate(
    cams: Sequence[Camera], points2d: np.ndarray, sigma_px: float = 10.0
) -> np.ndarray:
    """Confidence-weighted linear (DLT) triangulation of N points seen in V views.

    cams: V cameras. points2d: (V, N, 3) x, y in distorted pixels and a confidence;
    views with confidence <= 0 (or non-finite values) are ignored, others are weighted
    by it. Returns (N, 4): x, y, z in world metres and a quality in [0, 1] = mean
    confidence of the used views times ``exp(-rms^2 / (2 sigma_px^2))`` of their
    reprojection error (pixels, measured on the undistorted image); quality 0 where the
    point lies behind a used camera, and quality 0 with xyz NaN where fewer than two
    views have confidence.
    """
    points2d = _check_points(cams, points2d)
    xy, conf = _split(points2d)
    rig = _rig(cams)
    nxy = _normalized(cams, rig, xy)
    X = _dlt(rig.Rt, nxy, conf)
    err, z = _normalized_errors(rig.Rt, X, nxy)
    q = _quality(conf, err * rig.focal, z, sigma_px)
    X[(conf > 0).sum(0) < 2] = np.nan
    return np.concatenate([X, q[:, None]], axis=1)


def reprojection_errors(cams: Sequence[Camera], X: np.ndarray, points2d: np.ndarray) -> np.ndarray:
    """Distance in pixels (V, N) between ``project(cams[v], X[:, :3])`` and points2d[v, :, :2].

    NaN where the point is behind the camera or not finite.
    """
    proj = project_rig(cams, np.asarray(X)[:, :3])
    return np.linalg.norm(proj - np.asarray(points2d)[..., :2], axis=-1)


def _pair_consensus(rig: _Rig, nxy: np.ndarray, valid: np.ndarray, thr: np.ndarray) -> np.ndarray:
    """Inlier views (V, n) of the best two-view hypothesis per point, all pairs batched.

    nxy (V, n, 2) normalized, valid (V, n), thr (V, 1) normalized threshold. The winner
    has the most views within the threshold; ties go to the lowest truncated error.
    """
    V, n = valid.shape
    pairs = np.array(list(combinations(range(V), 2)))  # (C, 2)
    pair_ok = valid[pairs].all(axis=1)  # (C, n)
    Xh = _dlt(rig.Rt[pairs], nxy[pairs], np.ones((len(pairs), 2, n)))  # (C, n, 3)
    e, z = _normalized_errors(rig.Rt, Xh, nxy)  # (C, V, n)
    inl = valid & (z > 0) & (e < thr)
    count = np.where(pair_ok, inl.sum(1), -1)  # (C, n)
    cost = np.where(inl, e / thr, 1.0).sum(1)  # truncated error, < V
    best = np.argmax(count * (V + 1.0) - cost, axis=0)
    cols = np.arange(n)
    return inl[best, :, cols].T & (count[best, cols] >= 2)


def triangulate_robust(
    cams: Sequence[Camera],
    points2d: np.ndarray,
    threshold_px: float = 20.0,
    sigma_px: float = 10.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Triangulation that rejects outlier views (exhaustive RANSAC over view pairs).

    Points whose all-view DLT already lies within ``threshold_px`` of every view keep all
    their views. For the others, every pair of views with confidence is triangulated (all
    pairs and points in one batch); the pair whose solution has the most views within
    the threshold wins (ties: the lowest summed, truncated error), the point is
    re-triangulated from those inliers, and the inlier set is refreshed twice against the
    refined point.

    cams: V cameras. points2d: (V, N, 3) distorted pixels + confidence.
    Returns (N, 4) as :func:`triangulate` (quality from the inlier views) and the
    inlier mask (V, N) bool; a point with fewer than two inlier views gets xyz NaN,
    quality 0 and no inliers.
    """
    points2d = _check_points(cams, points2d)
    V, N = points2d.shape[:2]
    xy, conf = _split(points2d)
    valid = conf > 0
    if V < 2 or N == 0:
        return np.concatenate([np.full((N, 3), np.nan), np.zeros((N, 1))], axis=1), valid & False
    rig = _rig(cams)
    nxy = _normalized(cams, rig, xy)
    thr = threshold_px / rig.focal  # (V, 1) threshold in normalized units

    X, err, zz = _dlt_with_errors(rig, nxy, conf)
    agree = valid & (zz > 0) & (err < thr)
    enough = valid.sum(0) >= 2
    clean = np.all(agree == valid, axis=0) & enough
    inliers = valid & clean
    todo = np.flatnonzero(~clean & enough)
    if todo.size:
        nx_t, conf_t, valid_t = nxy[:, todo], conf[:, todo], valid[:, todo]
        inl_t = _pair_consensus(rig, nx_t, valid_t, thr)
        for _ in range(2):
            _, err_t, z_t = _dlt_with_errors(rig, nx_t, np.where(inl_t, conf_t, 0.0))
            refreshed = valid_t & (z_t > 0) & (err_t < thr)
            keep = (inl_t.sum(0) >= 2) & (refreshed.sum(0) >= 2)
            inl_t = np.where(keep, refreshed, inl_t)
        X_t, err_t, z_t = _dlt_with_errors(rig, nx_t, np.where(inl_t, conf_t, 0.0))
        inliers[:, todo], X[todo], err[:, todo], zz[:, todo] = inl_t, X_t, err_t, z_t
    w = np.where(inliers, conf, 0.0)
    q = _quality(w, err * rig.focal, zz, sigma_px)
    ok = inliers.sum(0) >= 2
    X[~ok] = np.nan
    return np.concatenate([X, q[:, None]], axis=1), inliers & ok


def _dlt_with_errors(rig: _Rig, nxy: np.ndarray, w: np.ndarray) -> tuple:
    """X (n, 3), normalized errors (V, n) and depths (V, n) of the weighted DLT."""
    X = _dlt(rig.Rt, nxy, w)
    err, z = _normalized_errors(rig.Rt, X, nxy)
    return X, err, z
