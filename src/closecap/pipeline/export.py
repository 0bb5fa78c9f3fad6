"""The export stage: scene.glb, BVH, TRC, C3D, per-person npz, meshes, pictures and report.html."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from closecap.body import BodyModel
from closecap.body.height import shape_height
from closecap.calib.plot import draw_rig, rig_up_axis
from closecap.cameras import Camera
from closecap.detect.masks import write_masks
from closecap.errors import CloseCapError
from closecap.eval.quality import run_quality
from closecap.export import PersonAnimation, write_bvh, write_obj, write_ply
from closecap.export.c3d import c3d_available, write_c3d
from closecap.export.gltf import build_glb, write_scene_glb
from closecap.export.rotations import rotation_between
from closecap.export.trc import trc_rotation, write_trc
from closecap.io.atomic import atomic_write_npz
from closecap.io.progress import OverallProgress
from closecap.pipeline.config import RunConfig
from closecap.pipeline.inputs import run_fps, view_paths
from closecap.pipeline.masks import RunMasks
from closecap.pipeline.outdir import remove_stale
from closecap.pipeline.people import choice_of, choose_people
from closecap.pipeline.pictures import write_overlays, write_png, write_renders
from closecap.pipeline.refine import refine_summary
from closecap.pipeline.sequence import PersonSequence, gather_sequence
from closecap.pipeline.timing import StageTime
from closecap.viz.colors import person_color
from closecap.viz.render import MeshRenderer
from closecap.viz.report import ReportData, ViewerScene, WorstFrame, write_report

log = logging.getLogger(__name__)

_SHOULDERS, _HIPS, _FEET = (5, 6), (11, 12), (15, 16, 17, 18, 19, 20, 21, 22)


BODY_BLOCK = 8  # run frames whose bodies the model computes in one batch (see blocks())


def blocks(present: np.ndarray) -> list[np.ndarray]:
    """The indices of ``present`` frames, in batches for the body model: those of each
    block of :data:`BODY_BLOCK` frames. The model's last bits depend on its batch, so a
    chunked export (chunks of whole blocks) puts each frame in the batch of the single
    process and writes the same bytes."""
    idx = np.flatnonzero(present)
    return [b for b in np.split(idx, np.flatnonzero(np.diff(idx // BODY_BLOCK)) + 1) if len(b)]


def people_keypoints(model: BodyModel, people: list[PersonSequence]) -> dict[int, np.ndarray]:
    """(T, 23, 3) model keypoints per person (NaN where absent), batched per :func:`blocks`."""
    out = {}
    for p in people:
        k = np.full((len(p.present), 23, 3), np.nan)
        for sl in blocks(p.present):
            k[sl] = model.keypoints(
                p.poses[sl], np.repeat(p.betas[None], len(sl), 0), p.Rh[sl], p.Th[sl]
            )
        out[p.id] = k
    return out


def up_vectors(kp: np.ndarray) -> np.ndarray:
    """(n, 3) hips -> shoulders vectors of a person's keypoints ``kp`` (T, 23, 3), the
    frames where they are finite (in frame order)."""
    v = kp[:, _SHOULDERS].mean(1) - kp[:, _HIPS].mean(1)
    return v[np.isfinite(v).all(1)]


def estimate_people_up(keypoints: dict[int, np.ndarray], cams: Sequence[Camera]) -> np.ndarray:
    """World up from the bodies (hips -> shoulders), snapped to a world axis within 20 deg."""
    return up_from_vectors([up_vectors(kp) for kp in keypoints.values()], cams)


def up_from_vectors(vecs: list[np.ndarray], cams: Sequence[Camera]) -> np.ndarray:
    """:func:`estimate_people_up` of the people's :func:`up_vectors`."""
    v = np.concatenate(vecs) if vecs else np.zeros((0, 3))
    if len(v) == 0:
        return rig_up_axis(cams)[0]
    m = v.mean(0)
    m /= np.linalg.norm(m)
    k = int(np.argmax(np.abs(m)))
    if abs(m[k]) > np.cos(np.radians(20)):
        axis = np.zeros(3)
        axis[k] = np.sign(m[k])
        return axis
    return m


