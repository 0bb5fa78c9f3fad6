"""Small dependency-free SVG line plots for the HTML report."""

from __future__ import annotations

from html import escape

import numpy as np

from closecap.viz.colors import PERSON_COLORS, person_hex

PALETTE = tuple(person_hex(i) for i in range(len(PERSON_COLORS)))


def line_plot(
    series: dict[str, np.ndarray],
    title: str,
    ylabel: str,
    xlabel: str = "frame",
    width: int = 520,
    height: int = 200,
    colors: dict[str, str] | None = None,
) -> str:
    """An inline ``<svg>`` with one polyline per series; NaN values break the line.

    series: name -> (T,) values over frames.
    """
    ml, mr, mt, mb = 52, 12, 26, 34
    w, h = width - ml - mr, height - mt - mb
    vals = [np.asarray(v, float) for v in series.values()]
    finite = np.concatenate([v[np.isfinite(v)] for v in vals]) if vals else np.zeros(0)
    T = max((len(v) for v in vals), default=1)
    ymax = float(np.percentile(finite, 99) * 1.1) if finite.size else 1.0
    ymax = ymax if ymax > 0 else 1.0
    sx = w / max(T - 1, 1)

    def xy(i: int, y: float) -> str:
        return f"{ml + i * sx:.1f},{mt + h - min(y, ymax) / ymax * h:.1f}"

    out = [
        f'<svg class="plot" width="{width}" height="{height}" viewBox="0 0 {width} {height}" '
        'xmlns="http://www.w3.org/2000/svg">',
        f'<text x="{ml}" y="16" class="title">{escape(title)}</text>',
        f'<rect x="{ml}" y="{mt}" width="{w}" height="{h}" class="frame"/>',
    ]
    for k in range(5):
        y = ymax * k / 4
        py = mt + h - h * k / 4
        out.append(f'<line x1="{ml}" x2="{ml + w}" y1="{py:.1f}" y2="{py:.1f}" class="grid"/>')
        out.append(
            f'<text x="{ml - 6}" y="{py + 4:.1f}" class="tick" text-anchor="end">{y:.3g}</text>'
        )
    for k in range(6):
        i = round((T - 1) * k / 5)
        out.append(
            f'<text x="{ml + i * sx:.1f}" y="{mt + h + 16}" class="tick" '
            f'text-anchor="middle">{i}</text>'
        )
    out.append(
        f'<text x="{ml + w / 2}" y="{height - 4}" class="tick" text-anchor="middle">'
        f"{escape(xlabel)}</text>"
    )
    out.append(
        f'<text x="12" y="{mt + h / 2}" class="tick" text-anchor="middle" '
        f'transform="rotate(-90 12 {mt + h / 2})">{escape(ylabel)}</text>'
    )
    for n, (name, v) in enumerate(series.items()):
        color = (colors or {}).get(name, PALETTE[n % len(PALETTE)])
        v = np.asarray(v, float)
        runs, cur = [], []
        for i, y in enumerate(v):
            if np.isfinite(y):
                cur.append(xy(i, float(y)))
            elif cur:
                runs.append(cur)
                cur = []
        if cur:
            runs.append(cur)
        for r in runs:
            if len(r) == 1:
                x, y = r[0].split(",")
                out.append(f'<circle cx="{x}" cy="{y}" r="2" fill="{color}"/>')
            else:
                out.append(
                    f'<polyline fill="none" stroke="{color}" stroke-width="1.6" '
                    f'points="{" ".join(r)}"/>'
                )
        out.append(
            f'<text x="{ml + w - 4}" y="{mt + 14 + 14 * n}" text-anchor="end" '
            f'fill="{color}" class="legend">{escape(name)}</text>'
        )
    out.append("</svg>")
    return "\n".join(out)
