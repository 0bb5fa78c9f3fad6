"""Windows of the full pass around groups of people: pure NumPy/OpenCV geometry.

Between two full passes a view's people are detected in *windows*: rectangles of the
letterboxed image the full pass would see (the image scaled by the full pass's
``scale``, the same pixels per metre), each around a group of people. All coordinates
here are *letterbox pixels*: a pixel ``(x, y)`` of the image is at ``(x * scale,
y * scale)`` of the scaled image (the letterbox's padding left out).

- Each person's predicted box is grown by ``margin`` of its height on every side and
  by its motion since the last frame (:func:`grow_box`).
- Grown boxes are grouped (:func:`group_boxes`): two groups become one when the window
  around both costs no more pixels than their two windows, so people in contact (or
  near each other) share one window and are detected together, as in the full pass.
- A window's size (w, h) is its group's size rounded up to multiples of ``step``
  pixels and at most the full pass's input (:func:`window_size`): few distinct sizes,
  so few graphs. It is centred on its group and shifted to stay inside the scaled
  image where it fits (:func:`place_window`); outside the image it is grey padding, as
  in the letterbox.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from closecap.detect.crops import Crop, crop_image


@dataclass(frozen=True)
class Window:
    """One window: ``scale`` input pixels per image pixel, top-left ``x0, y0`` and
    ``size`` (w, h) in pixels of the image scaled by it (the model input's pixels);
    ``members``: the indices of the boxes it was made for."""

    x0: int
    y0: int
    size: tuple[int, int]
    scale: float
    members: tuple[int, ...]

    @property
    def box(self) -> np.ndarray:
        """(4,) x0, y0, x1, y1 of the window, scaled-image pixels."""
        w, h = self.size
        return np.array([self.x0, self.y0, self.x0 + w, self.y0 + h], dtype=float)

    def crop(self, src_size: tuple[int, int]) -> Crop:
        """The window as a :class:`~closecap.detect.crops.Crop` of the image of
        ``src_size`` (w, h)."""
        s = self.scale
        return Crop(self.x0 / s, self.y0 / s, float(s), self.size, tuple(src_size))  # type: ignore[arg-type]


def grow_box(box: np.ndarray, margin: float, move: np.ndarray | None = None) -> np.ndarray:
    """``box`` (x0, y0, x1, y1) grown by ``margin`` times its height on every side and by
    the size of ``move`` (its (4,) change since the last frame) per coordinate."""
    b = np.asarray(box, dtype=float).reshape(4)
    pad = margin * max(b[3] - b[1], 1.0)
    extra = np.zeros(4) if move is None else np.abs(np.asarray(move, float).reshape(4))
    return b + np.array([-1, -1, 1, 1]) * (pad + extra)


def window_size(
    box: np.ndarray, step: int, limit: tuple[int, int], min_size: int = 64
) -> tuple[int, int]:
    """(w, h) of the window around ``box`` (letterbox pixels): each side rounded up to a
    multiple of ``step``, at least ``min_size`` and at most ``limit`` (w, h)."""
    b = np.asarray(box, dtype=float)
    out = []
    for extent, lim in ((b[2] - b[0], limit[0]), (b[3] - b[1], limit[1])):
        n = max(int(math.ceil(max(extent, 1.0) / step)) * step, min_size)
        out.append(min(n, int(lim)))
    return (out[0], out[1])


def _cost(box: np.ndarray, step: int, limit: tuple[int, int]) -> int:
    w, h = window_size(box, step, limit)
    return w * h


def group_boxes(
    boxes: Sequence[np.ndarray], step: int, limit: tuple[int, int]
) -> list[tuple[np.ndarray, tuple[int, ...]]]:
    """Groups of ``boxes`` (letterbox pixels): ``(union box, member indices)`` per group.

    Starting from one group per box, the pair whose joint window saves the most pixels
    (joint window area <= the sum of their two) is merged, until no pair saves any;
    overlapping boxes always end in one group."""
    groups = [(np.asarray(b, float).copy(), (i,)) for i, b in enumerate(boxes)]
    while len(groups) > 1:
        best, pair = None, None
        for i in range(len(groups)):
            for j in range(i + 1, len(groups)):
                a, b = groups[i][0], groups[j][0]
                u = np.r_[np.minimum(a[:2], b[:2]), np.maximum(a[2:], b[2:])]
                overlap = min(a[2], b[2]) > max(a[0], b[0]) and min(a[3], b[3]) > max(a[1], b[1])
                saving = _cost(a, step, limit) + _cost(b, step, limit) - _cost(u, step, limit)
                if (saving >= 0 or overlap) and (best is None or saving > best):
                    best, pair = saving, (i, j, u)
        if pair is None:
            break
        i, j, u = pair
        merged = (u, tuple(sorted(groups[i][1] + groups[j][1])))
        groups = [g for k, g in enumerate(groups) if k not in (i, j)] + [merged]
    return sorted(groups, key=lambda g: g[1])


def place_window(
    box: np.ndarray, size: tuple[int, int], scaled: tuple[int, int]
) -> tuple[int, int]:
    """Top-left (x0, y0) of a window of ``size`` (w, h) centred on ``box``, shifted to
    lie inside the scaled image of ``scaled`` (w, h) where it fits, else centred on the
    image like the letterbox's padding (integer letterbox pixels)."""
    b = np.asarray(box, dtype=float)
    out = []
    for lo, hi, n, full in ((b[0], b[2], size[0], scaled[0]), (b[1], b[3], size[1], scaled[1])):
        if n >= full:
            out.append(-int(round((n - full) / 2 - 0.1)))  # the letterbox's padding
        else:
            out.append(int(min(max(round((lo + hi) / 2 - n / 2), 0), full - n)))
    return (out[0], out[1])


def plan_windows(
    boxes: Sequence[np.ndarray],
    image_size: tuple[int, int],
    scale: float,
    limit: tuple[int, int],
    step: int = 64,
    heights: Sequence[float] | None = None,
    max_height: float = 0.0,
) -> list[Window]:
    """The windows for ``boxes`` (grown, image pixels) of an image of ``image_size``
    (w, h): grouped at the full pass's ``scale`` (input pixels per image pixel, windows
    at most ``limit`` (w, h), its input), each window at that scale, or smaller where
    its tallest person (``heights``, image pixels) would be taller than ``max_height``
    input pixels (0: no such cap) or the window larger than ``limit``."""
    out = []
    W, H = image_size
    scaled_boxes = [np.asarray(b, float) * scale for b in boxes]
    for union, members in group_boxes(scaled_boxes, step, limit):
        u = np.r_[np.maximum(union[:2] / scale, 0), np.minimum(union[2:] / scale, (W, H))]
        s = float(scale)
        if max_height > 0 and heights is not None:
            s = min(s, max_height / max(max(float(heights[i]) for i in members), 1.0))
        s = min(s, limit[0] / max(u[2] - u[0], 1.0), limit[1] / max(u[3] - u[1], 1.0))
        size = window_size(u * s, step, limit)
        x0, y0 = place_window(u * s, size, (round(W * s), round(H * s)))
        out.append(Window(x0, y0, size, s, members))
    return out


def cut_window(image: np.ndarray, window: Window, out: np.ndarray | None = None) -> np.ndarray:
    """The (h, w, 3) uint8 model input of ``window`` from ``image`` (H, W, 3) uint8,
    resampled at the window's scale; outside the image ``PAD_VALUE``. ``out``: an
    (h, w, 3) buffer to fill."""
    src = (image.shape[1], image.shape[0])
    return crop_image(image, window.crop(src), out)


def at_inner_edge(
    box: np.ndarray, window: Window, image_size: tuple[int, int], tol: float = 2.0
) -> bool:
    """True when ``box`` (image pixels) reaches within ``tol`` input pixels of an edge
    of ``window`` that lies inside the image of ``image_size`` (w, h): the person may go
    on outside the window (an edge at the image's border cuts nothing)."""
    s = window.scale
    b = np.asarray(box, dtype=float) * s
    wx0, wy0, wx1, wy1 = window.box
    W, H = image_size[0] * s, image_size[1] * s
    return bool(
        (wx0 > tol and b[0] <= wx0 + tol)
        or (wy0 > tol and b[1] <= wy0 + tol)
        or (wx1 < W - tol and b[2] >= wx1 - tol)
        or (wy1 < H - tol and b[3] >= wy1 - tol)
    )
