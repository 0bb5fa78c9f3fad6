"""2D keypoint formats, layout tables, multi-view frame readers and result writers.

Entry points (see ``docs/formats.md``):

- :func:`read_keypoints_dir` -> :class:`KeypointSource` of ``FrameDetections`` (COCO23).
- :func:`read_openpose_frame` / :func:`write_openpose_frame`, :func:`read_results_json`
  (AlphaPose / COCO results) and :func:`write_results_json`.
- :func:`to_coco23`, :func:`from_coco23`, :func:`coco23_to_body25` (layout tables).
- :func:`open_views` -> :class:`MultiViewReader` over videos or image folders.
- :mod:`closecap.io.atomic` (atomic writes), :mod:`closecap.io.background` (writes in order
  in a background thread) and
  :mod:`closecap.io.easymocap` (``smpl/`` and ``keypoints3d/`` per frame).
"""

from closecap.io.atomic import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_npz,
    atomic_write_text,
)
from closecap.io.easymocap import (
    read_keypoints3d_frame,
    read_smpl_frame,
    write_keypoints3d_frame,
    write_smpl_frame,
)
from closecap.io.frames import MultiViewReader, find_view_paths, open_views
from closecap.io.keypoints import KeypointSource, read_keypoints_dir
from closecap.io.layouts import coco23_to_body25, convert, detect_layout, from_coco23, to_coco23
from closecap.io.openpose import read_openpose_frame, write_openpose_frame
from closecap.io.results import read_results_json, write_results_json

__all__ = [
    "KeypointSource",
    "MultiViewReader",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_npz",
    "atomic_write_text",
    "coco23_to_body25",
    "convert",
    "detect_layout",
    "find_view_paths",
    "from_coco23",
    "open_views",
    "read_keypoints3d_frame",
    "read_keypoints_dir",
    "read_openpose_frame",
    "read_results_json",
    "read_smpl_frame",
    "to_coco23",
    "write_keypoints3d_frame",
    "write_openpose_frame",
    "write_results_json",
    "write_smpl_frame",
]
