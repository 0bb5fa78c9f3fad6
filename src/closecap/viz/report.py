"""``report.html``: one page to look at a capture, working offline from disk.

It holds the rig seen from above with the people, the per-stage timing table,
per-person plots of reprojection error and 2D confidence over time, overlay
thumbnails per view, and a 3D viewer (three.js, shipped in the package) that
plays ``scene.glb``. Browsers refuse ``fetch`` from ``file://``, so the scene
is embedded as base64 in ``report_files/scene_data.js`` and the viewer is a
classic script; ``closecap view OUT`` serves the same files over HTTP.
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from html import escape
from importlib import resources
from pathlib import Path
from typing import Protocol

import numpy as np

from closecap.io.atomic import atomic_write_text, atomic_writer
from closecap.viz.svgplot import PALETTE, line_plot


class StageTiming(Protocol):
    """What the report reads of one stage's time (``closecap.pipeline.timing.StageTime``)."""

    @property
    def stage(self) -> str: ...
    @property
    def seconds(self) -> float: ...
    @property
    def frames(self) -> int: ...
    @property
    def person_frames(self) -> int: ...


@dataclass(frozen=True)
class ViewerScene:
    """What the 3D viewer shows (all in glTF's +Y-up frame, metres)."""

    glb: bytes | Path  # the scene's GLB, or the file holding it (read piece by piece)
    fps: float
    frames: int
    cameras: list[dict] = field(default_factory=list)  # {"name", "center" (3,), "R" (3, 3)}
    centre: tuple[float, float, float] | None = None
    radius: float = 3.0
    floor: float = 0.0
    frame_numbers: tuple[int, ...] = ()  # the frame number of each animation frame


@dataclass(frozen=True)
class WorstFrame:
    """A frame of the highest reprojection error: its number, the error (pixels, mean over
    the person's keypoints) and who had it, with the overlays of that frame."""

    frame: int
    error_px: float
    person: int
    images: list[tuple[str, str]] = field(default_factory=list)  # (caption, relative path)


@dataclass(frozen=True)
class ReportData:
    title: str
    summary: dict[str, str]
    timings: Sequence[StageTiming]
    reprojection_px: dict[int, np.ndarray]  # person id -> (T,) mean reprojection error, NaN absent
    confidence: dict[int, np.ndarray]  # person id -> (T,) mean 2D keypoint confidence
    rig_image: str | None = None  # path relative to the report
    thumbnails: list[tuple[str, str]] = field(default_factory=list)  # (caption, relative path)
    videos: list[tuple[str, str]] = field(default_factory=list)
    renders: list[tuple[str, str]] = field(default_factory=list)
    viewer: ViewerScene | None = None
    notes: list[str] = field(default_factory=list)
    quality: dict | None = None  # closecap.eval.quality.run_quality's measures
    masks: list[tuple[str, str]] = field(default_factory=list)  # (caption, relative path)
    frames: tuple[int, ...] = ()  # frame numbers of the plots' x axis (empty: 0, 1, ...)
    worst_frames: list[WorstFrame] = field(default_factory=list)


def timing_rows(timings: Sequence[StageTiming]) -> list[tuple[str, float, float, float | None]]:
    """(stage, total s, s per frame, s per person-frame or None) rows, plus a total row."""
    rows = []
    for t in timings:
        per_frame = t.seconds / t.frames if t.frames else float("nan")
        per_pf = t.seconds / t.person_frames if t.person_frames else None
        rows.append((t.stage, t.seconds, per_frame, per_pf))
    total = sum(t.seconds for t in timings)
    frames = max((t.frames for t in timings), default=0)
    pfs = max((t.person_frames for t in timings), default=0)
    rows.append(
        ("total", total, total / frames if frames else float("nan"), total / pfs if pfs else None)
    )
    return rows


