"""Synthetic close-interaction scenes: ground-truth bodies, virtual rigs, detector-like 2D.

A :class:`Scene` is P people (body-model parameters over F frames, one shape each)
seen by a camera rig. :func:`render_detections` turns it into what a 2D detector
would give (occlusion by both bodies from z-buffers, the noise model of
:mod:`closecap.eval.noise`), frame by frame, deterministic given a seed: the noise of
frame f in camera c is drawn from ``default_rng((seed, f, c))``, so a subset of the
rig sees exactly the detections the full rig sees in those cameras.

Scene sources:

* :func:`salsa_scene`: CMU salsa pairs (subjects 60/61), two people with real contact,
  via ``closecap.mocap.load_salsa_pair`` (retargeted, cached).
* :func:`pair_scene`: two single-person clips placed face to face at a chosen distance
  (0.5 m hugging, 1.0 m fighting), via ``closecap.mocap.load_clip_motion``.
* :func:`procedural_scene`: smooth random joint motion of two people circling each
  other at close range; needs no data (tests, and the bench before mocap exists).

:func:`write_scene` writes OpenPose JSON per view, the calibration (EasyMocap) and
``gt.npz`` (see ``docs/evaluation.md``).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from closecap import mocap
from closecap.calib import write_calibration
from closecap.cameras import Camera, project
from closecap.errors import CloseCapError
from closecap.eval.markers import body_frame
from closecap.eval.noise import NoiseConfig, view_detections
from closecap.eval.occlusion import OUTSIDE, depth_buffers, keypoint_visibility
from closecap.fit.contact import has_surface
from closecap.fit.contact_resolve import separate_motion
from closecap.io import atomic_write_npz, write_openpose_frame
from closecap.io.naming import path_component
from closecap.io.openpose import openpose_name
from closecap.types import FrameDetections

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PersonMotion:
    """One person's parameters: poses (F, J*3), betas (nb,), Rh (F, 3), Th (F, 3) metres."""

    poses: np.ndarray
    betas: np.ndarray
    Rh: np.ndarray
    Th: np.ndarray

    @property
    def num_frames(self) -> int:
        return int(self.poses.shape[0])

    def window(self, start: int, frames: int, step: int = 1) -> PersonMotion:
        sl = slice(start, start + frames * step, step)
        return PersonMotion(self.poses[sl], self.betas, self.Rh[sl], self.Th[sl])


@dataclass(frozen=True)
class Scene:
    """Ground truth of a synthetic scene.

    cams: the rig (V cameras). model: the body model (or None for skeleton-only scenes).
    people: P motions (model scenes) or empty. keypoints3d: (F, P, 23, 3) metres, NaN
    where a joint has no truth. fps: frames per second.
    """

    name: str
    cams: tuple[Camera, ...]
    keypoints3d: np.ndarray
    fps: float
    model: object | None = None
    people: tuple[PersonMotion, ...] = ()
    meta: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.keypoints3d.shape[0])

    @property
    def num_people(self) -> int:
        return int(self.keypoints3d.shape[1])

    def vertices(self, frame: int) -> list[np.ndarray]:
        """True meshes of frame f: P arrays (V, 3) (empty list for skeleton scenes)."""
        if self.model is None:
            return []
        out = []
        for p in self.people:
            o = self.model.forward(
                p.poses[frame][None], p.betas[None], p.Rh[frame][None], p.Th[frame][None]
            )
            out.append(o.vertices[0])
        return out

    def with_cams(self, cams: Sequence[Camera]) -> Scene:
        return Scene(
            self.name,
            tuple(cams),
            self.keypoints3d,
            self.fps,
            self.model,
            self.people,
            dict(self.meta),
        )


@dataclass(frozen=True)
class SynthDetections:
    """Detections of a scene: frames[f] (one ``FrameDetections``), view_ids[f][v] the true
    person of each listed detection (-1 = false positive), visibility (F, V, P, K) codes."""

    frames: tuple[FrameDetections, ...]
    view_ids: tuple[tuple[np.ndarray, ...], ...]
    visibility: np.ndarray


# ----------------------------------------------------------------------------- motions


def keypoints_of(model, motion: PersonMotion, batch: int = 256) -> np.ndarray:
    """COCO23 keypoints (F, 23, 3) of a motion (fast keypoint path, no mesh)."""
    out = []
    for s in range(0, motion.num_frames, batch):
        sl = slice(s, s + batch)
        n = len(motion.poses[sl])
        o = model.forward(
            motion.poses[sl],
            np.repeat(motion.betas[None], n, 0),
            motion.Rh[sl],
            motion.Th[sl],
            vertices=False,
        )
        out.append(o.keypoints)
    return np.concatenate(out)


