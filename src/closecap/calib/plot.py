"""Top-down drawing of a camera rig (OpenCV drawing, no plotting library).

The view looks down the world's "up" axis, estimated as the mean image-up direction
(-y of each camera) of the rig and snapped to the nearest world axis when within ~25
degrees (z up for Qualisys/Shelf, -y up for CMU Panoptic). Cameras are drawn at their
centres with an arrow along the viewing direction and the edges of their horizontal
field of view, on a metric grid with labelled axes.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from closecap.cameras import Camera
from closecap.errors import CalibrationError

_AXES = ("x", "y", "z")
_BG, _GRID, _INK = (255, 255, 255), (225, 225, 225), (40, 40, 40)
_CAM, _FOV = (200, 90, 20), (230, 180, 140)


def rig_up_axis(cams: Sequence[Camera]) -> tuple[np.ndarray, str]:
    """World up (3,) unit vector and its label (e.g. "+z", "-y" or "tilted")."""
    return snap_up(np.mean([-c.R[1] for c in cams], axis=0))


def snap_up(up: np.ndarray) -> tuple[np.ndarray, str]:
    """An up vector snapped to the nearest world axis when within ~25 degrees, and its label."""
    up = np.asarray(up, float)
    norm = np.linalg.norm(up)
    up = np.array([0.0, 0.0, 1.0]) if norm < 1e-6 else up / norm
    i = int(np.argmax(np.abs(up)))
    if abs(up[i]) > 0.9:
        axis = np.zeros(3)
        axis[i] = np.sign(up[i])
        return axis, f"{'+' if up[i] > 0 else '-'}{_AXES[i]}"
    return up, "tilted"


def _plane_axes(up: np.ndarray) -> tuple[np.ndarray, np.ndarray, str, str]:
    """Screen-right and screen-up world directions for a top-down view, with labels."""
    i = int(np.argmax(np.abs(up)))
    if np.count_nonzero(up) == 1:
        a_idx = [j for j in range(3) if j != i][0]
        a = np.eye(3)[a_idx]
        b = np.cross(up, a)
        b_idx = int(np.argmax(np.abs(b)))
        b_label = f"{'' if b[b_idx] > 0 else '-'}{_AXES[b_idx]}"
        return a, b, f"{_AXES[a_idx]} [m]", f"{b_label} [m]"
    a = np.cross([0.0, 0.0, 1.0] if abs(up[2]) < 0.9 else [1.0, 0, 0], up)
    a /= np.linalg.norm(a)
    return a, np.cross(up, a), "u [m]", "v [m]"


# Largest drawable extent, metres (readers refuse camera centres beyond 10 km).
MAX_EXTENT_M = 1e6


def _nice_step(span: float) -> float:
    """Grid step (1, 2, 2.5 or 5 times a power of ten, at least 0.1 m) giving at most 12
    lines over ``span`` metres, for any finite span."""
    decade = 10.0 ** np.floor(np.log10(max(span, 1e-9) / 12))
    for mult in (1.0, 2.0, 2.5, 5.0, 10.0):
        step = mult * decade
        if span / step <= 12:
            return max(step, 0.1)
    return max(10.0 * decade, 0.1)


def draw_rig(
    cams: Sequence[Camera],
    title: str = "",
    size: int = 900,
    up: np.ndarray | None = None,
    paths: dict[int, np.ndarray] | None = None,
    colors: dict[int, tuple[float, float, float]] | None = None,
) -> np.ndarray:
    """Top-down BGR image (size, size, 3) of the rig.

    up: world up (3,) to look down along (default: guessed from the cameras, which fails for
        rotated portrait cameras: pass the people's up then).
    paths: person id -> (T, 3) world positions (NaN where absent), drawn as coloured lines
        with a dot at the start; colors: person id -> RGB in [0, 1].
    """
    up, up_label = rig_up_axis(cams) if up is None else snap_up(up)
    ax_a, ax_b, label_a, label_b = _plane_axes(up)
    centres = np.array([c.center for c in cams])
    pts = np.column_stack([centres @ ax_a, centres @ ax_b])
    dirs = np.array([c.viewing_direction for c in cams])
    d2 = np.column_stack([dirs @ ax_a, dirs @ ax_b])
    tracks = {}
    for pid, path in (paths or {}).items():
        path = np.asarray(path, float)
        path = path[np.isfinite(path).all(1)]
        if len(path):
            tracks[pid] = np.column_stack([path @ ax_a, path @ ax_b])
    every = np.concatenate([pts, *tracks.values()])
    if not np.all(np.abs(every) <= MAX_EXTENT_M):
        raise CalibrationError(
            f"cannot draw a rig or paths more than {MAX_EXTENT_M:g} m from the origin",
            fix="check the calibration's translation unit (metres)",
        )
    lo = np.minimum(every.min(0), 0.0)
    hi = np.maximum(every.max(0), 0.0)
    span = float(max((hi - lo).max(), 1.0))
    arrow = 0.12 * span
    mid = 0.5 * (lo + hi)
    half = 0.5 * span * 1.25 + arrow
    margin_l, margin_b, margin_t, margin_r = 80, 70, 50, 30
    plot = size - max(margin_l + margin_r, margin_t + margin_b)
    scale = plot / (2 * half)

    def px(p):
        p = np.asarray(p, float)
        x = margin_l + (p[..., 0] - (mid[0] - half)) * scale
        y = margin_t + ((mid[1] + half) - p[..., 1]) * scale
        return np.clip(np.stack([x, y], -1), -4 * size, 5 * size)  # OpenCV needs int32

    img = np.full((size, size, 3), _BG, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    step = _nice_step(2 * half)
    x0, y0 = px([mid[0] - half, mid[1] - half])
    x1, y1 = px([mid[0] + half, mid[1] + half])
    for k in np.arange(np.ceil((mid[0] - half) / step), np.floor((mid[0] + half) / step) + 1):
        gx = int(round(px([k * step, 0])[0]))
        cv2.line(img, (gx, int(y1)), (gx, int(y0)), _GRID, 1)
        cv2.putText(img, f"{k * step:g}", (gx - 12, int(y0) + 20), font, 0.45, _INK, 1, cv2.LINE_AA)
    for k in np.arange(np.ceil((mid[1] - half) / step), np.floor((mid[1] + half) / step) + 1):
        gy = int(round(px([0, k * step])[1]))
        cv2.line(img, (int(x0), gy), (int(x1), gy), _GRID, 1)
        cv2.putText(img, f"{k * step:g}", (int(x0) - 48, gy + 5), font, 0.45, _INK, 1, cv2.LINE_AA)
    cv2.rectangle(img, (int(x0), int(y1)), (int(x1), int(y0)), _INK, 1)
    # world origin and axes
    o = px([0.0, 0.0])
    for direction, label in (((1.0, 0.0), label_a.split()[0]), ((0.0, 1.0), label_b.split()[0])):
        tip = px(np.array(direction) * 0.6 * step)
        cv2.arrowedLine(
            img,
            tuple(o.astype(int)),
            tuple(tip.astype(int)),
            (30, 30, 200),
            2,
            cv2.LINE_AA,
            tipLength=0.2,
        )
        cv2.putText(
            img, label, tuple((tip + [4, -4]).astype(int)), font, 0.5, (30, 30, 200), 1, cv2.LINE_AA
        )
    for cam, p, d in zip(cams, pts, d2, strict=True):
        n = np.linalg.norm(d)
        if n > 1e-6:
            d = d / n
            half_fov = np.arctan2(cam.width / 2, cam.K[0, 0])
            for sgn in (-1, 1):
                c, s = np.cos(sgn * half_fov), np.sin(sgn * half_fov)
                e = np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]])
                cv2.line(
                    img,
                    tuple(px(p).astype(int)),
                    tuple(px(p + 1.5 * arrow * e).astype(int)),
                    _FOV,
                    1,
                    cv2.LINE_AA,
                )
            cv2.arrowedLine(
                img,
                tuple(px(p).astype(int)),
                tuple(px(p + arrow * d).astype(int)),
                _CAM,
                2,
                cv2.LINE_AA,
                tipLength=0.25,
            )
        cv2.circle(img, tuple(px(p).astype(int)), 5, _CAM, -1, cv2.LINE_AA)
    taken: list[tuple[int, int, int, int]] = [  # the camera dots: no label over them
        (int(q[0]) - 6, int(q[1]) - 6, int(q[0]) + 6, int(q[1]) + 6) for q in map(px, pts)
    ]
    for cam, p, d in zip(cams, pts, d2, strict=True):
        away = -np.asarray(d, float)[:2] * np.array([1.0, -1.0])  # behind the camera, in pixels
        org = _label_spot(img, cam.name, px(p), 0.45, taken, away)
        cv2.putText(img, cam.name, org, font, 0.45, _INK, 1, cv2.LINE_AA)
    for pid, q in tracks.items():
        bgr = tuple(int(255 * c) for c in (colors or {}).get(pid, (0.2, 0.2, 0.2))[::-1])
        line = px(q).round().astype(np.int32)
        cv2.polylines(img, [line.reshape(-1, 1, 2)], False, bgr, 2, cv2.LINE_AA)
        cv2.circle(img, tuple(line[0]), 6, bgr, -1, cv2.LINE_AA)
        org = _label_spot(img, f"person {pid}", line[0].astype(float), 0.5, taken, None)
        cv2.putText(img, f"person {pid}", org, font, 0.5, bgr, 1, cv2.LINE_AA)
    cv2.putText(img, label_a, (size // 2 - 20, size - 18), font, 0.55, _INK, 1, cv2.LINE_AA)
    cv2.putText(img, label_b, (8, margin_t - 16), font, 0.55, _INK, 1, cv2.LINE_AA)
    head = f"{title}  {len(cams)} cameras, top view (up = {up_label}), grid {step:g} m"
    cv2.putText(img, head.strip(), (margin_l, 24), font, 0.5, _INK, 1, cv2.LINE_AA)
    return img


def _label_spot(
    img: np.ndarray,
    text: str,
    anchor: np.ndarray,
    scale: float,
    taken: list[tuple[int, int, int, int]],
    prefer: np.ndarray | None,
) -> tuple[int, int]:
    """Where to write ``text`` beside the point ``anchor`` (pixels) so that it overlaps no
    box in ``taken`` (labels and dots already drawn) and stays inside ``img``: the first
    free one of eight spots around the point, those towards ``prefer`` first, further out
    when all are taken. Returns cv2's text origin and adds the label's box to ``taken``."""
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    H, W = img.shape[:2]
    dirs = [np.array([np.cos(a), np.sin(a)]) for a in np.radians(np.arange(-45, 315, 45))]
    if prefer is not None and np.linalg.norm(prefer) > 1e-9:
        p = np.asarray(prefer, float) / np.linalg.norm(prefer)
        dirs.sort(key=lambda u: -float(u @ p))

    def box(c: np.ndarray) -> tuple[int, int, int, int]:
        return (int(c[0] - tw / 2), int(c[1] - th / 2), int(c[0] + tw / 2), int(c[1] + th / 2))

    def free(b) -> bool:
        inside = b[0] >= 0 and b[1] >= 0 and b[2] < W and b[3] < H
        return inside and all(
            b[0] > t[2] or b[2] < t[0] or b[1] > t[3] or b[3] < t[1] for t in taken
        )

    best = None
    for reach in (1.0, 1.8, 2.6):
        for u in dirs:
            c = np.asarray(anchor, float) + u * (np.array([tw / 2, th / 2]) + 8) * reach
            if free(box(c)):
                best = c
                break
        if best is not None:
            break
    if best is None:
        best = np.asarray(anchor, float) + (np.array([tw / 2, -th / 2]) + 8)
    b = box(best)
    taken.append(b)
    return (b[0], b[3] - max(base - 2, 0) // 2)
