"""Virtual camera rigs for synthetic scenes: rings, sparse rigs, rigs from calibration files.

World frame: metres, Z up (the body model's and mocap readers' convention). Cameras
follow OpenCV (``x_cam = R @ X + t``, +z forward, +y down) and look at the capture
centre. Default image size and focal length imitate the paper's MHHI rig (12 views,
1296x972): a horizontal field of view of about 55 degrees (fx ~ 1250 px).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from closecap.calib import read_calibration
from closecap.cameras import Camera, focal_from_fov, look_at

MHHI_SIZE = (1296, 972)


def make_camera(
    name: str,
    center: np.ndarray,
    target: np.ndarray,
    size: tuple[int, int] = MHHI_SIZE,
    fov_deg: float = 55.0,
    dist: Sequence[float] = (),
) -> Camera:
    """A pinhole camera at ``center`` (m) looking at ``target`` (m), square pixels, centred."""
    w, h = size
    fx = focal_from_fov(w, fov_deg)
    K = np.array([[fx, 0.0, (w - 1) / 2], [0.0, fx, (h - 1) / 2], [0.0, 0.0, 1.0]])
    R, t = look_at(center, target)
    return Camera(name=name, K=K, dist=np.asarray(dist, float), R=R, t=t, width=w, height=h)


def ring_rig(
    num_views: int = 12,
    radius: float = 4.0,
    height: float = 2.0,
    target: Sequence[float] = (0.0, 0.0, 1.0),
    size: tuple[int, int] = MHHI_SIZE,
    fov_deg: float = 55.0,
    start_deg: float = 0.0,
    height_jitter: float = 0.0,
    seed: int = 0,
) -> list[Camera]:
    """N cameras evenly spaced on a circle around ``target`` (1 <= N <= 64).

    Camera i sits at azimuth ``start_deg + 360 i / N`` degrees, ``radius`` m from the
    vertical axis through ``target`` and ``height`` m above the floor (plus an optional
    uniform jitter). Names are ``cam01`` ... in ring order.
    """
    if not 1 <= num_views <= 64:
        raise ValueError(f"num_views must be in 1..64, got {num_views}")
    rng = np.random.default_rng(seed)
    tgt = np.asarray(target, dtype=float)
    cams = []
    for i in range(num_views):
        a = np.radians(start_deg) + 2 * np.pi * i / num_views
        z = height + (rng.uniform(-height_jitter, height_jitter) if height_jitter else 0.0)
        c = np.array([tgt[0] + radius * np.cos(a), tgt[1] + radius * np.sin(a), z])
        cams.append(make_camera(f"cam{i + 1:02d}", c, tgt, size=size, fov_deg=fov_deg))
    return cams


def mhhi_rig() -> list[Camera]:
    """The paper's rig layout: 12 views at 1296x972 around a ~4 m capture circle."""
    return ring_rig(12, radius=4.0, height=2.2, size=MHHI_SIZE, height_jitter=0.4, seed=12)


def sparse_rig(
    num_views: int = 3,
    radius: float = 3.5,
    target: Sequence[float] = (0.0, 0.0, 1.0),
    size: tuple[int, int] = (1920, 1080),
    fov_deg: float = 60.0,
    seed: int = 0,
) -> list[Camera]:
    """A few cameras at irregular azimuths (within a 240 degree arc), heights 1-3 m, radii
    +-25 %: the kind of ad hoc rig a small studio or a home set-up has."""
    rng = np.random.default_rng(seed)
    tgt = np.asarray(target, dtype=float)
    az = np.sort(rng.uniform(0, np.radians(240), num_views))
    cams = []
    for i, a in enumerate(az):
        r = radius * rng.uniform(0.75, 1.25)
        c = np.array([tgt[0] + r * np.cos(a), tgt[1] + r * np.sin(a), rng.uniform(1.0, 3.0)])
        cams.append(make_camera(f"cam{i + 1:02d}", c, tgt, size=size, fov_deg=fov_deg))
    return cams


def rig_from_calibration(path: str | Path) -> list[Camera]:
    """Any rig from a calibration file in a format :func:`closecap.calib.read_calibration` reads."""

    return list(read_calibration(path))


def select_views(cams: Sequence[Camera], num_views: int, how: str = "spread") -> list[Camera]:
    """Choose ``num_views`` cameras of a rig.

    how="first": the first N in order (the paper's Table 1: "cameras are sequentially
    selected according to their indices"); how="spread": evenly spaced indices over the
    rig (on a ring, evenly spaced azimuths), which is the better sparse set-up.
    """
    n = len(cams)
    if not 1 <= num_views <= n:
        raise ValueError(f"cannot select {num_views} of {n} cameras")
    if how == "first":
        idx = range(num_views)
    elif how == "spread":
        idx = np.floor(np.arange(num_views) * n / num_views).astype(int)
    else:
        raise ValueError(f"unknown selection {how!r}")
    return [cams[i] for i in idx]
