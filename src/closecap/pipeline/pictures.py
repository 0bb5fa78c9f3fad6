"""Pictures of a fitted run: mesh overlays on the camera images, scene renders, the top view.

Each frame's images are decoded once (a thread decodes and shrinks the next frame's while
the current one is drawn), its meshes are computed and uploaded once for all views, each view
is drawn over the part of the image its people can cover at the size written, and the videos
are encoded by ffmpeg threads (:class:`~closecap.viz.video.VideoWriter`) meanwhile.
"""

from __future__ import annotations

import logging
from collections.abc import Generator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from closecap.body import BodyModel
from closecap.cameras import Camera
from closecap.io.atomic import atomic_write_bytes
from closecap.io.frames import MultiViewReader, open_views
from closecap.io.naming import path_component
from closecap.io.progress import progress_bar
from closecap.pipeline.sequence import PersonSequence
from closecap.runtime import one_blas_thread
from closecap.viz.colors import person_color
from closecap.viz.render import MeshItem, MeshRenderer, composite_layer, look_at_camera
from closecap.viz.video import VideoWriter

log = logging.getLogger(__name__)

# x264 preset of the overlay videos: at the same quality setting (crf 23) "ultrafast" takes
# a third of "veryfast"'s CPU time for files about 3.5 times larger
VIDEO_PRESET = "ultrafast"


def frame_meshes(model: BodyModel, people: list[PersonSequence], t: int) -> list[MeshItem]:
    """World-space meshes of the people present at run-frame index ``t``."""
    here = [(i, p) for i, p in enumerate(people) if p.present[t]]
    if not here:
        return []
    out = model.forward(
        np.stack([p.poses[t] for _, p in here]),
        np.stack([p.betas for _, p in here]),
        np.stack([p.Rh[t] for _, p in here]),
        np.stack([p.Th[t] for _, p in here]),
    )
    assert out.vertices is not None  # forward(vertices=True)
    return [
        MeshItem(v, model.faces, person_color(i))
        for (i, _), v in zip(here, out.vertices, strict=True)
    ]


def shrink(image: np.ndarray, scale: float) -> np.ndarray:
    """``image`` resized by ``scale`` (cv2's INTER_AREA pixels: each output pixel the mean of
    the input pixels it covers). A halving is done by INTER_LINEAR_EXACT, which gives the
    same pixels (the rounded mean of 2 x 2) in less time."""
    if scale == 0.5:
        return cv2.resize(image, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_LINEAR_EXACT)
    return cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)


def write_jpeg(path: Path, image: np.ndarray, quality: int = 88) -> None:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if ok:
        atomic_write_bytes(path, buf.tobytes())


