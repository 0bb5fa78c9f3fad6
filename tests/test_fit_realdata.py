"""The fit on real 3D motion: CMU Panoptic band skeletons seen through their real HD
cameras (the evaluation module's detector-like 2D noise), with the default body model."""

from pathlib import Path

import numpy as np
import pytest

from closecap.cameras import Rig
from closecap.fit import FitConfig, fit_sequence
from closecap.types import FrameTracks, TrackedPerson

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"

pytestmark = pytest.mark.needs_data


def _oracle(cams, dets, num_people):
    out = []
    rig = Rig(cams)
    for f, fd in enumerate(dets.frames):
        people = []
        for p in range(num_people):
            kp2d = np.zeros((len(cams), 23, 3))
            idx = np.full(len(cams), -1)
            for v in range(len(cams)):
                hits = np.nonzero(np.asarray(dets.view_ids[f][v]) == p)[0]
                if len(hits):
                    idx[v] = hits[0]
                    kp2d[v] = fd.views[v][hits[0]].keypoints
            if np.count_nonzero(idx >= 0) >= 2:
                people.append(TrackedPerson(p, idx, kp2d, rig.triangulate(kp2d, "ransac")[0]))
        out.append(FrameTracks(fd.frame, tuple(people)))
    return out


@pytest.mark.slow
def test_panoptic_band_mpjpe_below_25mm():
    if not (DATA / "panoptic" / "160906_band2").is_dir():
        pytest.skip("CMU Panoptic data not available")
    from closecap.body import load_body_model
    from closecap.eval.noise import NoiseConfig
    from closecap.eval.panoptic import panoptic_scene, panoptic_visibility
    from closecap.eval.synth import render_detections

    model = load_body_model("default")
    scene = panoptic_scene(DATA, "160906_band2", num_views=8, frames=3)
    dets = render_detections(scene, NoiseConfig(), seed=0, visibility_fn=panoptic_visibility)
    tracks = _oracle(list(scene.cams), dets, scene.num_people)
    out = list(fit_sequence(tracks, list(scene.cams), model, FitConfig(shape_window=3)))
    errs = []
    for fb in out:
        assert len(fb.people) == scene.num_people
        for b in fb.people:
            kp = model.keypoints(b.poses[None], b.shapes[None], b.Rh[None], b.Th[None])[0]
            gt = scene.keypoints3d[fb.frame, b.id]
            ok = np.isfinite(gt).all(-1)
            errs.append(np.linalg.norm(kp[ok] - gt[ok], axis=1).mean())
    assert 1000 * np.mean(errs) < 25.0
    assert 1000 * np.max(errs) < 40.0
