"""A Rerun recording (``.rrd``) of a run: cameras, images, 2D keypoints, 3D skeletons and meshes.

Open it with the Rerun viewer (``pip install rerun-sdk``, then ``rerun FILE.rrd``). Entities:

* ``world``: the calibration's world frame (metres), marked Z up or Y up when the rig's up
  axis is one of those;
* ``world/cameras/<view>``: each camera's pose (its centre and the camera-to-world rotation)
  and, under ``.../image``, its pinhole (K, image size, OpenCV axes: x right, y down, z
  forward), the view's video frames (H.264/AV1 ``.mp4`` as a video asset; image folders as
  encoded images) and the 2D keypoints of that frame coloured by person (grey: nobody's);
* ``world/people/<id>/skeleton`` and ``.../mesh``: the fitted COCO23 skeleton and body mesh.

Time is the ``frame`` timeline (the run's frame numbers) and ``time`` (seconds at the run's
frame rate). Colours are the run's person colours (:mod:`closecap.viz.colors`). 2D keypoints
are in the distorted image's pixels, as detected; the Rerun pinhole has no lens distortion,
so 3D points seen through it are drawn without it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from closecap.cameras import Camera
from closecap.errors import InputError
from closecap.keypoints import COCO23_LIMBS
from closecap.types import FrameDetections
from closecap.viz.colors import UNASSIGNED_BGR, person_color

_VIDEO_SUFFIXES = {".mp4", ".mov", ".m4v"}
_GREY = tuple(c / 255 for c in UNASSIGNED_BGR[::-1])


def rerun_available() -> bool:
    """Whether the optional ``rerun-sdk`` package can be imported."""
    try:
        # Optional extra (closecap[rerun]): only runs asked for a recording need it.
        import rerun  # noqa: F401
    except ImportError:
        return False
    return True


@dataclass(frozen=True)
class RecordingPerson:
    """One fitted person: frames (T,) run frame numbers, keypoints (T, 23, 3) world metres
    (NaN where absent) and, optionally, ``vertices(t)`` giving the mesh (V, 3) of row ``t``
    or None where absent."""

    id: int
    frames: np.ndarray
    keypoints: np.ndarray
    vertices: Callable[[int], np.ndarray | None] | None = None


def _rgb(color: Sequence[float]) -> list[int]:
    return [round(255 * c) for c in color]


def _limb_strips(kp: np.ndarray, ok: np.ndarray) -> list[np.ndarray]:
    return [kp[[a, b]] for a, b in COCO23_LIMBS if ok[a] and ok[b]]


def write_recording(
    path: Path,
    cams: Sequence[Camera],
    frames: Sequence[int],
    fps: float,
    people: Sequence[RecordingPerson],
    faces: np.ndarray | None,
    detections: Callable[[int], FrameDetections | None],
    owners: Callable[[int], Mapping[str, Mapping[int, int]]],
    media: Mapping[str, Path | Sequence[Path]],
    up: Iterable[float] | None = None,
    min_conf: float = 0.1,
) -> Path:
    """Write the recording to ``path`` (``.rrd``) and return it.

    cams: the run's cameras (pixels of the images the run read); frames: the run's frame
    numbers; fps: frames per second; people: the fitted people (colour = position in id
    order); faces: (F, 3) mesh triangles or None for skeletons only; detections(f): the 2D
    people of frame ``f`` per view, or None; owners(f): per view, detection index -> person
    id for frame ``f``; media: per view, a video file or the list of image files indexed by
    frame number; up: the world's up axis (3,); min_conf: keypoints below it are not drawn.
    """
    # Optional extra (closecap[rerun]): imported only when a recording is asked for.
    import rerun as rr

    rec = rr.RecordingStream("closecap")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{path.name}")
    rec.save(str(tmp))
    up_axis = None if up is None else np.asarray(list(up), float)
    if up_axis is not None and np.allclose(np.abs(up_axis), [0, 0, 1]):
        coords = (
            rr.ViewCoordinates.RIGHT_HAND_Z_UP
            if up_axis[2] > 0
            else rr.ViewCoordinates.RIGHT_HAND_Z_DOWN
        )
        rec.log("world", coords, static=True)
    elif up_axis is not None and np.allclose(np.abs(up_axis), [0, 1, 0]):
        coords = (
            rr.ViewCoordinates.RIGHT_HAND_Y_UP
            if up_axis[1] > 0
            else rr.ViewCoordinates.RIGHT_HAND_Y_DOWN
        )
        rec.log("world", coords, static=True)
    order = {p.id: i for i, p in enumerate(sorted(people, key=lambda p: p.id))}
    videos: dict[str, np.ndarray] = {}
    for cam in cams:
        base = f"world/cameras/{cam.name}"
        R = np.asarray(cam.R, float)
        centre = -R.T @ np.asarray(cam.t, float).reshape(3)
        rec.log(base, rr.Transform3D(translation=centre, mat3x3=R.T), static=True)
        rec.log(
            f"{base}/image",
            rr.Pinhole(
                image_from_camera=np.asarray(cam.K, float),
                resolution=[cam.width, cam.height],
                camera_xyz=rr.ViewCoordinates.RDF,
            ),
            static=True,
        )
        src = media.get(cam.name)
        if isinstance(src, Path) and src.suffix.lower() in _VIDEO_SUFFIXES:
            asset = rr.AssetVideo(path=src)
            rec.log(f"{base}/image/video", asset, static=True)
            videos[cam.name] = asset.read_frame_timestamps_nanos()
    for pid in order:
        color = _rgb(person_color(order[pid]))
        if faces is not None:
            rec.log(
                f"world/people/{pid}/mesh",
                rr.Mesh3D.from_fields(
                    triangle_indices=np.asarray(faces, np.uint32), albedo_factor=color
                ),
                static=True,
            )
    rows = {p.id: {int(f): t for t, f in enumerate(p.frames)} for p in people}
    for f in frames:
        rec.set_time("frame", sequence=int(f))
        rec.set_time("time", duration=float(f) / fps)
        for cam in cams:
            base = f"world/cameras/{cam.name}/image"
            src = media.get(cam.name)
            if cam.name in videos:
                stamps = videos[cam.name]
                if 0 <= f < len(stamps):
                    rec.log(
                        f"{base}/video",
                        rr.VideoFrameReference(nanoseconds=int(stamps[f])),
                    )
            elif (
                isinstance(src, Sequence) and not isinstance(src, (str, Path)) and 0 <= f < len(src)
            ):
                rec.log(f"{base}/picture", rr.EncodedImage(path=src[f]))
        dets = detections(int(f))
        own = owners(int(f))
        if dets is not None:
            for cam, people2d in zip(cams, dets.views, strict=False):
                mine = own.get(cam.name, {})
                strips: list[np.ndarray] = []
                colors: list[list[int]] = []
                points: list[np.ndarray] = []
                pcolors: list[list[int]] = []
                for j, person in enumerate(people2d):
                    kp = np.asarray(person.keypoints, float)
                    ok = np.isfinite(kp).all(1) & (kp[:, 2] >= min_conf)
                    pid = mine.get(j)
                    color = _rgb(person_color(order[pid])) if pid in order else _rgb(_GREY)
                    limbs = _limb_strips(kp[:, :2], ok)
                    strips += limbs
                    colors += [color] * len(limbs)
                    points.append(kp[ok, :2])
                    pcolors += [color] * int(ok.sum())
                base = f"world/cameras/{cam.name}/image/keypoints"
                if points:
                    rec.log(
                        f"{base}/joints",
                        rr.Points2D(np.concatenate(points), colors=pcolors, radii=-3.0),
                    )
                    rec.log(f"{base}/limbs", rr.LineStrips2D(strips, colors=colors, radii=-1.5))
                else:
                    rec.log(base, rr.Clear(recursive=True))
        for p in people:
            t = rows[p.id].get(int(f))
            base = f"world/people/{p.id}"
            kp = None if t is None else p.keypoints[t]
            if kp is None or not np.isfinite(kp).any():
                rec.log(base, rr.Clear(recursive=True))
                continue
            color = _rgb(person_color(order[p.id]))
            ok = np.isfinite(kp).all(1)
            rec.log(f"{base}/skeleton/joints", rr.Points3D(kp[ok], colors=color, radii=0.02))
            rec.log(
                f"{base}/skeleton/limbs",
                rr.LineStrips3D(_limb_strips(kp, ok), colors=color, radii=0.008),
            )
            if p.vertices is not None and faces is not None:
                verts = p.vertices(t)  # type: ignore[arg-type]
                if verts is not None:
                    rec.log(
                        f"{base}/mesh",
                        rr.Mesh3D.from_fields(vertex_positions=np.asarray(verts, np.float32)),
                    )
    rec.flush()
    rec.disconnect()
    tmp.replace(path)
    return path


def check_rerun_path(path: Path) -> None:
    """Refuse a recording path that is not a ``.rrd`` file, or rerun-sdk missing, before a run."""
    if not rerun_available():
        raise InputError(
            "a Rerun recording needs the rerun-sdk package",
            path=path,
            fix="pip install 'closecap[rerun]'",
        )
    if path.suffix.lower() != ".rrd":
        raise InputError(
            "a Rerun recording is a .rrd file", path=path, fix="give --rerun a path ending in .rrd"
        )
    if path.exists() and path.is_dir():
        raise InputError("is a folder", path=path, fix="give --rerun a file path ending in .rrd")
