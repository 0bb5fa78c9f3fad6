"""The given calibration refined on the run's own people (``closecap run --refine-calib``).

After a first tracking pass with the given cameras, every keypoint of a tracked person
that the tracker triangulated and that at least two views detected (confidence >=
``min_conf``) becomes one point of a bundle adjustment
(:func:`closecap.calib.bundle.bundle_adjust`): the cameras' extrinsics (and, optionally,
one focal scale and k1, k2 per pinhole camera) and the points are adjusted to the 2D
keypoints, in pixels, with a robust loss (soft L1, ``f_scale`` pixels) and the detector's
confidences as weights; a second round leaves out the observations beyond ``outlier_px``
after the first (left/right swaps, a wrong person's joint).

Gauge: every used camera is free during the adjustment; the result is then brought back
onto the given calibration's world frame by the similarity (rotation, translation, scale)
that maps the adjusted camera centres closest to the given ones (with two cameras: the
first camera keeps its pose and the baseline its length). The world therefore keeps its
origin, axes and metres; only the cameras' disagreement with one another changes.

The refinement is kept only when it pays: when the median reprojection error of the
observations drops by at least ``min_gain`` (a fraction); an exact rig with noisy
keypoints gains next to nothing and is left exactly as given.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from closecap.calib import detect_format, write_calibration
from closecap.calib.bundle import bundle_adjust, reprojection_errors
from closecap.cameras import Camera
from closecap.errors import CloseCapError
from closecap.io.atomic import atomic_write_json
from closecap.io.jsonfile import json_ready, load_json
from closecap.pipeline.config import RunConfig
from closecap.pipeline.inputs import view_images
from closecap.pipeline.timing import StageTime
from closecap.track import track_sequence
from closecap.types import FrameTracks

log = logging.getLogger(__name__)

__all__ = [
    "CameraMove",
    "RigRefinement",
    "observations",
    "refine_rig",
    "refine_summary",
    "refined_cameras",
    "stage_refine",
]

MIN_POINTS = 50  # triangulated keypoints seen twice or more: fewer refine nothing


def _num(x: float) -> float | None:
    """x, or None where it is not finite (JSON has no NaN)."""
    return float(x) if np.isfinite(x) else None


@dataclass(frozen=True)
class CameraMove:
    """What the refinement did to one camera.

    centre_m: distance between the refined and the given camera centre, metres.
    rotation_deg: angle of the rotation between the refined and the given orientation.
    focal_ratio: refined over given fx (1.0 with the intrinsics fixed).
    before_px, after_px: median reprojection error of the camera's observations with the
        given and the refined rig (points triangulated with each), pixels.
    observations: the camera's 2D keypoints in the adjustment.
    """

    name: str
    centre_m: float
    rotation_deg: float
    focal_ratio: float
    before_px: float
    after_px: float
    observations: int


@dataclass(frozen=True)
class RigRefinement:
    """cameras: the rig to use (the refined one when ``accepted``, else the given one).
    refined: the adjusted rig, whether accepted or not. moves: per given camera.
    accepted: the refinement paid (see module docstring); reason: why, in words.
    before_px, after_px: median reprojection error of all observations.
    points, observations: the adjustment's size.
    """

    cameras: tuple[Camera, ...]
    refined: tuple[Camera, ...]
    moves: tuple[CameraMove, ...]
    accepted: bool
    reason: str
    before_px: float
    after_px: float
    points: int
    observations: int

    def as_json(self) -> dict:
        """A JSON-ready summary (the run's ``calibration_refined.json``; errors not measured
        are null)."""
        return {
            "accepted": self.accepted,
            "reason": self.reason,
            "median_error_px": {"before": _num(self.before_px), "after": _num(self.after_px)},
            "points": self.points,
            "observations": self.observations,
            "cameras": [
                {
                    "name": m.name,
                    "centre_moved_cm": 100.0 * m.centre_m,
                    "rotated_deg": m.rotation_deg,
                    "focal_ratio": m.focal_ratio,
                    "median_error_px": {"before": _num(m.before_px), "after": _num(m.after_px)},
                    "observations": m.observations,
                }
                for m in self.moves
            ],
        }

    def lines(self) -> list[str]:
        """One line per camera (for the run log)."""
        return [
            f"{m.name}: centre moved {100 * m.centre_m:.1f} cm, rotated {m.rotation_deg:.2f} deg"
            + (f", focal x{m.focal_ratio:.4f}" if m.focal_ratio != 1.0 else "")
            + f"; median reprojection {m.before_px:.1f} -> {m.after_px:.1f} px"
            + f" ({m.observations} keypoints)"
            for m in self.moves
        ]


def observations(
    tracks: Iterable[FrameTracks], num_views: int, min_conf: float = 0.3
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The adjustment's observations from tracked frames: (view, point, xy, weight, X0).

    One point per (frame, person, keypoint) triangulated by the tracker (quality > 0) and
    detected with confidence >= ``min_conf`` in at least two views; view, point (M,) int;
    xy (M, 2) pixels; weight (M,) the detector's confidence; X0 (N, 3) the tracker's
    triangulation, metres.
    """
    views, pts, xys, ws, X0 = [], [], [], [], []
    n = 0
    for ft in tracks:
        for p in ft.people:
            k2 = np.asarray(p.keypoints2d, float)[:num_views]
            k3 = np.asarray(p.keypoints3d, float)
            seen = k2[:, :, 2] >= min_conf  # (V, K)
            ok = (k3[:, 3] > 0) & (seen.sum(0) >= 2) & np.isfinite(k3[:, :3]).all(1)
            for k in np.flatnonzero(ok):
                vs = np.flatnonzero(seen[:, k])
                views.append(vs)
                pts.append(np.full(len(vs), n))
                xys.append(k2[vs, k, :2])
                ws.append(k2[vs, k, 2])
                X0.append(k3[k, :3])
                n += 1
    if n == 0:
        z = np.zeros(0, dtype=np.intp)
        return z, z, np.zeros((0, 2)), np.zeros(0), np.zeros((0, 3))
    return (
        np.concatenate(views).astype(np.intp),
        np.concatenate(pts).astype(np.intp),
        np.concatenate(xys),
        np.concatenate(ws),
        np.asarray(X0),
    )


