"""The mocap record every reader returns, and the one world convention.

World convention of :class:`MocapClip` (all readers convert into it once):
metres, **Z up**, right-handed. Mocap files are Y up; a reader rotates them by
+90 degrees about X (``(x, y, z)_file -> (x, -z, y)``), so the floor of a CMU
capture (file ``y = 0``) becomes ``z = 0`` and the file's X axis is kept. This
matches the closecap body models' world (docs/body_models.md: Z up, metres);
which way a person faces is whatever the capture had.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from closecap.mocap.so3 import Y_UP_TO_Z_UP

# One CMU ASF length unit (":units length 0.45" = 1/0.45 inch), in metres.
CMU_ASF_UNIT_M = 0.0254 / 0.45


@dataclass(frozen=True)
class MocapClip:
    """Joint positions of one person over time.

    name: clip name (file stem).
    joint_names: (J,) names as in the file; end sites are ``<parent>_end``.
    parents: (J,) index of each joint's parent, -1 for the root.
    positions: (F, J, 3) world positions in metres, Z up (module docstring).
    fps: frames per second.
    rotations: (F, J, 3, 3) global joint orientations in the same world, or None.
    """

    name: str
    joint_names: tuple[str, ...]
    parents: np.ndarray
    positions: np.ndarray
    fps: float
    rotations: np.ndarray | None = None

    @property
    def num_frames(self) -> int:
        return int(self.positions.shape[0])

    def index(self, name: str) -> int:
        """Index of a joint by name; raises KeyError if absent."""
        return self.joint_names.index(name)

    def bone_lengths(self) -> np.ndarray:
        """(F, J) distance of every joint to its parent (0 for the root), metres."""
        par = np.where(self.parents < 0, np.arange(len(self.parents)), self.parents)
        return np.linalg.norm(self.positions - self.positions[:, par], axis=-1)

    def subsample(self, step: int, start: int = 0) -> MocapClip:
        """Every ``step``-th frame from ``start`` (fps divided accordingly)."""
        rot = None if self.rotations is None else self.rotations[start::step]
        return MocapClip(
            self.name,
            self.joint_names,
            self.parents,
            self.positions[start::step],
            self.fps / step,
            rot,
        )

    def frames(self, start: int, stop: int | None = None) -> MocapClip:
        """Frames ``start:stop`` (same fps)."""
        rot = None if self.rotations is None else self.rotations[start:stop]
        return MocapClip(
            self.name, self.joint_names, self.parents, self.positions[start:stop], self.fps, rot
        )


def y_up_to_world(positions: np.ndarray, scale: float, rotations: np.ndarray | None = None):
    """File coordinates (Y up, file units) -> world (Z up, metres).

    positions: (..., 3) file units; scale: metres per file unit;
    rotations: (..., 3, 3) global orientations in the file frame, or None.
    Returns (positions (..., 3) metres, rotations (..., 3, 3) or None).
    """
    pos = np.asarray(positions, dtype=float) @ Y_UP_TO_Z_UP.T * scale
    rot = None if rotations is None else Y_UP_TO_Z_UP @ rotations
    return pos, rot


def standing_height(rest_points: np.ndarray, up_axis: int = 1) -> float:
    """Extent along the up axis of a skeleton's rest (zero-rotation) points, in their units.

    rest_points: (J, 3). Used to scale files whose unit is unknown by a target stature.
    """
    h = np.asarray(rest_points)[:, up_axis]
    return float(h.max() - h.min())
