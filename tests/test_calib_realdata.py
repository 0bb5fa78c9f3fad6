"""Panoptic and Shelf/Campus calibrations against real 3D and 2D data."""

import itertools
import json
import pickle
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from closecap.calib import detect_format, read_calibration
from closecap.cameras import Rig, pixel_rays, project, world_to_camera
from closecap.errors import CalibrationError

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
PAN = DATA / "panoptic" / "160906_band1"
PAN_CALIB = PAN / "calibration_160906_band1.json"
SC = DATA / "shelf_campus_samples"


def need(path):
    if not path.exists():
        pytest.skip(f"{path} not available")
    return path


def panoptic_bodies(n_files=3):
    files = sorted((need(PAN) / "hdPose3d_stage1_coco19").glob("body3DScene_*.json"))[:n_files]
    out = []
    for f in files:
        for body in json.loads(f.read_text())["bodies"]:
            j = np.array(body["joints19"]).reshape(-1, 4)
            out.append(j[j[:, 3] > 0.1, :3] / 100.0)  # cm -> m
    return out


def inside_image(cam, uv):
    return (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)


def seen_fraction(cams, bodies):
    """For each (camera, body) where the body's centre projects inside the image: the
    fraction of its joints inside; also the number of such pairs."""
    fractions = []
    for c in cams:
        for X in bodies:
            if np.any(world_to_camera(c, X)[:, 2] <= 0):
                continue
            u, v = project(c, X.mean(0))
            if not (0 <= u < c.width and 0 <= v < c.height):
                continue
            uv = project(c, X)
            fractions.append(inside_image(c, uv).mean())
    return np.array(fractions)


def test_panoptic_hd_cameras_by_default_and_by_name():
    cams = read_calibration(need(PAN_CALIB))
    assert detect_format(PAN_CALIB) == "panoptic"
    assert len(cams) == 31 and cams[0].name == "00_00" and cams[-1].name == "00_30"
    assert all((c.width, c.height) == (1920, 1080) for c in cams)
    assert np.allclose(cams[0].t, [0.2090028135, 1.272202879, 2.831159034])
    two = read_calibration(PAN_CALIB, cameras=["00_16", "00_03"])
    assert [c.name for c in two] == ["00_16", "00_03"]
    vga = read_calibration(PAN_CALIB, cameras="vga")  # matrices stored as strings
    assert len(vga) == 479 and (vga[0].width, vga[0].height) == (640, 480)
    assert len(read_calibration(PAN_CALIB, cameras="all")) == 520  # 31 HD, 479 VGA, 10 Kinect
    with pytest.raises(CalibrationError, match="'00_99'.*00_00, 00_01.*vga"):
        read_calibration(PAN_CALIB, cameras=["00_03", "00_99"])


def test_panoptic_skeletons_project_inside_hd_images():
    cams = read_calibration(need(PAN_CALIB))
    bodies = panoptic_bodies()
    assert len(bodies) >= 6
    for X in bodies:  # every body is in front of every HD camera of the dome
        assert all(np.all(world_to_camera(c, X)[:, 2] > 0.5) for c in cams)
    frac = seen_fraction(cams, bodies)
    assert len(frac) > 0.7 * len(cams) * len(bodies)  # most cameras see most bodies
    # HD cameras have a narrow view: people near an edge are partly outside
    assert np.median(frac) > 0.9 and frac.mean() > 0.85
    # the same test fails with a wrong unit or rotation convention
    assert len(seen_fraction(cams, [X * 100 for X in bodies])) < 0.2 * len(frac)
    transposed = [replace(c, R=c.R.T, t=-c.R.T @ c.center) for c in cams]
    assert len(seen_fraction(transposed, bodies)) < 0.2 * len(frac)


def test_panoptic_demo_parameters():
    path = need(DATA / "panoptic" / "demo" / "camera_parameters.json")
    cams = read_calibration(path, cameras=["00_03", "00_06", "00_12", "00_13", "00_23"])
    assert [c.name for c in cams] == ["00_03", "00_06", "00_12", "00_13", "00_23"]
    centres = np.array([c.center for c in cams])
    assert np.all(np.linalg.norm(centres[:, [0, 2]], axis=1) < 4.0)  # dome radius ~ 2.5-3 m