def scene_extent(
    parts: Callable[[], Iterable[np.ndarray]], up: np.ndarray
) -> tuple[np.ndarray, float, float]:
    """The viewer's centre (3,) of all finite keypoints, their spread (95th percentile of
    the distances to it, metres) and the floor (2nd percentile of the feet's height along
    ``up``), over the keypoints (n, 23, 3) that ``parts()`` yields (twice), each person's
    frames in order: the same numbers whether a person comes whole or in time chunks."""
    total: np.ndarray = np.zeros(3)
    count, feet = 0, 0
    for k in parts():
        pts = k.reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(1)]
        total = np.concatenate([total[None], pts]).sum(0)  # a sum in frame order
        count += len(pts)
        feet += int(np.isfinite(k[:, _FEET]).all(-1).sum())
    centre = total / count if count else np.zeros(3)
    d, f = np.empty(count), np.empty(feet)  # filled in place: a long take's are tens of MB
    i = j = 0
    for k in parts():
        pts = k.reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(1)]
        d[i : i + len(pts)] = np.linalg.norm(pts - centre, axis=1)
        i += len(pts)
        foot = k[:, _FEET].reshape(-1, 3)
        foot = foot[np.isfinite(foot).all(1)]
        f[j : j + len(foot)] = (foot * up).sum(-1)
        j += len(foot)
    floor = float(np.percentile(f, 2)) if len(f) else 0.0
    spread = float(np.percentile(d, 95)) if len(d) else 1.0
    return centre, spread, floor


def _animations(model: BodyModel, people: list[PersonSequence]) -> list[PersonAnimation]:
    return [person_animation(model, p, i) for i, p in enumerate(people)]


def person_animation(
    model: BodyModel, p: PersonSequence, index: int, motion=None
) -> PersonAnimation:
    """The glTF animation of ``p`` (the ``index``-th person exported: its colour); motion:
    its values streamed (:attr:`PersonAnimation.motion`), then ``p``'s poses are not read."""
    J = model.num_joints
    rest = model.forward(np.zeros((1, J * 3)), p.betas[None], np.zeros((1, 3)), np.zeros((1, 3)))
    assert rest.vertices is not None  # forward(vertices=True)
    none = np.zeros((0, J, 3))
    return PersonAnimation(
        id=p.id,
        rest_vertices=rest.vertices[0],
        rest_joints=rest.joints[0],
        parents=np.asarray(model.parents),
        faces=np.asarray(model.faces),
        weights=np.asarray(model.weights),
        poses=none if motion is not None else p.poses.reshape(-1, J, 3),
        Rh=none[:, 0] if motion is not None else p.Rh,
        Th=none[:, 0] if motion is not None else p.Th,
        present=p.present,
        color=person_color(index),
        joint_names=tuple(model.joint_names),
        motion=motion,
    )


def whole_take_export(cfg, cams, out, model, frames, result, run_masks, manifest, fresh) -> None:
    """:func:`stage_export` as a :func:`closecap.pipeline.run.run_pipeline` ``exporter``
    (the whole take's arrays in memory at once; the run's default exports in time chunks,
    :mod:`closecap.pipeline.export_chunks`, the same files)."""
    stage_export(cfg, cams, out, model, frames, result, False, run_masks)


