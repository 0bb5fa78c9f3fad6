"""The rig top view draws people's paths in their colours, looking down the given up axis."""

import numpy as np

from closecap.calib.plot import draw_rig, snap_up
from closecap.eval.rigs import ring_rig


def test_paths_are_drawn_in_the_person_colour():
    cams = ring_rig(4)
    path = np.stack([np.linspace(-0.5, 0.5, 20), np.zeros(20), np.ones(20)], 1)
    path[5] = np.nan  # an absent frame is skipped, not drawn
    img = draw_rig(
        cams, "t", 600, up=np.array([0, 0, 1.0]), paths={3: path}, colors={3: (0.0, 1.0, 0.0)}
    )
    green = (img[..., 1] > 200) & (img[..., 0] < 60) & (img[..., 2] < 60)
    assert green.sum() > 100
    plain = draw_rig(cams, "t", 600)
    assert not ((plain[..., 1] > 200) & (plain[..., 0] < 60) & (plain[..., 2] < 60)).any()


def test_snap_up():
    up, label = snap_up(np.array([0.05, -0.02, 2.0]))
    assert label == "+z" and np.allclose(up, [0, 0, 1])
    assert snap_up(np.array([1.0, 0, 1.0]))[1] == "tilted"