def _rotation_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = (np.trace(np.asarray(a) @ np.asarray(b).T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _moved(c: Camera, R: np.ndarray, t: np.ndarray) -> Camera:
    return Camera(c.name, c.K, c.dist, R, t, c.width, c.height, c.model)


def similarity_to_given(
    cams: Sequence[Camera], given: Sequence[Camera]
) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, Rs, tr): the similarity ``X -> s Rs X + tr`` that maps the centres of ``cams``
    closest (least squares) onto ``given``'s; with two cameras, the one that puts the
    first camera on the given first camera's pose and scales the baseline to its given
    length."""
    A = np.array([c.center for c in cams])
    B = np.array([c.center for c in given])
    if len(cams) < 3:
        Rs = given[0].R.T @ cams[0].R
        s = float(np.linalg.norm(B[-1] - B[0]) / max(np.linalg.norm(A[-1] - A[0]), 1e-12))
        return s, Rs, B[0] - s * Rs @ A[0]
    ma, mb = A.mean(0), B.mean(0)
    U, S, Vt = np.linalg.svd((B - mb).T @ (A - ma))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    Rs = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / np.sum((A - ma) ** 2))
    return s, Rs, mb - s * Rs @ ma


def moved_by(cams: Sequence[Camera], s: float, Rs: np.ndarray, tr: np.ndarray) -> list[Camera]:
    """The cameras of a world moved by ``X -> s Rs X + tr`` (the same images)."""
    out = []
    for c in cams:
        # x_cam ~ R Rs^T (X_new - tr) / s: the same pixels up to the depth's scale
        R = c.R @ Rs.T
        out.append(_moved(c, R, s * c.t - R @ tr))
    return out


def refine_rig(
    cams: Sequence[Camera],
    tracks: Iterable[FrameTracks],
    *,
    use_views: Sequence[int] | None = None,
    refine_focal: bool = False,
    min_conf: float = 0.3,
    f_scale: float = 3.0,
    outlier_px: float = 40.0,
    min_gain: float = 0.05,
    max_points: int = 1000,
    max_nfev: int = 100,
) -> RigRefinement:
    """Refine ``cams``' extrinsics (and focal lengths with ``refine_focal``) on the tracked
    people of ``tracks`` (see module docstring).

    use_views: the cameras whose keypoints are used and whose poses are refined (default
        all; the others keep their given pose). min_conf: the smallest confidence of an
        observation. f_scale: the robust loss's scale, pixels. outlier_px: observations
        farther than this after the first round are left out of the second. min_gain: the
        smallest relative drop of the median reprojection error for which the refined rig
        is used. max_points: above this many points, every n-th frame of ``tracks`` only
        (the adjustment's time grows faster than its size; docs/fitting.md). max_nfev: the
        adjustment's evaluations per round.
    """
    given = tuple(cams)
    used = list(range(len(given))) if use_views is None else sorted(set(use_views))
    tracks = list(tracks)
    view, point, xy, w, X0 = observations(tracks, len(given), min_conf)
    if len(X0) > max_points:
        tracks = tracks[:: -(-len(X0) // max_points)]
        view, point, xy, w, X0 = observations(tracks, len(given), min_conf)
    keep = np.isin(view, used)
    view, point, xy, w = view[keep], point[keep], xy[keep], w[keep]
    # points still seen twice among the used views
    twice = np.bincount(point, minlength=len(X0)) >= 2
    keep = twice[point]
    remap = -np.ones(len(X0), dtype=np.intp)
    remap[twice] = np.arange(int(twice.sum()))
    view, point, xy, w, X0 = view[keep], remap[point[keep]], xy[keep], w[keep], X0[twice]
    nothing = [
        CameraMove(c.name, 0.0, 0.0, 1.0, np.nan, np.nan, int((view == v).sum()))
        for v, c in enumerate(given)
    ]
    if len(used) < 2 or len(X0) < MIN_POINTS:
        reason = (
            f"too few keypoints seen by two cameras ({len(X0)}, needs {MIN_POINTS})"
            if len(used) >= 2
            else "fewer than two cameras to refine"
        )
        return RigRefinement(given, given, tuple(nothing), False, reason, np.nan, np.nan, 0, 0)
    local = {v: i for i, v in enumerate(used)}
    lv = np.array([local[v] for v in view], dtype=np.intp)
    sub = [given[v] for v in used]
    free = () if len(sub) >= 3 else (0,)
    first = bundle_adjust(sub, lv, point, xy, X0, w, free, False, "soft_l1", f_scale, max_nfev)
    inl = first.errors_after < outlier_px
    second = bundle_adjust(
        list(first.cameras),
        lv[inl],
        point[inl],
        xy[inl],
        first.points,
        w[inl],
        free,
        refine_focal,
        "soft_l1",
        f_scale,
        max_nfev,
    )
    sim = similarity_to_given(second.cameras, sub)
    aligned = moved_by(second.cameras, *sim)
    refined = list(given)
    for v, c in zip(used, aligned, strict=True):
        refined[v] = c
    # Both rigs judged alike: the same (inlier) observations, the points adjusted to each
    # rig with its cameras held.
    lv, point, xy, w = lv[inl], point[inl], xy[inl], w[inl]
    held = range(len(sub))
    err_before = bundle_adjust(
        sub, lv, point, xy, X0, w, held, False, "soft_l1", f_scale
    ).errors_after
    err_after = reprojection_errors(
        aligned, lv, point, xy, sim[0] * second.points @ sim[1].T + sim[2]
    )
    n = len(X0)
    moves = []
    for v, c in enumerate(given):
        r = refined[v]
        sel = lv == local[v] if v in local else np.zeros(len(lv), bool)
        moves.append(
            CameraMove(
                c.name,
                float(np.linalg.norm(r.center - c.center)),
                _rotation_deg(r.R, c.R),
                float(r.K[0, 0] / c.K[0, 0]),
                float(np.median(err_before[sel])) if sel.any() else float("nan"),
                float(np.median(err_after[sel])) if sel.any() else float("nan"),
                int(sel.sum()),
            )
        )
    before, after = float(np.median(err_before)), float(np.median(err_after))
    gain = 1.0 - after / before if before > 0 else 0.0
    accepted = gain >= min_gain
    reason = f"median reprojection error {before:.2f} -> {after:.2f} px ({-100 * gain:+.1f} %)" + (
        "" if accepted else f"; below the {100 * min_gain:.0f} % that pays: rig kept as given"
    )
    return RigRefinement(
        tuple(refined) if accepted else given,
        tuple(refined),
        tuple(moves),
        accepted,
        reason,
        before,
        after,
        n,
        len(lv),
    )


# ---- the run's refinement step ------------------------------------------------------------
REFINED_JSON = "calibration_refined.json"  # what moved, and the cameras used (resume)
BLOCK_FRAMES = 30  # a long take is refined on blocks of consecutive frames spread over it


def refine_frames(frames: range, max_frames: int) -> list[range]:
    """Blocks of consecutive frames of ``frames`` to refine on: all of them when there
    are at most ``max_frames``, else blocks of ``BLOCK_FRAMES`` spread evenly over the take
    (``max_frames`` in all); each block is tracked on its own."""
    if len(frames) <= max_frames:
        return [frames]
    n = max(1, max_frames // BLOCK_FRAMES)
    size = max_frames // n
    starts = np.linspace(frames.start, frames.stop - size, n).round().astype(int)
    return [range(int(a), int(a) + size) for a in starts]


def refined_calibration_path(out: Path, calib: Path) -> Path:
    """Where the run writes the refined calibration: ``calibration_refined/`` (EasyMocap
    ``intri.yml`` + ``extri.yml``) for an EasyMocap input, else ``calibration_refined.toml``
    (Pose2Sim: the input's format, or the writable one nearest to it)."""
    return out / (
        "calibration_refined" if detect_format(calib) == "easymocap" else "calibration_refined.toml"
    )


def _camera_json(c: Camera) -> dict:
    return {
        "name": c.name,
        "K": np.asarray(c.K).tolist(),
        "dist": np.asarray(c.dist).tolist(),
        "R": np.asarray(c.R).tolist(),
        "t": np.asarray(c.t).tolist(),
        "width": int(c.width),
        "height": int(c.height),
        "model": c.model,
    }


def _saved_cameras(path: Path, given: Sequence[Camera]) -> list[Camera] | None:
    """The cameras a finished refinement saved in ``path`` (None: none usable)."""
    try:
        doc = load_json(path)
        rows = doc["used"]
        cams = [
            Camera(
                r["name"],
                np.asarray(r["K"], float),
                np.asarray(r["dist"], float),
                np.asarray(r["R"], float),
                np.asarray(r["t"], float),
                int(r["width"]),
                int(r["height"]),
                str(r["model"]),
            )
            for r in rows
        ]
    except (CloseCapError, KeyError, TypeError, ValueError):
        return None
    if [c.name for c in cams] != [c.name for c in given]:
        return None
    return cams


def stage_refine(
    cfg: RunConfig,
    cams: Sequence[Camera],
    out: Path,
    source,
    frames: range,
    redo: bool,
    say: Callable[[str], None] | None = None,
) -> tuple[list[Camera], StageTime, bool]:
    """The run's refinement (``cfg.refine``): track ``frames`` of ``source`` (the run's 2D
    detections) with the given ``cams``, refine the rig on the tracked people, write
    ``calibration_refined.*`` (only when kept) and ``calibration_refined.json`` into ``out``
    and log what moved. Returns the cameras the run goes on with, the step's time and the
    whether the rig differs from the one an earlier run saved there (its tracks and fits are
    then stale). A finished refinement is reused when ``redo`` is False. say: where the
    lines on what moved go (default: the log)."""
    say = say or log.info
    t0 = time.perf_counter()
    saved = out / REFINED_JSON
    before = _saved_cameras(saved, cams) if saved.is_file() else None
    if not redo and before is not None:
        say(f"calibration refinement: reused ({saved})")
        return before, StageTime("refine", 0.0, 0), False
    blocks = refine_frames(frames, cfg.refine.max_frames)
    names = [c.name for c in cams]
    tracked: list[FrameTracks] = []
    track_cfg = cfg.track
    for block in blocks:
        wants = track_cfg.mode == "paper"  # the paper's tracker reads the images
        images = view_images(cfg, names, block) if wants else None
        tracked += track_sequence((source[i] for i in block), cams, track_cfg, images)
    res = refine_rig(
        cams,
        tracked,
        refine_focal=cfg.refine.refine_focal,
        min_gain=cfg.refine.min_gain,
    )
    say(f"calibration refined on the people of {len(tracked)} frames: {res.reason}")
    for line in res.lines():
        say(f"  {line}")
    target = refined_calibration_path(out, cfg.calib)
    if res.accepted:
        write_calibration(res.cameras, target)
    elif target.is_file():
        target.unlink()  # an earlier run's refined rig is not this one's
    doc = {
        **res.as_json(),
        "frames": len(tracked),
        "file": target.name if res.accepted else None,
        "used": [_camera_json(c) for c in res.cameras],
    }
    atomic_write_json(saved, json_ready(doc), indent=1)
    changed = before is not None and any(
        not (np.allclose(a.R, b.R, atol=1e-9) and np.allclose(a.t, b.t, atol=1e-9))
        or not np.allclose(a.K, b.K, atol=1e-9)
        for a, b in zip(before, res.cameras, strict=True)
    )
    seconds = time.perf_counter() - t0
    return list(res.cameras), StageTime("refine", seconds, len(tracked)), changed


def _px(x) -> str:
    return "-" if x is None else f"{x:.1f}"


def refine_summary(out: Path) -> str | None:
    """The report's line on the refined calibration of the run in ``out`` (None: the run
    did not refine)."""
    path = out / REFINED_JSON
    if not path.is_file():
        return None
    try:
        doc = load_json(path)
        cams = ", ".join(
            "{} {:.1f} cm {:.2f} deg {}->{} px".format(
                c["name"],
                c["centre_moved_cm"],
                c["rotated_deg"],
                _px(c["median_error_px"]["before"]),
                _px(c["median_error_px"]["after"]),
            )
            for c in doc["cameras"]
        )
        head = (
            f"refined on the people, written to {doc['file']}"
            if doc["accepted"]
            else "refinement did not pay: the given calibration was used"
        )
        return f"{head} ({doc['reason']}); {cams}"
    except (CloseCapError, KeyError, TypeError, ValueError):
        return None


def refined_cameras(out: Path, cams: Sequence[Camera]) -> list[Camera]:
    """The rig a finished refinement in ``out`` went on with (a run resumed after its track
    stage); the given ``cams`` when there is none (with a warning)."""
    saved = out / REFINED_JSON
    again = _saved_cameras(saved, cams) if saved.is_file() else None
    if again is None:
        log.warning(
            "closecap: warning: %s: no refined calibration to reuse; the given one is used "
            "(add --from track to refine)",
            saved,
        )
        return list(cams)
    return again