def stage_export(
    cfg: RunConfig,
    cams: Sequence[Camera],
    out: Path,
    model: BodyModel,
    frames: range,
    result,
    progress: bool | OverallProgress,
    run_masks: RunMasks,
) -> None:
    t0 = time.perf_counter()
    opts = cfg.export
    overall = progress if isinstance(progress, OverallProgress) else None
    if overall is not None:  # the run's one bar: the export is one step of it
        overall.start("export")
    show_bars = overall is None and bool(progress)  # bars of the export's own steps
    people, chosen = choose_people(
        gather_sequence(out, frames, model.num_joints, model.num_betas), choice_of(opts)
    )
    for line in chosen:
        log.info("export: %s", line)
    _remove_unchosen(out, {p.id for p in people})
    result.people = tuple(p.id for p in people)
    fps = run_fps(cfg, cams)
    kps = people_keypoints(model, people)
    up = estimate_people_up(kps, cams)
    W = rotation_between(up, np.array([0.0, 1.0, 0.0]))  # world -> glTF / BVH (+Y up)
    anims = _animations(model, people)
    notes: list[str] = []
    # The viewer of the report reads the scene from scene.glb (a long take's scene, tens of
    # MB, is not held in memory); built in memory only when no scene.glb is written.
    glb: bytes | Path = b""
    if opts.glb and anims:
        write_scene_glb(out / "scene.glb", anims, fps, W)
        result.outputs["scene"] = str(out / "scene.glb")
        glb = out / "scene.glb"
    elif anims and opts.report:
        glb = build_glb(anims, fps, W)
    for p, a in zip(people, anims, strict=True):
        if opts.bvh:
            write_bvh(
                out / "bvh" / f"person_{p.id}.bvh",
                a.rest_joints,
                a.parents,
                a.poses,
                a.Rh,
                a.Th,
                fps,
                a.joint_names,
                world_to_bvh=W,
            )
        if opts.npz:
            atomic_write_npz(
                out / "people" / f"person_{p.id}.npz",
                frames=p.frames,
                present=p.present,
                poses=p.poses,
                Rh=p.Rh,
                Th=p.Th,
                betas=p.betas,
                height_m=np.array(shape_height(model, p.betas)),
                shapes=p.shapes,
                keypoints3d=kps[p.id],
                reprojection_px=p.reprojection_px,
                fps=np.array(fps),
            )
    notes += _write_markers(out, people, kps, fps, up, opts, result)
    if opts.bvh and people:
        result.outputs["bvh"] = str(out / "bvh")
    if opts.npz and people:
        result.outputs["people"] = str(out / "people")
    if opts.meshes != "none":
        write_meshes(out, model, people, frames, opts.meshes)
        result.outputs["meshes"] = str(out / "meshes")
    timing_export = time.perf_counter() - t0

    def measure(masks_of):
        return run_quality(model, cams, people, kps, fps, frames, masks_of)

    # the report's quality measures alongside the pictures
    quality = ReportQuality(cfg, cams, out, people, frames, run_masks, measure).start()
    try:
        thumbs, videos, renders, worst = _whole_take_pictures(
            cfg, cams, out, model, people, frames, up, notes, result, show_bars, timing_export
        )
    except BaseException:
        quality.settle()
        raise
    if opts.report:
        pelvis = {p.id: pelvis_path(kps[p.id], p.present) for p in people}
        extent = scene_extent(lambda: kps.values(), up) if anims else None
        write_run_report(
            ReportInputs(cfg, cams, out, model, frames, fps, people, chosen, notes),
            Pictures(thumbs, videos, renders, worst),
            (glb, W, up, extent, pelvis),
            quality,
            result,
        )
    if overall is not None:
        overall.update(len(frames))


def _whole_take_pictures(
    cfg, cams, out, model, people, frames, up, notes, result, show_bars, timing_export
):
    """:func:`stage_export`'s pictures (overlays, renders) and its timing rows ``export``
    and ``pictures``; returns (thumbnails, videos, renders, the worst frames)."""
    opts = cfg.export
    paths = view_paths(cfg, [c.name for c in cams])
    worst = worst_frames(people, opts.thumbnails_per_view)
    thumbs: list[tuple[str, str]] = []
    videos: list[tuple[str, str]] = []
    renders: list[tuple[str, str]] = []
    need_gl = (opts.overlays != "none" and paths is not None) or opts.renders
    renderer = None
    if need_gl and people:
        try:
            renderer = MeshRenderer()
        except CloseCapError as err:
            log.warning("no overlays or renders: %s", err)
            notes.append(f"Overlays and renders were skipped: {err}")
    if renderer is not None:
        t1 = time.perf_counter()
        if opts.overlays != "none" and paths is not None:
            thumbs, videos = write_overlays(
                out,
                cams,
                paths,
                model,
                people,
                frames,
                opts.overlays,
                opts.overlay_scale,
                opts.thumbnails_per_view,
                renderer,
                show_bars,
                at=[t for t, _, _ in worst],
            )
        if opts.renders:
            renders = write_renders(out, model, people, up, renderer, frames=frames)
        if thumbs or videos:
            result.outputs["overlays"] = str(out / "overlays")
        if renders:
            result.outputs["renders"] = str(out / "renders")
        result.timings.append(StageTime("pictures", time.perf_counter() - t1, len(frames)))
    result.timings.insert(
        len(result.timings) - (1 if renderer is not None else 0),
        StageTime("export", timing_export, len(frames)),
    )
    return thumbs, videos, renders, worst


def pelvis_path(kp: np.ndarray, present: np.ndarray) -> np.ndarray:
    """(T, 3) a person's pelvis (the hips' midpoint) where present, NaN elsewhere."""
    return np.where(present[:, None], kp[:, _HIPS].mean(1), np.nan)