def transform_motion(motion: PersonMotion, R: np.ndarray, s: np.ndarray) -> PersonMotion:
    """Move a motion rigidly in the world: every point X becomes ``R @ X + s``.

    Uses the model convention ``X = R(Rh) @ X_local + Th`` (docs/body_models.md).
    """
    rot = Rotation.from_matrix(R) * Rotation.from_rotvec(motion.Rh)
    return PersonMotion(motion.poses, motion.betas, rot.as_rotvec(), motion.Th @ R.T + s)


def face_to_face(
    model, a: PersonMotion, b: PersonMotion, distance: float
) -> tuple[PersonMotion, PersonMotion]:
    """Place two motions so that at frame 0 their pelvises are ``distance`` m apart on the
    X axis, facing each other, standing on z = 0 (the floor at their lowest foot)."""
    out = []
    for m, x, facing in ((a, -distance / 2, 1.0), (b, distance / 2, -1.0)):
        kp = keypoints_of(model, m.window(0, 1))[0]
        f = body_frame(kp)[0]
        yaw = np.arctan2(0.0, facing) - np.arctan2(f[1], f[0])
        R = Rotation.from_rotvec([0, 0, yaw]).as_matrix()
        hip = 0.5 * (kp[11] + kp[12]) @ R.T
        moved = transform_motion(m, R, np.array([x - hip[0], -hip[1], 0.0]))
        allkp = keypoints_of(model, moved)
        floor = np.nanmin(allkp[:, 15:, 2])
        out.append(transform_motion(moved, np.eye(3), np.array([0, 0, -floor])))
    return out[0], out[1]


def procedural_motion(
    model, frames: int, fps: float, rng: np.random.Generator, amplitude: float = 0.3
) -> PersonMotion:
    """Smooth random joint rotations (sums of sinusoids, 0.2-1.2 Hz, ``amplitude`` rad),
    root rotation zero, a random shape; stands at the origin (move it afterwards)."""
    nj = model.num_joints
    t = np.arange(frames) / fps
    poses = np.zeros((frames, nj * 3))
    for c in range(3, nj * 3):
        for _ in range(2):
            f = rng.uniform(0.2, 1.2)
            poses[:, c] += (
                amplitude
                / 2
                * rng.uniform(0.3, 1.0)
                * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
            )
    betas = np.clip(rng.normal(0, 0.5, model.num_betas), -1.5, 1.5)
    return PersonMotion(poses, betas, np.zeros((frames, 3)), np.zeros((frames, 3)))


def procedural_scene(
    model,
    cams: Sequence[Camera],
    frames: int = 30,
    fps: float = 30.0,
    seed: int = 0,
    distance: float = 0.7,
    orbit_deg_per_s: float = 20.0,
) -> Scene:
    """Two procedurally moving people face to face ``distance`` m apart, slowly orbiting
    their midpoint (so every camera sees front, side and back) and swaying by +-10 cm."""
    rng = np.random.default_rng(seed)
    a = procedural_motion(model, frames, fps, rng)
    b = procedural_motion(model, frames, fps, rng)
    a, b = face_to_face(model, a, b, distance)
    people = []
    t = np.arange(frames) / fps
    phase = rng.uniform(0, 2 * np.pi)
    for m in (a, b):
        Rh, Th = np.array(m.Rh), np.array(m.Th)
        for i, ti in enumerate(t):
            ang = np.radians(orbit_deg_per_s) * ti
            R = Rotation.from_rotvec([0, 0, ang]).as_matrix()
            sway = 0.1 * np.sin(2 * np.pi * 0.3 * ti + phase)  # the couple sways together
            one = transform_motion(
                PersonMotion(m.poses[i : i + 1], m.betas, Rh[i : i + 1], Th[i : i + 1]),
                R,
                np.array([sway, 0.0, 0.0]) @ R.T,
            )
            Rh[i], Th[i] = one.Rh[0], one.Th[0]
        people.append(PersonMotion(m.poses, m.betas, Rh, Th))
    return scene_from_people(
        "procedural", model, cams, people, fps, meta={"seed": seed, "distance": distance}
    )


GT_CONTACT_VERSION = 1  # bump when the ground-truth separation changes


