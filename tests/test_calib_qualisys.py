"""Qualisys .qca.txt: known values, an independent implementation of Pose2Sim's
rules, and the proof on detected people (tests/data/calib/demo_multiperson_yolo.npz).
"""

import itertools
import re
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from closecap.calib import detect_format, read_calibration
from closecap.cameras import Rig, project

HERE = Path(__file__).resolve().parent
DATA = HERE.parents[0] / ".." / "shared" / "data"
QCA = DATA / "pose2sim" / "Demo_MultiPerson" / "calibration" / "Calib.qca.txt"
FIXTURE = HERE / "data" / "calib" / "demo_multiperson_yolo.npz"
CORNERS = HERE / "data" / "calib" / "demo_checkerboard_corners.npz"
HEAD = [0, 1, 2, 3, 4]  # COCO nose, eyes, ears: sharp, well-defined points


@pytest.fixture(scope="module")
def cams():
    if not QCA.exists():
        pytest.skip(f"{QCA} not available")
    return read_calibration(QCA)


def pose2sim_chain(text):
    """Pose2Sim's calib_qca_fun steps written out literally (a second implementation)."""
    out = []
    for block in re.findall(r"<camera .*?</camera>", text, re.S):
        a = dict(re.findall(r'(\w+)="([^"]*)"', block))
        r = np.array([float(a[f"r{i}{j}"]) for i in (1, 2, 3) for j in (1, 2, 3)]).reshape(3, 3).T
        T = np.array([float(a["x"]), float(a["y"]), float(a["z"])]) / 1000
        r, t = r.T, -r.T @ T  # world_to_camera_persp
        co, si = np.cos(np.pi), np.sin(np.pi)
        rx = np.array([[1, 0, 0], [0, co, -si], [0, si, co]])
        r, t = rx @ r, rx @ t  # rotate_cam(ang_x=pi)
        rvec = cv2.Rodrigues(r)[0]
        fu, fv = float(a["focalLengthU"]) / 64, float(a["focalLengthV"]) / 64
        cu, cv = float(a["centerPointU"]) / 64, float(a["centerPointV"]) / 64
        out.append((a["serial"], np.array([[fu, 0, cu], [0, fv, cv], [0, 0, 1]]), rvec, t))
    return out


def test_known_values(cams):
    assert detect_format(QCA) == "qualisys"
    assert [c.name for c in cams] == ["cam01", "cam02", "cam03", "cam04"]
    c = cams[0]
    assert (c.width, c.height) == (1088, 1920)  # portrait, as the videos
    assert np.isclose(c.K[0, 0], 107599.671875 / 64) and np.isclose(c.K[1, 2], 60680.792969 / 64)
    assert np.allclose(c.center, [1.4602323709, -1.9091590482, 1.8965058524])
    assert np.allclose(c.dist, [-0.046183, 0.139983, 0.000608, 0.00069])  # as written


def test_matches_pose2sim_rules(cams):
    """Same K, R, t as Pose2Sim (its distortion / 64 is the one rule we do not share)."""
    ref = pose2sim_chain(QCA.read_text())
    assert [r[0] for r in ref] == [c.name for c in cams]
    for (_, K, rvec, t), c in zip(ref, cams, strict=True):
        assert np.allclose(K, c.K)
        assert np.allclose(cv2.Rodrigues(rvec)[0], c.R, atol=1e-9)
        assert np.allclose(t, c.t, atol=1e-9)


def board_rms(corners, K, dist, pattern, square):
    """RMS px of the boards refitted by solvePnP with fixed intrinsics."""
    obj = np.zeros((pattern[0] * pattern[1], 3), np.float32)
    obj[:, :2] = np.mgrid[0 : pattern[0], 0 : pattern[1]].T.reshape(-1, 2) * square
    errs = []
    for im in corners:
        ok, r, t = cv2.solvePnP(obj, im, K, dist)
        proj, _ = cv2.projectPoints(obj, r, t, K, dist)
        errs.append(np.linalg.norm(proj.reshape(-1, 2) - im, axis=1))
    return float(np.sqrt(np.mean(np.concatenate(errs) ** 2)))


