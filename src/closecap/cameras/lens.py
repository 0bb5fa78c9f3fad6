"""Lens distortion models in normalized camera coordinates, and the intrinsic matrix.

- ``"pinhole"``: OpenCV's ``k1 k2 p1 p2 [k3 [k4 k5 k6]]`` (0, 4, 5 or 8 coefficients),
  the rational radial model ``(1 + k1 r2 + k2 r4 + k3 r6) / (1 + k4 r2 + k5 r4 + k6 r6)``
  plus tangential terms, as ``cv2.projectPoints``.
- ``"fisheye"``: ``k1 k2 k3 k4``, the equidistant model of ``cv2.fisheye``:
  ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``.

``distort`` maps ideal normalized ``(x, y)`` to distorted ones, ``undistort`` inverts it
(Newton's method). Pixels: ``u = fx x_d + s y_d + cx``, ``v = fy y_d + cy``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from closecap.cameras.camera import Camera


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
