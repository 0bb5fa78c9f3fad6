"""Small dependency-free SVG line plots for the HTML report."""

from __future__ import annotations

from html import escape

import numpy as np

from closecap.viz.colors import PERSON_COLORS, person_hex

PALETTE = tuple(person_hex(i) for i in range(len(PERSON_COLORS)))


def nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """About ``n`` round tick values (1, 2 or 5 times a power of ten apart) covering
    [lo, hi]: the first at or below ``lo``, the last at or above ``hi``."""
    if not (np.isfinite(lo) and np.isfinite(hi)) or hi <= lo:
        hi = lo + 1.0
    raw = (hi - lo) / max(n - 1, 1)
    mag = 10.0 ** np.floor(np.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw * 0.999)
    a, b = np.floor(lo / step + 1e-9), np.ceil(hi / step - 1e-9)
    return [float(round(k * step, 10)) for k in np.arange(a, b + 1)]


def _fmt(v: float) -> str:
    return f"{v:.10g}"


def line_plot(
    series: dict[str, np.ndarray],
    title: str,
    ylabel: str,
    xlabel: str = "frame",
    width: int = 520,
    height: int = 200,
    colors: dict[str, str] | None = None,
    xs: np.ndarray | None = None,
) -> str:
    """An inline ``<svg>`` with one polyline per series; NaN values break the line.

    series: name -> (T,) values over frames. xs: (T,) the frames' numbers for the x axis
    (None: 0 .. T-1). Ticks sit at round values; the legend is a row under the plot, so it
    covers no line.
    """
    names = list(series)
    legend_rows = max(1, -(-sum(len(k) * 7 + 22 for k in names) // max(width - 60, 1)))
    ml, mr, mt, mb = 52, 12, 26, 34 + 16 * legend_rows
    height = height + 16 * (legend_rows - 1)
    w, h = width - ml - mr, height - mt - mb
    vals = [np.asarray(v, float) for v in series.values()]
    finite = np.concatenate([v[np.isfinite(v)] for v in vals]) if vals else np.zeros(0)
    T = max((len(v) for v in vals), default=1)
    x_of = np.arange(T, dtype=float) if xs is None or len(xs) != T else np.asarray(xs, float)
    x0, x1 = float(x_of[0]), float(x_of[-1]) if T > 1 else float(x_of[0]) + 1
    ytop = float(np.percentile(finite, 99) * 1.1) if finite.size else 1.0
    yticks = nice_ticks(0.0, ytop if ytop > 0 else 1.0, 5)
    ymax = yticks[-1]
    xticks = [v for v in nice_ticks(x0, x1, 6) if x0 - 1e-9 <= v <= x1 + 1e-9]
    xticks = [round(v) for v in xticks if float(v).is_integer()] or [int(x0)]

    def px(x: float) -> float:
        return ml + (x - x0) / (x1 - x0) * w if x1 > x0 else ml

    def xy(i: int, y: float) -> str:
        return f"{px(x_of[i]):.1f},{mt + h - min(y, ymax) / ymax * h:.1f}"

    out = [
        f'<svg class="plot" width="{width}" height="{height}" viewBox="0 0 {width} {height}" '
        'xmlns="http://www.w3.org/2000/svg">',
        f'<text x="{ml}" y="16" class="title">{escape(title)}</text>',
        f'<rect x="{ml}" y="{mt}" width="{w}" height="{h}" class="frame"/>',
    ]
    for y in yticks:
        py = mt + h - y / ymax * h
        out.append(f'<line x1="{ml}" x2="{ml + w}" y1="{py:.1f}" y2="{py:.1f}" class="grid"/>')
        out.append(
            f'<text x="{ml - 6}" y="{py + 4:.1f}" class="tick" text-anchor="end">{_fmt(y)}</text>'
        )
    for x in xticks:
        out.append(
            f'<text x="{px(x):.1f}" y="{mt + h + 16}" class="tick" text-anchor="middle">{x}</text>'
        )
    out.append(
        f'<text x="{ml + w / 2}" y="{mt + h + 30}" class="tick" text-anchor="middle">'
        f"{escape(xlabel)}</text>"
    )
    out.append(
        f'<text x="12" y="{mt + h / 2}" class="tick" text-anchor="middle" '
        f'transform="rotate(-90 12 {mt + h / 2})">{escape(ylabel)}</text>'
    )
    lx, ly = ml, mt + h + 46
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
        item = len(name) * 7 + 22
        if lx + item > width - mr and lx > ml:
            lx, ly = ml, ly + 16
        out.append(
            f'<line x1="{lx}" x2="{lx + 14}" y1="{ly - 4}" y2="{ly - 4}" stroke="{color}" '
            'stroke-width="2"/>'
        )
        out.append(
            f'<text x="{lx + 18}" y="{ly}" fill="{color}" class="legend">{escape(name)}</text>'
        )
        lx += item
    out.append("</svg>")
    return "\n".join(out)