def scene_from_people(
    name: str,
    model,
    cams: Sequence[Camera],
    people: Sequence[PersonMotion],
    fps: float,
    meta: dict | None = None,
    separate: bool = True,
) -> Scene:
    """A scene from body-model motions (all with the same frame count).

    separate: make the ground truth physically valid: where two bodies interpenetrate
    (mocap retargeted onto a thicker body puts hands inside the partner), their poses
    are corrected by :func:`closecap.fit.contact_resolve.separate_motion` (keypoints and
    joint angles kept close, surface pushed out). Models without a mesh are left as they
    are. ``meta["gt_contact"]`` records the version and how much the truth moved.
    """
    people = list(people)
    meta = dict(meta or {})
    if separate and len(people) >= 2 and _has_surface(model):
        people, meta["gt_contact"] = _separate(model, people)
    kp = np.stack([keypoints_of(model, p) for p in people], axis=1)
    return Scene(name, tuple(cams), kp, float(fps), model, tuple(people), meta)


def _has_surface(model) -> bool:
    return model is not None and has_surface(model)


def _separate(model, people: list[PersonMotion]) -> tuple[list[PersonMotion], dict]:
    n = min(p.num_frames for p in people)
    people = [p.window(0, n) for p in people]
    poses, Rh, Th, res = separate_motion(
        model,
        np.stack([p.poses for p in people]),
        np.stack([p.betas for p in people]),
        np.stack([p.Rh for p in people]),
        np.stack([p.Th for p in people]),
    )
    km = np.stack([r.keypoint_motion for r in res]) if res else np.zeros((0, 1, 1))
    info = {
        "version": GT_CONTACT_VERSION,
        "frames_changed": int(sum(r.iterations > 0 for r in res)),
        "proxy_depth_before_mm": round(1e3 * max((r.depth_before for r in res), default=0), 1),
        "proxy_depth_after_mm": round(1e3 * max((r.depth_after for r in res), default=0), 1),
        "keypoint_motion_mean_mm": round(1e3 * float(km.mean()), 2) if km.size else 0.0,
        "keypoint_motion_max_mm": round(1e3 * float(km.max()), 1) if km.size else 0.0,
    }
    out = [PersonMotion(poses[i], p.betas, Rh[i], Th[i]) for i, p in enumerate(people)]
    return out, info


def _mocap_api(name: str):
    fn = getattr(mocap, name, None)
    if fn is None:
        raise CloseCapError(
            f"closecap.mocap.{name} is not available in this installation",
            fix="use --scene procedural",
        )
    return fn


def _cache(cache_dir: str | Path | None) -> Path:
    """The retargeting cache: ``cache_dir`` or ``~/.cache/closecap/retarget``."""
    return (
        Path(cache_dir)
        if cache_dir is not None
        else (Path.home() / ".cache" / "closecap" / "retarget")
    )


def _motion(bm) -> PersonMotion:
    return PersonMotion(
        np.asarray(bm.poses, float),
        np.asarray(bm.betas, float),
        np.asarray(bm.Rh, float),
        np.asarray(bm.Th, float),
    )


def _centre_on_origin(model, people: list[PersonMotion]) -> list[PersonMotion]:
    kp = np.stack([keypoints_of(model, p.window(0, 1))[0] for p in people])
    mid = 0.5 * (kp[:, 11] + kp[:, 12]).mean(0)
    return [transform_motion(p, np.eye(3), np.array([-mid[0], -mid[1], 0.0])) for p in people]


def closest_window(model, a: PersonMotion, b: PersonMotion, frames: int) -> int:
    """Start of the ``frames``-long window with the smallest mean pelvis distance."""
    n = min(a.num_frames, b.num_frames)
    if n <= frames:
        return 0
    ka, kb = keypoints_of(model, a.window(0, n)), keypoints_of(model, b.window(0, n))
    d = np.linalg.norm(0.5 * (ka[:, 11] + ka[:, 12] - kb[:, 11] - kb[:, 12]), axis=-1)
    mean = np.convolve(d, np.ones(frames) / frames, mode="valid")
    return int(np.argmin(mean))


def salsa_scene(
    model,
    cams: Sequence[Camera],
    trial: str = "01",
    frames: int = 60,
    start: int | None = None,
    step: int = 4,
    data_root: str | Path = "../shared/data",
    cache_dir: str | Path | None = None,
    separate: bool = True,
) -> Scene:
    """CMU salsa pair ``trial`` (60 lead, 61 follow): every ``step``-th frame of the 120 fps
    capture (the whole trial is retargeted once and cached), ``frames`` frames from
    ``start`` (in subsampled frames; None = the window where the dancers are closest),
    centred on the origin (mean pelvis at frame 0). separate: see :func:`scene_from_people`
    (the cache holds the retargeted motion; the separation runs on every build)."""
    lead, follow = _mocap_api("load_salsa_pair")(
        int(trial), data_root, model, _cache(cache_dir), step=step
    )
    lead_m, follow_m = _motion(lead), _motion(follow)
    if start is None:
        start = closest_window(model, lead_m, follow_m, frames)
    people = [lead_m.window(start, frames), follow_m.window(start, frames)]
    people = _centre_on_origin(model, people)
    return scene_from_people(
        f"salsa{int(trial):02d}",
        model,
        cams,
        people,
        lead.fps,
        meta={"trial": trial, "start": start, "step": step},
        separate=separate,
    )