@dataclass(frozen=True)
class ReportInputs:
    """What the report shows of a run's export (its people: whole-take sequences, whose
    ``present``, ``betas``, ``reprojection_px`` and ``confidence`` the report reads)."""

    cfg: RunConfig
    cams: Sequence[Camera]
    out: Path
    model: BodyModel
    frames: range
    fps: float
    people: list[PersonSequence]
    chosen: list[str]
    notes: list[str]


@dataclass(frozen=True)
class Pictures:
    """The pictures written for the report: (caption, path relative to OUT) each, and
    the worst fitted frames (run-frame index, error px, person id)."""

    thumbs: list[tuple[str, str]]
    videos: list[tuple[str, str]]
    renders: list[tuple[str, str]]
    worst: list[tuple[int, float, int]]


def write_run_report(
    run: ReportInputs,
    pics: Pictures,
    scene: tuple,
    quality: ReportQuality,
    result,
) -> None:
    """``rig.png`` and ``report.html`` of an export. scene: (scene.glb path or bytes, the
    world -> glTF rotation, up, :func:`scene_extent` or None without people, {id: (T, 3)
    :func:`pelvis_path`}); quality: the quality measures, perhaps under way. Adds the rows
    ``quality`` (the time waited for them here) and ``report`` to ``result.timings`` (the
    report's table has the first)."""
    t0 = time.perf_counter()
    cfg, cams, out, model, frames, fps = run.cfg, run.cams, run.out, run.model, run.frames, run.fps
    people = run.people
    glb, W, up, extent, pelvis = scene
    colors = {p.id: person_color(i) for i, p in enumerate(people)}
    write_png(out / "rig.png", draw_rig(cams, "people's paths", 720, up, pelvis, colors))
    viewer = _viewer_scene(glb, fps, len(frames), cams, W, extent) if extent else None
    if viewer is not None:
        viewer = dataclasses.replace(viewer, frame_numbers=tuple(frames))
    worst_report = [
        WorstFrame(
            frame=frames[t],
            error_px=err,
            person=pid,
            images=[(c, r) for c, r in pics.thumbs if r.endswith(f"/{frames[t]:06d}.jpg")],
        )
        for t, err, pid in pics.worst
    ]
    summary = {
        "views": f"{len(cams)} ({', '.join(c.name for c in cams)})",
        "frames": f"{len(frames)} ({frames.start}..{frames.stop - 1}) at {fps:g} fps",
        "people": ", ".join(f"person {p.id}: {int(p.present.sum())} frames" for p in people)
        or "none found",
        "body model": str(cfg.model),
        "tracking": cfg.track.mode,
        "fitting": cfg.fit.mode,
        "heights": ", ".join(_height_text(model, p, cfg.fit) for p in people) or "-",
        "outputs": _outputs_line(out),
    }
    if run.chosen:
        summary["people chosen"] = "; ".join(run.chosen)
    if cfg.sync_note:
        summary["sync offsets"] = cfg.sync_note
    refined = refine_summary(out) if cfg.refine.refine else None
    if refined is not None:
        summary["calibration"] = refined
    t1 = time.perf_counter()
    measures, mask_images = quality.result()
    waited = time.perf_counter() - t1
    log.info(
        "quality measures in %.1f s (%.1f s waited for after the pictures)",
        quality.seconds,
        waited,
    )
    result.timings.append(StageTime("quality", waited, len(frames)))
    result.report = write_report(
        out,
        ReportData(
            title=f"closecap capture: {out.name}",
            summary=summary,
            timings=result.timings,
            reprojection_px={p.id: p.reprojection_px for p in people},
            confidence={p.id: p.confidence for p in people},
            rig_image="rig.png",
            thumbnails=pics.thumbs,
            videos=pics.videos,
            renders=pics.renders,
            viewer=viewer,
            notes=run.notes,
            quality=measures,
            masks=mask_images,
            frames=tuple(frames),
            worst_frames=worst_report,
        ),
    )
    result.timings.append(StageTime("report", time.perf_counter() - t0 - waited, len(frames)))


_PERSON_FILES = ("bvh/person_*.bvh", "people/person_*.npz", "trc/person_*.trc", "c3d/person_*.c3d")


