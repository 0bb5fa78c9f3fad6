"""Synthetic images of a scene, so that image-based tracking (the paper's ORB / feature
matching) can run on synthetic data.

Each person's mesh carries a procedural per-vertex texture: a distinct base colour
(person index -> hue), bands along the body's height and a fixed random brightness
per vertex (corners for ORB/SIFT), interpolated across triangles in screen space with a
z-buffer over all people (:func:`closecap.eval.occlusion.rasterize_attributes`). The
background is a fixed random texture per camera (smoothed noise plus a grid), so
background features exist but do not move. Rendering runs at ``scale`` of the camera
resolution and is resized up to full size (default 0.5: about 4x cheaper).

Deterministic: textures depend on the person index and a seed, backgrounds on the
camera index and the seed. Output images are BGR uint8 (H, W, 3), OpenCV's layout.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import cv2
import numpy as np

from closecap.cameras import Camera, project, world_to_camera
from closecap.eval.occlusion import buffer_shape, rasterize_attributes

# Base colours (BGR) of people 0, 1, 2, ...: saturated and far apart in hue.
_BASE = np.array(
    [[40, 60, 200], [200, 120, 30], [40, 180, 60], [180, 40, 180], [30, 200, 220], [200, 200, 200]],
    dtype=float,
)


def person_texture(rest_vertices: np.ndarray, person: int, seed: int = 0) -> np.ndarray:
    """Per-vertex BGR colours (V, 3) in [0, 255] for person index ``person``.

    rest_vertices: (V, 3) the person's mesh in its rest pose (bands follow its height).
    """
    v = np.asarray(rest_vertices, dtype=float)
    rng = np.random.default_rng((seed, 7919, person))
    base = _BASE[person % len(_BASE)]
    up = v[:, np.argmax(np.ptp(v, axis=0))]  # the longest axis: height
    bands = 0.5 + 0.5 * np.sign(np.sin(2 * np.pi * up / 0.12))
    noise = rng.uniform(0.45, 1.25, size=len(v))
    shade = (0.55 + 0.45 * bands) * noise
    return np.clip(base[None] * shade[:, None], 0, 255)


def background(cam: Camera, index: int, seed: int = 0) -> np.ndarray:
    """A fixed textured background (H, W, 3) uint8 for camera ``index``."""
    rng = np.random.default_rng((seed, 104729, index))
    small = rng.uniform(60, 190, size=(max(cam.height // 24, 2), max(cam.width // 24, 2), 3))
    small = 0.75 * small.mean(-1, keepdims=True) + 0.25 * small  # muted colours
    img = cv2.resize(small, (cam.width, cam.height), interpolation=cv2.INTER_CUBIC)
    img += rng.normal(0, 6, size=img.shape)
    img[::48] *= 0.6
    img[:, ::48] *= 0.6
    return np.clip(img, 0, 255).astype(np.uint8)


def render_view(
    cam: Camera,
    people_vertices: Sequence[np.ndarray],
    faces: np.ndarray,
    colours: Sequence[np.ndarray],
    bg: np.ndarray,
    scale: float = 0.5,
) -> np.ndarray:
    """One view: all people z-buffered over the background. Returns (H, W, 3) uint8 BGR."""
    shape = buffer_shape(cam, scale)
    sx, sy = shape[1] / cam.width, shape[0] / cam.height
    pts, zs, fs, cols = [], [], [], []
    offset = 0
    for v, c in zip(people_vertices, colours, strict=True):
        uv = project(cam, v)
        pts.append(np.stack([(uv[:, 0] + 0.5) * sx - 0.5, (uv[:, 1] + 0.5) * sy - 0.5], -1))
        zs.append(world_to_camera(cam, v)[:, 2])
        fs.append(np.asarray(faces) + offset)
        cols.append(c)
        offset += len(v)
    if not pts:
        return bg.copy()
    depth, att = rasterize_attributes(
        np.concatenate(pts), np.concatenate(zs), np.concatenate(fs), shape, np.concatenate(cols)
    )
    hit = np.isfinite(depth)
    small = np.zeros(shape + (3,))
    small[hit] = att[hit]
    mask = hit.astype(np.float32)
    size = (cam.width, cam.height)
    big = cv2.resize(small.astype(np.float32), size, interpolation=cv2.INTER_LINEAR)
    m = cv2.resize(mask, size, interpolation=cv2.INTER_LINEAR)[..., None]
    with np.errstate(invalid="ignore", divide="ignore"):
        fg = np.where(m > 1e-3, big / np.maximum(m, 1e-3), 0)
    out = fg * np.clip(m, 0, 1) + bg * (1 - np.clip(m, 0, 1))
    return np.clip(out, 0, 255).astype(np.uint8)


def scene_images(
    scene, seed: int = 0, scale: float = 0.5, camera_index: Sequence[int] | None = None
) -> Iterator[list[np.ndarray]]:
    """Yield, per frame, the list of V rendered views of a model scene (streaming)."""
    if scene.model is None:
        raise ValueError("synthetic images need a body-model scene")
    idx = list(range(len(scene.cams))) if camera_index is None else list(camera_index)
    rest = scene.model.rest_mesh
    colours = [person_texture(rest(p.betas), k, seed) for k, p in enumerate(scene.people)]
    bgs = [background(c, i, seed) for c, i in zip(scene.cams, idx, strict=True)]
    for f in range(scene.num_frames):
        verts = scene.vertices(f)
        yield [
            render_view(c, verts, scene.model.faces, colours, bg, scale)
            for c, bg in zip(scene.cams, bgs, strict=True)
        ]
