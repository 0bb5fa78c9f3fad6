"""CMU Panoptic ``160906_band1/2``: real 3D skeletons seen by the real HD rig.

``hdPose3d_stage1_coco19/body3DScene_<frame>.json`` holds ``bodies[]`` with an ``id``
(stable over time) and ``joints19`` (19 x (x, y, z, confidence), centimetres; confidence
-1 = missing) in the order Neck, Nose, BodyCenter, lShoulder, lElbow, lWrist, lHip,
lKnee, lAnkle, rShoulder, rElbow, rWrist, rHip, rKnee, rAnkle, lEye, lEar, rEye, rEar.
``calibration_<seq>.json`` lists 31 HD cameras (``type == "hd"``, 1920x1080) with K,
``distCoef`` (k1 k2 p1 p2 k3), R and t (centimetres).

:func:`panoptic_scene` loads a sequence into a skeleton-only :class:`Scene` in the
Panoptic world (metres, its own axes: y points down), COCO23 with the six foot points
missing (NaN). Occlusion comes from capsules around the skeletons
(:func:`closecap.eval.occlusion.capsule_visibility`).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from closecap.cameras import Camera
from closecap.errors import InputError
from closecap.eval.occlusion import capsule_visibility
from closecap.eval.rigs import select_views
from closecap.eval.synth import Scene

# joints19 index of each COCO-17 keypoint
JOINTS19_TO_COCO17: tuple[int, ...] = (1, 15, 17, 16, 18, 3, 9, 4, 10, 5, 11, 6, 12, 7, 13, 8, 14)


def _seq_dir(data_root: str | Path, sequence: str) -> Path:
    d = Path(data_root) / "panoptic" / sequence
    if not d.is_dir():
        raise InputError(
            "Panoptic sequence folder not found",
            path=d,
            fix="pass --data-root pointing at the shared data folder",
        )
    return d


def panoptic_hd_cameras(path: str | Path) -> list[Camera]:
    """The HD cameras of a Panoptic ``calibration_*.json`` (metres, OpenCV convention)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise InputError(
            f"cannot read Panoptic calibration ({err})",
            path=path,
            fix="give the sequence's calibration_*.json",
        ) from err
    cams = []
    for c in data.get("cameras", []):
        if c.get("type") != "hd":
            continue
        w, h = c.get("resolution", (1920, 1080))
        cams.append(
            Camera(
                name=f"hd_{c['name']}",
                K=np.array(c["K"]),
                dist=np.array(c["distCoef"]).ravel(),
                R=np.array(c["R"]),
                t=np.array(c["t"]).ravel() / 100.0,
                width=int(w),
                height=int(h),
            )
        )
    if not cams:
        raise InputError(
            "no HD cameras in the calibration",
            path=path,
            fix="use a CMU Panoptic calibration_<sequence>.json",
        )
    return cams


def joints19_to_coco23(joints19: np.ndarray) -> np.ndarray:
    """(..., 19, 4) cm + confidence -> (..., 23, 3) metres, NaN where missing (conf < 0)."""
    j = np.asarray(joints19, dtype=float)
    out = np.full(j.shape[:-2] + (23, 3), np.nan)
    src = j[..., list(JOINTS19_TO_COCO17), :]
    out[..., :17, :] = np.where((src[..., 3:4] >= 0), src[..., :3] / 100.0, np.nan)
    return out


def load_panoptic_skeletons(
    data_root: str | Path, sequence: str = "160906_band1"
) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """All frames of a sequence: keypoints (F, P, 23, 3) metres (NaN = absent), body ids
    (P,), frame numbers (F,)."""
    d = _seq_dir(data_root, sequence) / "hdPose3d_stage1_coco19"
    files = sorted(d.glob("body3DScene_*.json"), key=lambda p: int(re.findall(r"\d+", p.stem)[-1]))
    if not files:
        raise InputError("no body3DScene_*.json files", path=d, fix="check the sequence folder")
    frames = [json.loads(f.read_text()).get("bodies", []) for f in files]
    ids = sorted({int(b["id"]) for fr in frames for b in fr})
    kp = np.full((len(files), len(ids), 23, 3), np.nan)
    for i, fr in enumerate(frames):
        for b in fr:
            j = np.asarray(b["joints19"], dtype=float).reshape(19, 4)
            kp[i, ids.index(int(b["id"]))] = joints19_to_coco23(j)
    numbers = [int(re.findall(r"\d+", f.stem)[-1]) for f in files]
    return kp, np.array(ids), numbers


def panoptic_scene(
    data_root: str | Path = "../shared/data",
    sequence: str = "160906_band1",
    num_views: int | None = None,
    frames: int | None = None,
) -> Scene:
    """A skeleton-only scene of a Panoptic sequence seen by ``num_views`` of its HD cameras
    (evenly spread over the 31; all when None)."""

    d = _seq_dir(data_root, sequence)
    cams = panoptic_hd_cameras(d / f"calibration_{sequence}.json")
    if num_views is not None:
        cams = select_views(cams, num_views, how="spread")
    kp, ids, numbers = load_panoptic_skeletons(data_root, sequence)
    if frames is not None:
        kp, numbers = kp[:frames], numbers[:frames]
    return Scene(
        name=f"panoptic_{sequence}",
        cams=tuple(cams),
        keypoints3d=kp,
        fps=29.97,
        meta={"sequence": sequence, "body_ids": ids.tolist(), "frame_numbers": list(numbers)},
    )


def panoptic_visibility(cam, keypoints, frame):
    """``visibility_fn`` for :func:`closecap.eval.synth.render_detections`: capsules."""

    return capsule_visibility(cam, keypoints)