def write_png(path: Path, image: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", image)
    if ok:
        atomic_write_bytes(path, buf.tobytes())


def _label(img: np.ndarray, text: str) -> None:
    cv2.putText(img, text, (12, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 0, 0), 4, cv2.LINE_AA)
    cv2.putText(img, text, (12, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2, cv2.LINE_AA)


def write_overlays(
    out: Path,
    cams: Sequence[Camera],
    view_paths: list[Path],
    model: BodyModel,
    people: list[PersonSequence],
    frames: range,
    mode: str,
    scale: float,
    per_view: int,
    renderer: MeshRenderer,
    progress: bool = True,
    at: list[int] | None = None,
) -> tuple[list[tuple[str, str]], list[tuple[str, str]]]:
    """Meshes drawn over the camera images with correct occlusion (the paper's Fig. 8).

    mode "thumbs": ``per_view`` frames per view; "all": every frame, plus one video per view
    (``overlays/<view>.mp4``). at: the run-frame indices of the thumbnails (e.g. the worst
    fitted frames) instead of ``per_view`` frames spread over the run.
    Returns (thumbnails, videos) as (caption, path relative to out).
    """

    T = len(frames)
    present_any: np.ndarray = (
        np.flatnonzero(np.any([p.present for p in people], axis=0)) if people else np.zeros(0, int)
    )
    if len(present_any) == 0:
        return [], []
    if mode == "all":
        chosen = list(range(T))
    else:
        k = min(per_view, len(present_any))
        chosen = sorted(
            {int(present_any[round(i)]) for i in np.linspace(0, len(present_any) - 1, k)}
        )
    thumbs_at = set(
        chosen
        if mode != "all"
        else [
            int(present_any[round(i)])
            for i in np.linspace(0, len(present_any) - 1, min(per_view, T))
        ]
    )
    if at:
        thumbs_at = {int(t) for t in at}
        chosen = list(range(T)) if mode == "all" else sorted(thumbs_at)
    thumbs: list[tuple[str, str]] = []
    videos: list[tuple[str, str]] = []
    names = [path_component(c.name) for c in cams]  # they become overlay file names
    # small matrix products throughout: OpenBLAS's threads would only cost CPU time here
    with one_blas_thread(), open_views(view_paths, names, allow_truncate=True) as reader:
        fps = reader.fps or 30.0
        writers: dict[str, VideoWriter] = {}
        last: dict[str, np.ndarray] = {}
        bar = progress_bar(len(chosen), "overlays", progress)
        ahead = _frames_ahead(reader, model, people, frames, chosen, scale)
        try:
            for t, (images, meshes) in zip(chosen, ahead, strict=True):
                renderer.load(meshes)  # once for all views
                for cam, small in zip(cams, images, strict=True):
                    if small is None:
                        # A missing image (view ended early, undecodable frame): the video
                        # repeats the view's last frame so all views keep the same timing.
                        if mode == "all" and cam.name in writers:
                            writers[cam.name].write(last[cam.name])
                        continue
                    layer = renderer.layer(cam, scale=scale) if meshes else None
                    if layer is not None:
                        composite_layer(small, layer)
                    _label(small, f"{cam.name}  frame {frames[t]}")
                    if t in thumbs_at:
                        rel = f"overlays/{cam.name}/{frames[t]:06d}.jpg"
                        write_jpeg(out / rel, small)
                        thumbs.append((f"{cam.name}, frame {frames[t]}", rel))
                    if mode == "all":
                        w = writers.get(cam.name)
                        if w is None:
                            w = writers[cam.name] = VideoWriter(
                                out / "overlays" / f"{cam.name}.mp4", fps, preset=VIDEO_PRESET
                            )
                        w.write(small)
                        last[cam.name] = small
                bar.update(1)
        except BaseException:
            for w in writers.values():  # no half-written videos left behind
                w.abort()
            raise
        finally:
            ahead.close()  # waits for the thread
            bar.close()
        for name, w in writers.items():
            if w.close() is not None:  # H.264 via imageio-ffmpeg, else mp4v (warned)
                videos.append((name, f"overlays/{name}.mp4"))
    thumbs.sort(key=lambda x: x[1])
    return thumbs, videos


Prepared = tuple[list[np.ndarray | None], list[MeshItem]]  # a frame's images and meshes


def _frames_ahead(
    reader: MultiViewReader,
    model: BodyModel,
    people: list[PersonSequence],
    frames: range,
    at: list[int],
    scale: float,
) -> Generator[Prepared, None, None]:
    """For each run-frame index in ``at``: every view's image, decoded once and resized by
    ``scale`` (None for a missing image), and the people's meshes. A thread prepares the next
    frame's while this one is drawn (decoding and NumPy release the interpreter lock)."""

    def prepare(t: int) -> Prepared:
        images = reader[frames[t]]
        small = [None if img is None else shrink(img, scale) for img in images]
        return small, frame_meshes(model, people, t)

    if not at:
        return
    with ThreadPoolExecutor(1, thread_name_prefix="frames") as pool:
        ahead: Future[Prepared] = pool.submit(prepare, at[0])
        for k in range(len(at)):
            ready = ahead.result()
            if k + 1 < len(at):
                ahead = pool.submit(prepare, at[k + 1])
            yield ready


def write_renders(
    out: Path,
    model: BodyModel,
    people: list[PersonSequence],
    up: np.ndarray,
    renderer: MeshRenderer,
    views: int = 4,
    size: tuple[int, int] = (640, 480),
    frames: range | None = None,
) -> list[tuple[str, str]]:
    """The scene at a few moments from ``views`` virtual cameras around it (the paper's Fig. 1).
    frames: the run's frame numbers (files and labels carry them; None: 0, 1, ...)."""
    present_any: np.ndarray = (
        np.flatnonzero(np.any([p.present for p in people], axis=0)) if people else np.zeros(0, int)
    )
    if len(present_any) == 0:
        return []
    moments = sorted({int(present_any[round(i)]) for i in np.linspace(0, len(present_any) - 1, 3)})
    up = np.asarray(up, float) / np.linalg.norm(up)
    side = np.eye(3)[int(np.argmin(np.abs(up)))]
    side = side - up * (side @ up)
    side /= np.linalg.norm(side)
    other = np.cross(up, side)
    out_list = []
    with one_blas_thread():  # small matrix products (see write_overlays)
        for t in moments:
            meshes = frame_meshes(model, people, t)
            if not meshes:
                continue
            allv = np.concatenate([m.vertices for m in meshes])
            centre = allv.mean(0)
            radius = float(np.linalg.norm(allv - centre, axis=1).max())
            renderer.load(meshes)  # once for all viewpoints
            tiles = []
            for k in range(views):
                a = 2 * np.pi * k / views + np.pi / 4
                eye = centre + (np.cos(a) * side + np.sin(a) * other) * radius * 3.2 + up * radius
                cam = look_at_camera(f"render{k}", eye, centre, up, *size)
                bg = np.full((size[1], size[0], 3), 40, np.uint8)
                layer = renderer.layer(cam)
                if layer is not None:
                    composite_layer(bg, layer, opacity=1.0)
                tiles.append(bg)
            grid = (
                np.concatenate(
                    [
                        np.concatenate(tiles[: views // 2], 1),
                        np.concatenate(tiles[views // 2 :], 1),
                    ],
                    0,
                )
                if views >= 4
                else np.concatenate(tiles, 1)
            )
            f = t if frames is None else frames[t]
            _label(grid, f"frame {f}")
            rel = f"renders/frame_{f:06d}.png"
            write_png(out / rel, grid)
            out_list.append((f"{views} viewpoints, frame {f}", rel))
    return out_list
