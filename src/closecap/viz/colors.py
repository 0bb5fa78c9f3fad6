"""The one person palette: overlays, 2D skeletons, renders, the glTF scene and the report's plots.

Every picture that colours people takes its colour from here, so person ``i`` has the same
colour in the 2D keypoint overlays, the mesh overlays, the renders, the 3D viewer and the plots.
"""

from __future__ import annotations

# RGB in [0, 1], indexed by the person's position in id order (or by id where no order exists).
PERSON_COLORS = (
    (0.89, 0.34, 0.18),
    (0.16, 0.66, 0.67),
    (0.95, 0.65, 0.07),
    (0.47, 0.41, 0.68),
    (0.46, 0.69, 0.25),
    (0.84, 0.15, 0.24),
    (0.11, 0.60, 0.55),
    (0.77, 0.85, 0.43),
)

# BGR 0-255 grey for detections that belong to nobody.
UNASSIGNED_BGR = (150, 150, 150)


def person_color(index: int) -> tuple[float, float, float]:
    """RGB in [0, 1] of person ``index`` (cycles after the palette's 8 colours)."""
    return PERSON_COLORS[index % len(PERSON_COLORS)]


def person_hex(index: int) -> str:
    """The same colour as ``#rrggbb`` for SVG/HTML."""
    return "#" + "".join(f"{round(255 * c):02x}" for c in person_color(index))


def person_bgr(index: int) -> tuple[int, int, int]:
    """The same colour as OpenCV's BGR 0-255 triple, for drawing on images."""
    r, g, b = person_color(index)
    return round(255 * b), round(255 * g), round(255 * r)