def _remove_unchosen(out: Path, ids: set[int]) -> None:
    """Remove per-person files of an earlier export of people not exported now (a re-export
    with ``--drop-ids`` or a merge leaves no file of a dropped person)."""

    def stale(path: Path) -> bool:
        tail = path.stem.removeprefix("person_")
        return tail.isdigit() and int(tail) not in ids

    files = [f for pat in _PERSON_FILES for f in out.glob(pat) if stale(f)]
    files += [
        f for d in out.glob("meshes/person_*") if d.is_dir() and stale(d) for f in d.iterdir()
    ]
    remove_stale(files, out)


def _outputs_line(out: Path) -> str:
    """Everything the run wrote into ``out`` (its folders and files, the report included)."""
    names = {e.name + ("/" if e.is_dir() else "") for e in out.iterdir()}
    names |= {"report.html", "report_files/", "rig.png", "timings.json"}
    return ", ".join(sorted(n for n in names if not n.startswith(".")))


def worst_frames(people: list[PersonSequence], k: int) -> list[tuple[int, float, int]]:
    """The ``k`` run-frame indices of the highest reprojection error of any fitted body,
    worst first: (index, error in pixels, person id)."""
    worst: list[tuple[int, float, int]] = []
    if not people or k <= 0:
        return worst
    rep = np.stack([np.where(p.present, p.reprojection_px, np.nan) for p in people])
    rep = np.where(np.isfinite(rep), rep, -np.inf)
    per_frame = rep.max(0)
    for t in np.argsort(-per_frame, kind="stable")[:k]:
        if np.isfinite(per_frame[t]):
            worst.append((int(t), float(per_frame[t]), people[int(np.argmax(rep[:, t]))].id))
    return worst


