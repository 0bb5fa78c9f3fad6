"""Person colours shared by overlays, renders, the glTF scene and the report's plots."""

from __future__ import annotations

# RGB in [0, 1], indexed by the person's position in id order.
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


def person_color(index: int) -> tuple[float, float, float]:
    return PERSON_COLORS[index % len(PERSON_COLORS)]


def person_hex(index: int) -> str:
    """The same colour as ``#rrggbb`` for SVG/HTML."""
    return "#" + "".join(f"{round(255 * c):02x}" for c in person_color(index))