def shelf_people(cams, preds, frame, n_people=2, conf_min=0.5):
    V = len(cams)
    dets = [[x["pred"] for x in preds[f"{c}_{frame}"]] for c in range(V)]
    used = [set() for _ in range(V)]
    errs = []
    rig = Rig(cams)
    for _ in range(n_people):
        best = None
        for combo in itertools.product(*[range(len(d)) for d in dets]):
            if any(c in used[v] for v, c in enumerate(combo)):
                continue
            p2d = np.stack([dets[v][c] for v, c in enumerate(combo)]).astype(float)
            p2d[..., 2] = np.where(p2d[..., 2] > conf_min, 1.0, 0.0)
            X = rig.triangulate(p2d)[0]
            ok = (p2d[..., 2] > 0) & (X[:, 3] > 0)[None]
            if ok.sum() < 30:
                continue
            med = np.median(rig.reprojection_errors(X, p2d)[ok])
            if best is None or med < best[0]:
                best = (med, combo)
        if best is None:
            break
        errs.append(best[0])
        for v, c in enumerate(best[1]):
            used[v].add(c)
    return np.array(errs)


def test_shelf_voxelpose_rules_triangulate_detections():
    """HRNet detections of the same people in the 5 Shelf views agree through the
    VoxelPose calibration (T = camera centre in mm): a few px of reprojection error."""
    calib = need(SC / "shelf_voxelpose_calibration" / "calibration_shelf.json")
    preds = pickle.loads(
        need(SC / "shelf_mmpose_subset" / "pred_shelf_maskrcnn_hrnet_coco.pkl").read_bytes()
    )
    cams = read_calibration(calib, image_size=(1032, 776))
    errs = shelf_people(cams, preds, frame=1)
    assert len(errs) == 2 and errs.max() < 8.0
    # T read as a translation instead of a centre: no consistent people
    wrong = [replace(c, t=c.center) for c in cams]
    bad = shelf_people(wrong, preds, frame=1)
    assert len(bad) == 0 or bad.min() > 30.0


def test_shelf_and_campus_mmpose_files_are_the_voxelpose_layout():
    for name in ("shelf", "campus"):
        a = need(SC / f"{name}_voxelpose_calibration" / f"calibration_{name}.json")
        b = need(SC / f"{name}_mmpose_subset" / f"calibration_{name}.json")
        assert detect_format(a) == detect_format(b) == "voxelpose"
        ca, cb = read_calibration(a, image_size=(1, 1)), read_calibration(b, image_size=(1, 1))
        for x, y in zip(ca, cb, strict=True):
            assert np.allclose(x.P, y.P)


def test_shelf_ground_truth_in_front_of_cameras():
    cams = read_calibration(
        need(SC / "shelf_voxelpose_calibration" / "calibration_shelf.json"), image_size=(1032, 776)
    )
    gt = np.load(need(SC / "shelf_mmpose_subset" / "actorsGT.npy"))  # (actors, frames, 14, 3) m
    X = gt.reshape(-1, 3)
    X = X[np.abs(X).sum(1) > 0]
    for c in cams:
        assert np.all(world_to_camera(c, X)[:, 2] > 1.0)
        uv = project(c, X)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < 1032) & (uv[:, 1] >= 0) & (uv[:, 1] < 776)
        assert inside.mean() > 0.9


def test_undistortion_converges_over_whole_images_of_real_cameras():
    """Strong real lenses (Panoptic VGA k1 ~ -0.32): undistort every pixel of a grid
    and distort it back; Newton must land on the same pixel everywhere."""
    cams = read_calibration(need(PAN_CALIB), cameras="vga")[::10]
    cams += read_calibration(PAN_CALIB)[::3]
    for c in cams:
        u, v = np.meshgrid(np.linspace(0, c.width - 1, 25), np.linspace(0, c.height - 1, 15))
        px = np.stack([u, v], -1)
        origin, d = pixel_rays(c, px)
        back = project(c, origin + 3.0 * d)
        assert np.abs(back - px).max() < 1e-6, c.name