def report_quality(cfg, cams, out: Path, people, frames, run_masks: RunMasks, measure):
    """The report's quality measures (``measure(masks_of)``, e.g.
    :func:`closecap.eval.quality.run_quality`) and its mask pictures
    (``report_files/mask_<view>.png``, the middle frame); with ``--write-masks`` every
    frame's masks go to ``masks/<view>/``. The masks are the run's (:class:`RunMasks`:
    those made ahead, :meth:`RunMasks.start_ahead`, are not made again)."""

    found = run_masks.get() if people else None
    notes, images, masks_of = [], [], None
    names = [c.name for c in cams]
    if found is not None:
        notes += [f"no masks for {v}: {why}" for v, why in found[0].refused.items()]
    if found is not None and found[0].usable:

        def masks_of(f):
            return run_masks.masks(f).views

        if cfg.silhouettes.write:
            for f in frames:
                write_masks(out / "masks", run_masks.masks(f), names)
        mid = run_masks.masks(frames[len(frames) // 2])
        (out / "report_files").mkdir(exist_ok=True)
        for name, m in zip(names, mid.views, strict=True):
            if m is not None:
                cv2.imwrite(str(out / "report_files" / f"mask_{name}.png"), m * 255)
                images.append((f"{name}, frame {mid.frame}", f"report_files/mask_{name}.png"))
    elif cfg.silhouettes.mode == "off":
        notes.append("silhouettes are off (--silhouettes off)")
    q = measure(masks_of)
    q["notes"] = notes
    return q, images


class ReportQuality:
    """The report's quality measures (:func:`report_quality`, the arguments of which it
    takes), made in a thread from :meth:`start` on, alongside the pictures (the silhouettes'
    rasterisation and the masks' decoding and segmentation are mostly NumPy, OpenCV and
    LiteRT, which release the interpreter lock), or here by :meth:`result`."""

    def __init__(self, cfg, cams, out: Path, people, frames, run_masks: RunMasks, measure):
        self._args = (cfg, cams, out, people, frames, run_masks, measure)
        self._future: Future | None = None
        self.seconds = 0.0  # how long the measures took, in whichever thread

    def _run(self):
        t0 = time.perf_counter()
        try:
            return report_quality(*self._args)
        finally:
            self.seconds = time.perf_counter() - t0

    def start(self) -> ReportQuality:
        if self._future is None and self._args[0].export.report:
            pool = ThreadPoolExecutor(1, thread_name_prefix="quality")
            self._future = pool.submit(self._run)
            pool.shutdown(wait=False)
        return self

    def result(self) -> tuple[dict, list[tuple[str, str]]]:
        """(measures, mask pictures) of :func:`report_quality`; waits for the thread."""
        return self._run() if self._future is None else self._future.result()

    def settle(self) -> None:
        """Wait for the thread, whatever it gives (the pictures failed: the run's masks are
        closed after this)."""
        if self._future is not None:
            with contextlib.suppress(BaseException):
                self._future.result()


def _height_text(model, p: PersonSequence, fit) -> str:
    """ "person 0: 1.62 m (given 1.62 m), max |beta| 1.3" for the report's summary."""
    given = fit.prior.person_height(p.id)
    note = f" (given {given:.2f} m)" if given is not None else ""
    big = float(np.abs(p.betas).max()) if len(p.betas) else 0.0
    return f"person {p.id}: {shape_height(model, p.betas):.2f} m{note}, max |beta| {big:.1f}"


def _skipped(notes: list[str], msg: str) -> bool:
    log.warning(msg)
    notes.append(msg)
    return False


def c3d_usable(notes: list[str]) -> bool:
    """Whether C3D files can be written (the c3d package is installed); if not, the reason
    is logged and added to ``notes`` (the report's)."""
    if c3d_available():
        return True
    return _skipped(
        notes, "c3d/ not written: the c3d package is missing (pip install 'closecap[export-c3d]')"
    )


def c3d_consecutive(frames: np.ndarray, notes: list[str]) -> bool:
    """Whether one C3D file can hold ``frames`` (run frame numbers): they must follow each
    other; if not, the reason is logged and added to ``notes``."""
    if len(frames) > 1 and not (np.diff(frames) == 1).all():
        return _skipped(notes, "c3d/ not written: the frames are not consecutive")
    return True


def _write_markers(out: Path, people, kps, fps: float, up, opts, result) -> list[str]:
    """``trc/person_<id>.trc`` and ``c3d/person_<id>.c3d`` of each person's keypoints over
    the frames from its first to its last (Y up, :func:`closecap.export.trc.trc_rotation`).
    Returns notes for the report (C3D skipped)."""
    notes: list[str] = []
    want_c3d = opts.c3d and bool(people) and c3d_usable(notes)
    R = trc_rotation(up)
    for p in people:
        idx = np.flatnonzero(p.present)
        if not len(idx):
            continue
        span = slice(idx[0], idx[-1] + 1)
        frames = np.asarray(p.frames)[span]
        if opts.trc:
            write_trc(out / "trc" / f"person_{p.id}.trc", frames, kps[p.id][span], fps, R)
            result.outputs["trc"] = str(out / "trc")
        if want_c3d:
            want_c3d = c3d_consecutive(frames, notes)
            if not want_c3d:
                continue
            write_c3d(out / "c3d" / f"person_{p.id}.c3d", frames, kps[p.id][span], fps, R)
            result.outputs["c3d"] = str(out / "c3d")
    return notes


def _viewer_scene(
    glb: bytes | Path,
    fps: float,
    frames: int,
    cams: Sequence[Camera],
    W: np.ndarray,
    extent: tuple[np.ndarray, float, float],
) -> ViewerScene:
    """The report's 3D viewer; extent: :func:`scene_extent` of the keypoints."""
    centre, spread, floor = extent
    cameras = [
        {"name": c.name, "center": (W @ c.center).tolist(), "R": (np.asarray(c.R) @ W.T).tolist()}
        for c in cams
    ]
    return ViewerScene(
        glb=glb,
        fps=fps,
        frames=frames,
        cameras=cameras,
        centre=tuple((W @ centre).tolist()),
        radius=max(2.0, 1.5 * spread),
        floor=floor,
    )


def write_meshes(
    out: Path, model: BodyModel, people: list[PersonSequence], frames: range, fmt: str
) -> None:
    """``meshes/person_<id>/<frame>.<fmt>`` of every present frame of ``frames`` (the
    people's colours follow their order in ``people``)."""
    for i, p in enumerate(people):
        for sl in blocks(p.present):
            verts = model.forward(
                p.poses[sl], np.repeat(p.betas[None], len(sl), 0), p.Rh[sl], p.Th[sl]
            ).vertices
            assert verts is not None  # forward(vertices=True)
            for t, v in zip(sl, verts, strict=True):
                path = out / "meshes" / f"person_{p.id}" / f"{frames[t]:06d}.{fmt}"
                if fmt == "obj":
                    write_obj(path, v, model.faces)
                else:
                    r, g, b = (int(255 * c) for c in person_color(i))
                    write_ply(path, v, model.faces, (r, g, b))