def pair_scene(
    model,
    cams: Sequence[Camera],
    clip_a: str | Path,
    clip_b: str | Path,
    distance: float = 0.8,
    frames: int = 60,
    start: int = 0,
    step: int = 4,
    cache_dir: str | Path | None = None,
    separate: bool = True,
) -> Scene:
    """Two single-person clips face to face ``distance`` m apart (0.5 hugging, 1.0 fighting);
    separate: see :func:`scene_from_people`."""
    load = _mocap_api("load_clip_motion")
    ma = load(clip_a, model, cache_dir=_cache(cache_dir), step=step)
    mb = load(clip_b, model, cache_dir=_cache(cache_dir), step=step)
    a = _motion(ma).window(start, frames)
    b = _motion(mb).window(start, frames)
    n = min(a.num_frames, b.num_frames)
    a, b = a.window(0, n), b.window(0, n)
    a, b = face_to_face(model, a, b, distance)
    return scene_from_people(
        f"pair_{Path(clip_a).stem}_{Path(clip_b).stem}",
        model,
        cams,
        [a, b],
        ma.fps,
        meta={"distance": distance},
        separate=separate,
    )


# ----------------------------------------------------------------------------- 2D


def render_detections(
    scene: Scene,
    noise: NoiseConfig | None = None,
    seed: int = 0,
    occlusion_scale: float = 0.25,
    camera_index: Sequence[int] | None = None,
    visibility_fn=None,
    time_shift: Sequence[float] | None = None,
) -> SynthDetections:
    """Detector-like 2D of every frame and view (see the module docstring).

    camera_index: the index of each of ``scene.cams`` in the full rig (seeds the noise;
    default 0..V-1). visibility_fn(cam, keypoints (P, K, 3), frame) -> (P, K) codes
    replaces the mesh z-buffer (skeleton-only scenes); without a model and without it,
    every keypoint inside the image is visible.
    time_shift: per view, frames: frame ``f`` of view ``v`` shows the scene at time
    ``f - time_shift[v]`` (the ``offsets.json`` convention of ``closecap sync``), its 3D
    keypoints interpolated linearly between the scene's frames (occlusion from the nearest
    frame's meshes); an instant outside the scene gives no detections. Default: all 0.
    """
    noise = noise or NoiseConfig()
    cams = scene.cams
    idx = list(range(len(cams))) if camera_index is None else list(camera_index)
    F, P = scene.num_frames, scene.num_people
    vis_all = np.zeros((F, len(cams), P, scene.keypoints3d.shape[2]), np.int8)
    frames, view_ids = [], []
    faces = getattr(scene.model, "faces", None)
    shifts = np.zeros(len(cams)) if time_shift is None else np.asarray(time_shift, float)
    if shifts.shape != (len(cams),):
        raise ValueError(f"time_shift needs one value per view ({len(cams)})")
    for f in range(F):
        kp_f = scene.keypoints3d[f]
        with_mesh = visibility_fn is None and scene.model is not None
        verts_f = scene.vertices(f) if with_mesh else []
        views, ids_f = [], []
        for v, cam in enumerate(cams):
            kp, verts = kp_f, verts_f
            if shifts[v] != 0.0:
                kp, near = _shifted_keypoints(scene.keypoints3d, f - shifts[v])
                verts = scene.vertices(near) if with_mesh else []
            if visibility_fn is not None:
                vis = np.asarray(visibility_fn(cam, kp, f), dtype=np.int8)
            elif verts:
                buf = depth_buffers(cam, verts, faces, scale=occlusion_scale)
                vis = keypoint_visibility(cam, kp, buf, scale=occlusion_scale)
            else:
                vis = keypoint_visibility(cam, kp, np.full((0, 1, 1), np.inf))
            vis = np.where(np.isfinite(kp).all(-1), vis, OUTSIDE).astype(np.int8)
            vis_all[f, v] = vis
            xy = project(cam, np.nan_to_num(kp))
            rng = np.random.default_rng((seed, f, idx[v]))
            people, ids = view_detections(xy, vis, cam.width, cam.height, noise, rng)
            views.append(people)
            ids_f.append(ids)
        frames.append(FrameDetections(frame=f, views=tuple(views)))
        view_ids.append(tuple(ids_f))
    return SynthDetections(tuple(frames), tuple(view_ids), vis_all)


