"""Top-down picture of a rig (and optionally people's paths), drawn with OpenCV.

The ground plane is the plane perpendicular to ``up`` (world frame, metres);
its two axes are picked from the world axes closest to it, so that a Z-up
world shows X to the right and Y upwards.
"""

from __future__ import annotations

import cv2
import numpy as np

from closecap.cameras import Camera


def ground_axes(up: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal in-plane axes (right, forward) for a world ``up`` vector."""
    up = np.asarray(up, float) / np.linalg.norm(up)
    k = int(np.argmax(np.abs(up)))
    a = np.eye(3)[(k + 1) % 3]
    a = a - up * (a @ up)
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    return np.stack([a, b])


def estimate_up(cams: list[Camera]) -> np.ndarray:
    """World up guessed from the cameras: the axis most cameras' image-up points along.

    Falls back to +Z. Rigs of rotated (portrait) cameras should pass the people's up instead.
    """
    ups = np.stack([-np.asarray(c.R)[1] for c in cams]) if cams else np.zeros((0, 3))
    m = ups.mean(0) if len(ups) else np.array([0, 0, 1.0])
    if np.linalg.norm(m) < 0.3:
        return np.array([0, 0, 1.0])
    k = int(np.argmax(np.abs(m)))
    v = np.zeros(3)
    v[k] = np.sign(m[k])
    return v


def draw_top_view(cams: list[Camera], up: np.ndarray, paths: dict[int, np.ndarray] | None = None,
                  colors: dict[int, tuple[float, float, float]] | None = None,
                  size: int = 720) -> np.ndarray:
    """(size, size, 3) BGR image: cameras (dot, viewing arrow, name), a metric grid, axes,
    and each person's path (T, 3) with a marker at its start."""
    A = ground_axes(up)
    centres = np.stack([c.center for c in cams]) if cams else np.zeros((1, 3))
    pts = [centres @ A.T]
    for p in (paths or {}).values():
        ok = np.isfinite(p).all(1)
        if ok.any():
            pts.append(p[ok] @ A.T)
    allp = np.concatenate(pts)
    lo, hi = allp.min(0), allp.max(0)
    span = float(max(hi - lo)) * 1.25 + 1.0
    mid = (lo + hi) / 2
    scale = (size - 80) / span

    def px(xy):
        xy = np.atleast_2d(xy)
        return np.stack([size / 2 + (xy[:, 0] - mid[0]) * scale,
                         size / 2 - (xy[:, 1] - mid[1]) * scale], -1).round().astype(int)

    img = np.full((size, size, 3), 250, np.uint8)
    step = 0.5 if span < 8 else (1.0 if span < 20 else 5.0)
    g0 = np.floor((mid - span / 2) / step) * step
    for k in range(int(span / step) + 3):
        for axis in (0, 1):
            v = g0[axis] + k * step
            a = np.array([v, mid[1] - span]) if axis == 0 else np.array([mid[0] - span, v])
            b = np.array([v, mid[1] + span]) if axis == 0 else np.array([mid[0] + span, v])
            major = abs(v / (step * 2) - round(v / (step * 2))) < 1e-6
            cv2.line(img, *map(tuple, px(np.stack([a, b]))), (215, 215, 215) if major
                     else (235, 235, 235), 1, cv2.LINE_AA)
    o = px(np.zeros(2))[0]
    names = "XYZ"
    for i, color in ((0, (40, 40, 200)), (1, (40, 160, 40))):
        e = px(np.eye(2)[i] * step * 2)[0]
        cv2.arrowedLine(img, tuple(o), tuple(e), color, 2, cv2.LINE_AA, tipLength=0.15)
        axis_name = names[int(np.argmax(np.abs(A[i])))]
        sign = "-" if A[i][int(np.argmax(np.abs(A[i])))] < 0 else ""
        cv2.putText(img, sign + axis_name, tuple(e + [4, -4]), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    color, 1, cv2.LINE_AA)
    for pid, p in (paths or {}).items():
        ok = np.isfinite(p).all(1)
        if not ok.any():
            continue
        c = (colors or {}).get(pid, (0.2, 0.2, 0.2))
        bgr = tuple(int(255 * x) for x in c[::-1])
        q = px(p[ok] @ A.T)
        cv2.polylines(img, [q.reshape(-1, 1, 2)], False, bgr, 2, cv2.LINE_AA)
        cv2.circle(img, tuple(q[0]), 6, bgr, -1, cv2.LINE_AA)
        cv2.putText(img, f"person {pid}", tuple(q[0] + [8, -8]), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    bgr, 1, cv2.LINE_AA)
    for cam in cams:
        c2 = px(cam.center @ A.T)[0]
        d = A @ cam.viewing_direction
        n = np.linalg.norm(d)
        tip = px(cam.center @ A.T + (d / n if n > 1e-6 else d) * span * 0.08)[0]
        cv2.arrowedLine(img, tuple(c2), tuple(tip), (30, 120, 230), 2, cv2.LINE_AA, tipLength=0.3)
        cv2.circle(img, tuple(c2), 5, (20, 20, 20), -1, cv2.LINE_AA)
        cv2.putText(img, cam.name, tuple(c2 + [7, 14]), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (20, 20, 20), 1, cv2.LINE_AA)
    cv2.putText(img, f"grid {step:g} m", (10, size - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                (90, 90, 90), 1, cv2.LINE_AA)
    return img