def quality_section(q: dict) -> str:
    """The report's "Quality without ground truth" section (closecap.eval.quality)."""
    rows = []
    for pid, h in sorted(q.get("height", {}).items()):
        m = q["motion"].get(pid, {})
        rows.append(
            f"<tr><td>person {pid}</td><td>{h:.2f}</td><td>{m.get('p50', np.nan):.2f}</td>"
            f"<td>{m.get('p95', np.nan):.2f}</td><td>{m.get('max', np.nan):.2f}</td>"
            f"<td>{m.get('jump_m', np.nan):.3f} (frame {m.get('jump_frame', -1)})</td></tr>"
        )
    html = (
        "<section><h2>Quality without ground truth</h2><table><tr><th>person</th>"
        "<th>height (m)</th><th>joint speed p50 (m/s)</th><th>p95</th><th>max</th>"
        f"<th>largest jump (m)</th></tr>{''.join(rows)}</table>"
    )
    sil = q.get("silhouette", {})
    if sil:
        cells = "".join(
            f"<tr><td>{escape(str(v))}</td><td>person {pid}</td><td>{p:.0%}</td>"
            f"<td>{r:.0%}</td></tr>"
            for (v, pid), (p, r) in sorted(sil.items())
        )
        html += (
            "<table><tr><th>view</th><th>person</th><th>silhouette precision</th>"
            f"<th>recall</th></tr>{cells}</table>"
        )
    else:
        html += "<p>No foreground masks: no silhouette precision or recall.</p>"
    for note in q.get("notes", []):
        html += f"<p>{escape(note)}</p>"
    return html + "</section>"


def timing_table_text(timings: Sequence[StageTiming]) -> str:
    """The per-stage timing table as aligned text (the paper's section 4.4 form)."""
    lines = [f"{'stage':<10} {'total s':>9} {'s/frame':>9} {'s/person-frame':>15}"]
    for stage, total, pf, ppf in timing_rows(timings):
        ppf_s = f"{ppf:15.4f}" if ppf is not None else f"{'-':>15}"
        pf_s = f"{pf:9.4f}" if np.isfinite(pf) else f"{'-':>9}"  # a row of no frames (setup)
        lines.append(f"{stage:<10} {total:9.2f} {pf_s} {ppf_s}")
    return "\n".join(lines)