def _shifted_keypoints(kp3d: np.ndarray, t: float) -> tuple[np.ndarray, int]:
    """3D keypoints (P, K, 3) at fractional frame ``t`` of kp3d (F, P, K, 3), linear in time
    (NaN outside ``[0, F - 1]``), and the nearest frame (for occlusion)."""
    F = kp3d.shape[0]
    near = int(np.clip(round(t), 0, F - 1))
    if not -1e-9 <= t <= F - 1 + 1e-9:
        return np.full(kp3d.shape[1:], np.nan), near
    k0 = int(np.clip(np.floor(t), 0, F - 1))
    k1 = min(k0 + 1, F - 1)
    w = float(np.clip(t - k0, 0.0, 1.0))
    return (1 - w) * kp3d[k0] + w * kp3d[k1], near


def subset_detections(dets: SynthDetections, views: Sequence[int]) -> SynthDetections:
    """The detections of a subset of the views (same order as ``views``)."""
    frames = tuple(
        FrameDetections(fr.frame, tuple(fr.views[v] for v in views)) for fr in dets.frames
    )
    ids = tuple(tuple(f[v] for v in views) for f in dets.view_ids)
    return SynthDetections(frames, ids, dets.visibility[:, list(views)])


# ----------------------------------------------------------------------------- files


def write_scene(
    scene: Scene,
    dets: SynthDetections,
    out: str | Path,
    vertices: bool = False,
    markers: np.ndarray | None = None,
    layout: str = "body25",
) -> Path:
    """Write ``out/keypoints/<cam>/*.json``, ``out/calib/{intri,extri}.yml``, ``out/gt.npz``.

    gt.npz keys: keypoints3d (F, P, 23, 3); ids (P,); fps; camera_names (V,);
    view_ids (F, V, D) true person of each listed detection (-1 false positive,
    -2 padding); visibility (F, V, P, K); and for model scenes poses (P, F, J*3),
    betas (P, nb), Rh, Th (P, F, 3), faces, model_name, markers (38,) and, with
    ``vertices=True``, vertices (F, P, V, 3) float32. meta_json: the scene's settings.
    """

    out = Path(out)
    for fr in dets.frames:
        for cam, people in zip(scene.cams, fr.views, strict=True):
            write_openpose_frame(
                out / "keypoints" / path_component(cam.name) / openpose_name(cam.name, fr.frame),
                people,
                layout=layout,
            )
    write_rig(scene.cams, out / "calib")
    dmax = max((len(i) for f in dets.view_ids for i in f), default=0)
    vid = np.full((scene.num_frames, len(scene.cams), max(dmax, 1)), -2, np.int64)
    for f, ids in enumerate(dets.view_ids):
        for v, i in enumerate(ids):
            vid[f, v, : len(i)] = i
    arrays = {
        "keypoints3d": scene.keypoints3d,
        "ids": np.arange(scene.num_people),
        "fps": np.array(scene.fps),
        "camera_names": np.array([c.name for c in scene.cams]),
        "view_ids": vid,
        "visibility": dets.visibility,
        "meta_json": np.array(json.dumps({"name": scene.name, **scene.meta}, default=str)),
    }
    if scene.model is not None and scene.people:
        arrays.update(
            poses=np.stack([p.poses for p in scene.people]),
            betas=np.stack([p.betas for p in scene.people]),
            Rh=np.stack([p.Rh for p in scene.people]),
            Th=np.stack([p.Th for p in scene.people]),
            faces=np.asarray(scene.model.faces),
            model_name=np.array(getattr(scene.model, "name", "")),
        )
        if markers is not None:
            arrays["markers"] = np.asarray(markers)
        if vertices:
            arrays["vertices"] = np.stack(
                [np.stack(scene.vertices(f)) for f in range(scene.num_frames)]
            ).astype(np.float32)
    atomic_write_npz(out / "gt.npz", **arrays)
    return out


def write_rig(cams: Sequence[Camera], folder: str | Path) -> None:
    """EasyMocap ``intri.yml`` / ``extri.yml`` of ``cams`` in ``folder``
    (:func:`closecap.calib.write_calibration`)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_calibration(list(cams), folder, "easymocap")