def test_intrinsics_agree_with_checkerboard_calibration(cams):
    """Calibrating each camera from the Demo's own checkerboard images (corners in
    tests/data/calib/demo_checkerboard_corners.npz) recovers the .qca intrinsics: the
    sub-pixel rule for f and c, the portrait orientation, and distortion as written
    (Pose2Sim's extra / 64 would make k1 fifty times too small)."""
    data = np.load(CORNERS)
    pattern, square = [int(v) for v in data["pattern"]], float(data["square_m"])
    obj = np.zeros((pattern[0] * pattern[1], 3), np.float32)
    obj[:, :2] = np.mgrid[0 : pattern[0], 0 : pattern[1]].T.reshape(-1, 2) * square
    as_written, over_64 = [], []
    for cam, corners in zip(cams, data["corners"], strict=True):
        size = tuple(int(v) for v in data["image_size"])
        assert size == (cam.width, cam.height)
        _, K, d, _, _ = cv2.calibrateCamera(
            [obj] * len(corners), list(corners), size, None, None, flags=cv2.CALIB_FIX_K3
        )
        k1 = d.ravel()[0]
        assert abs(K[0, 0] / cam.K[0, 0] - 1) < 0.015
        assert np.all(np.abs(K[:2, 2] - cam.K[:2, 2]) < 50)
        assert k1 < 0 and abs(k1 - cam.dist[0]) < 0.5 * abs(cam.dist[0])
        assert abs(k1) > 20 * abs(cam.dist[0] / 64)
        as_written.append(board_rms(corners, cam.K, cam.dist, pattern, square))
        over_64.append(board_rms(corners, cam.K, cam.dist / 64, pattern, square))
    assert np.mean(as_written) < np.mean(over_64)
    assert max(as_written) < 1.5


def test_cameras_look_at_the_capture_volume(cams):
    centre = np.array([0.0, 0.0, 0.9])  # the treadmill area, 0.9 m up (z is up)
    for c in cams:
        u, v = project(c, centre)
        assert 0 < u < c.width and 0 < v < c.height
        assert 1.5 < c.center[2] < 2.5 and 2.0 < np.linalg.norm(c.center[:2]) < 4.5
        up_in_image = -c.R[1]  # camera -y (image up) in world coordinates
        assert up_in_image[2] > 0.8  # portrait images are upright: image up is world up


def match_people(cams, frame_kps, conf_min=0.5):
    rig = Rig(cams)
    """Greedy: the 4-view assignment with the lowest median error, twice.

    frame_kps: (V, P, 17, 3). Returns [(median_px, head_errors, all_errors)].
    """
    V, P = frame_kps.shape[:2]
    used = [set() for _ in range(V)]
    found = []
    for _ in range(2):
        best = None
        for combo in itertools.product(range(P), repeat=V):
            if any(c in used[v] for v, c in enumerate(combo)):
                continue
            p2d = np.stack([frame_kps[v, c] for v, c in enumerate(combo)]).astype(float)
            p2d[..., 2] = np.where(p2d[..., 2] > conf_min, p2d[..., 2], 0)
            X = rig.triangulate(p2d)[0]
            ok = (p2d[..., 2] > 0) & (X[:, 3] > 0)[None]
            if ok.sum() < 30:
                continue
            err = rig.reprojection_errors(X, p2d)
            med = np.median(err[ok])
            if best is None or med < best[0]:
                best = (med, combo, err[:, HEAD][ok[:, HEAD]], err[ok])
        if best is None:
            break
        found.append(best)
        for v, c in enumerate(best[1]):
            used[v].add(c)
    return found


def proof_errors(cams):
    kps = np.load(FIXTURE)["keypoints"]  # (F=3, V=4, P=3, 17, 3) YOLO11n-pose detections
    people = [m for f in range(kps.shape[0]) for m in match_people(cams, kps[f])]
    if not people:
        return 0, np.array([np.inf]), np.array([np.inf])
    head = np.concatenate([p[2] for p in people])
    allj = np.concatenate([p[3] for p in people])
    return len(people), head, allj


def test_detected_people_triangulate_consistently(cams):
    n, head, allj = proof_errors(cams)
    assert n == 6  # both participants in each of the 3 frames
    assert np.median(head) < 5.0  # px at 1088x1920
    assert np.median(allj) < 25.0  # body joints of a nano detector are looser


def test_wrong_rules_fail_the_proof(cams):
    flip = np.diag([1.0, -1.0, -1.0])
    no_flip = [replace(c, R=flip @ c.R, t=flip @ c.t) for c in cams]
    transposed = []
    for c in cams:
        R = flip @ (flip @ c.R).T
        transposed.append(replace(c, R=R, t=-R @ c.center))
    swapped_pp = [
        replace(c, K=c.K[[1, 0, 2]][:, [1, 0, 2]], width=c.height, height=c.width) for c in cams
    ]
    for wrong in (no_flip, transposed, swapped_pp):
        n, head, _ = proof_errors(wrong)
        assert n < 6 or np.median(head) > 20.0