_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0;background:#f5f6f8;
color:#1d232b}
header{background:#1d232b;color:#fff;padding:14px 24px}header h1{margin:0;font-size:20px}
main{padding:16px 24px;max-width:1280px}section{background:#fff;border-radius:8px;padding:14px 18px;
margin:0 0 16px;box-shadow:0 1px 3px rgba(0,0,0,.08)}h2{font-size:16px;margin:0 0 10px}
table{border-collapse:collapse}td,th{padding:4px 10px;border-bottom:1px solid #e3e6ea;
text-align:right}
td:first-child,th:first-child{text-align:left}.grid2{display:flex;flex-wrap:wrap;gap:12px}
.thumb{display:inline-block;text-align:center;font-size:12px}.thumb img{max-height:260px;
border-radius:4px;display:block}#viewer{width:100%;height:520px;background:#20242b;border-radius:6px}
#viewer-status{font-size:12px;color:#667;margin-top:6px}.controls{margin:8px 0}
svg.plot .title{font-size:13px;font-weight:600}svg.plot .tick{font-size:10px;fill:#556}
svg.plot .frame{fill:none;stroke:#ccd}svg.plot .grid{stroke:#eef}svg.plot .legend{font-size:11px}
.kv td{text-align:left}#viewer-status{display:none}#viewer-note{font-size:12px;color:#667}
#viewer-frame-label{display:inline-block;min-width:5em;font-variant-numeric:tabular-nums}
"""


# The frame number beside the viewer's slider (the bundled viewer moves the slider as it
# plays, which fires no input event: the label follows it each animation frame), and a
# readable line in place of the viewer's status fields (kept as data attributes for tests).
_VIEWER_LABELS = """<script>(function(){
var s=document.getElementById('viewer-frame'),l=document.getElementById('viewer-frame-label'),
st=document.getElementById('viewer-status'),n=document.getElementById('viewer-note'),
d=window.CLOSECAP_DATA||{},fr=d.frame_numbers||[];
function show(){var i=parseInt(s.value||'0',10);l.textContent=String(i<fr.length?fr[i]:i);}
function note(){var r=st.dataset.ready;n.textContent=r==='1'?'':r==='-1'?
'the 3D viewer could not start: '+(st.dataset.error||''):'loading…';}
if(s&&l){s.addEventListener('input',show);(function tick(){show();note();
requestAnimationFrame(tick);})();}})();</script>"""


def _worst_section(worst: list[WorstFrame]) -> str:
    """The frames of the highest reprojection error, each with its overlays."""
    rows = []
    for w in worst:
        cells = "".join(
            f'<a class="thumb" href="{escape(rel)}"><img src="{escape(rel)}" '
            f'loading="lazy">{escape(cap)}</a>'
            for cap, rel in w.images
        )
        rows.append(
            f'<h3 style="font-size:14px">frame {w.frame}: {w.error_px:.1f} px '
            f"(person {w.person})</h3>" + (f'<div class="grid2">{cells}</div>' if cells else "")
        )
    return (
        '<section><h2>Worst frames</h2><p style="font-size:12px;color:#667">The frames of '
        "the highest mean reprojection error of a fitted body, worst first.</p>"
        + "".join(rows)
        + "</section>"
    )


_B64_PIECE = 3 << 20  # bytes of GLB encoded at a time (a multiple of 3: no padding inside)


def _write_scene_data(path: Path, glb: bytes | Path, payload: dict) -> None:
    """``window.CLOSECAP_DATA = {"scene_glb_b64": "...", **payload};``: the JSON of that
    object, the scene's base64 written a piece at a time (a long take's scene is tens of
    MB; its base64 and the JSON around it are never held whole)."""
    with atomic_writer(path) as fh, contextlib.ExitStack() as stack:
        src = stack.enter_context(open(glb, "rb")) if isinstance(glb, Path) else io.BytesIO(glb)
        fh.write(b'window.CLOSECAP_DATA = {"scene_glb_b64": "')
        while piece := src.read(_B64_PIECE):
            fh.write(base64.b64encode(piece))
        rest = json.dumps(payload)
        fh.write(('"' + (", " + rest[1:] if rest != "{}" else "}") + ";\n").encode())


def write_report(out_dir: str | Path, data: ReportData) -> Path:
    """Write ``report.html`` (and ``report_files/``) into ``out_dir``; returns the HTML path."""
    out = Path(out_dir)
    files = out / "report_files"
    files.mkdir(parents=True, exist_ok=True)
    parts: list[str] = []
    kv = "".join(
        f"<tr><td><b>{escape(k)}</b></td><td>{escape(v)}</td></tr>" for k, v in data.summary.items()
    )
    parts.append(
        f'<section><h2>Capture</h2><table class="kv">{kv}</table>'
        + "".join(f"<p>{escape(n)}</p>" for n in data.notes)
        + "</section>"
    )
    if data.viewer is not None:
        assets = resources.files("closecap.viz") / "assets"
        with resources.as_file(assets / "viewer.bundle.js") as src:
            shutil.copyfile(src, files / "viewer.js")
        payload = {
            "fps": data.viewer.fps,
            "frames": data.viewer.frames,
            "up": [0, 1, 0],
            "cameras": data.viewer.cameras,
            "radius": data.viewer.radius,
            "floor": data.viewer.floor,
        }
        if data.viewer.frame_numbers:
            payload["frame_numbers"] = [int(f) for f in data.viewer.frame_numbers]
        if data.viewer.centre is not None:
            payload["centre"] = list(data.viewer.centre)
        _write_scene_data(files / "scene_data.js", data.viewer.glb, payload)
        parts.append(
            '<section><h2>3D viewer</h2><div id="viewer"></div>'
            '<div class="controls"><button id="viewer-play">Pause</button> '
            'frame <input id="viewer-frame" type="range" min="0" max="0" value="0" '
            'style="width:60%"> <span id="viewer-frame-label"></span></div>'
            '<div id="viewer-status"></div><div id="viewer-note">loading…</div>'
            '<p style="font-size:12px;color:#667">Drag to orbit, scroll to zoom, right-drag to '
            "pan. Yellow pyramids are the cameras.</p></section>"
        )
    if data.rig_image:
        parts.append(
            f'<section><h2>Rig from above</h2><img src="{escape(data.rig_image)}" '
            'style="max-width:640px"></section>'
        )
    rows = "".join(
        f"<tr><td>{escape(s)}</td><td>{t:.2f}</td>"
        f"<td>{f'{pf:.4f}' if np.isfinite(pf) else '-'}</td>"
        f"<td>{'-' if ppf is None else f'{ppf:.4f}'}</td></tr>"
        for s, t, pf, ppf in timing_rows(data.timings)
    )
    parts.append(
        "<section><h2>Time per stage</h2><table><tr><th>stage</th><th>total (s)</th>"
        "<th>per frame (s)</th><th>per person-frame (s)</th></tr>"
        f"{rows}</table></section>"
    )
    if data.reprojection_px:
        xs = np.asarray(data.frames) if data.frames else None
        colors = {
            f"person {pid}": PALETTE[i % len(PALETTE)]
            for i, pid in enumerate(sorted(data.reprojection_px))
        }
        rep = line_plot(
            {f"person {k}": v for k, v in sorted(data.reprojection_px.items())},
            "Reprojection error of the fitted body",
            "pixels",
            colors=colors,
            xs=xs,
        )
        conf = line_plot(
            {f"person {k}": v for k, v in sorted(data.confidence.items())},
            "Mean 2D keypoint confidence",
            "confidence",
            colors=colors,
            xs=xs,
        )
        parts.append(
            f'<section><h2>Per person over time</h2><div class="grid2">{rep}{conf}</div></section>'
        )
    if data.quality is not None:
        parts.append(quality_section(data.quality))
    if data.worst_frames:
        parts.append(_worst_section(data.worst_frames))
    shown = {rel for w in data.worst_frames for _, rel in w.images}
    for title, items, tag in (
        ("Foreground masks", data.masks, "img"),
        ("Overlays", [t for t in data.thumbnails if t[1] not in shown], "img"),
        ("Renders", data.renders, "img"),
        ("Overlay videos", data.videos, "video"),
    ):
        if not items:
            continue
        cells = []
        for cap, rel in items:
            if tag == "img":
                cells.append(
                    f'<a class="thumb" href="{escape(rel)}"><img src="{escape(rel)}" '
                    f'loading="lazy">{escape(cap)}</a>'
                )
            else:
                cells.append(
                    f'<div class="thumb"><video src="{escape(rel)}" controls muted '
                    f'style="max-height:260px"></video>{escape(cap)}</div>'
                )
        parts.append(
            f'<section><h2>{title}</h2><div class="grid2">{"".join(cells)}</div></section>'
        )
    scripts = ""
    if data.viewer is not None:
        scripts = (
            '<script src="report_files/scene_data.js"></script>'
            '<script src="report_files/viewer.js"></script>'
            "<script>window.closecapStartViewer(document.getElementById('viewer'),"
            "window.CLOSECAP_DATA);</script>" + _VIEWER_LABELS
        )
    html = (
        f'<!doctype html><html><head><meta charset="utf-8"><title>{escape(data.title)}'
        f"</title><style>{_CSS}</style></head><body><header><h1>{escape(data.title)}</h1>"
        f"</header><main>{''.join(parts)}</main>{scripts}</body></html>"
    )
    path = out / "report.html"
    atomic_write_text(path, html)
    return path
