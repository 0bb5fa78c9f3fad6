"""Standing height of a body model's shapes, and its derivative in the betas.

The height of a shape is the extent of its rest mesh (zero pose, no global transform)
along the model's up axis (``BodyModel.up_axis``): top of the head to the sole, in
metres. The rest mesh is linear in the betas, so the height is piecewise linear: its
gradient is the up-axis row of ``shapedirs`` at the highest vertex minus that at the
lowest one.
"""

from __future__ import annotations

import weakref

import numpy as np

_AXES = {"x": 0, "y": 1, "z": 2}


def up_axis_index(model) -> int:
    """The index (0, 1, 2) of a body model's up axis (``BodyModel.up_axis``, "y" where the
    model does not say) in its rest coordinates."""
    return _AXES.get(str(getattr(model, "up_axis", "y")).lower(), 1)


class HeightModel:
    """Heights of shapes of one body model.

    up: the model's up axis index; base (V,) and dirs (V, nb): the rest mesh's up
    coordinate at zero betas (metres) and its change per unit beta.
    """

    def __init__(self, base: np.ndarray, dirs: np.ndarray):
        self.base = np.asarray(base, float)
        self.dirs = np.asarray(dirs, float)

    @classmethod
    def from_model(cls, model) -> HeightModel:
        """The height model of a :class:`closecap.body.model.BodyModel`."""
        up = up_axis_index(model)
        v = np.asarray(model.v_template, float)[:, up]
        d = np.asarray(model.shapedirs, float)[:, up, :]
        return cls(v, d)

    @property
    def num_betas(self) -> int:
        return self.dirs.shape[1]

    def height(self, betas) -> np.ndarray:
        """Heights (...,) in metres of betas (..., nb)."""
        return self.height_and_gradient(betas)[0]

    def height_and_gradient(self, betas) -> tuple[np.ndarray, np.ndarray]:
        """Heights (...,) in metres of betas (..., nb) (fewer betas: the rest are zero)
        and their gradients (..., nb) in metres per unit beta."""
        b = np.asarray(betas, float)
        nb = self.num_betas
        if b.shape[-1] < nb:
            b = np.concatenate([b, np.zeros(b.shape[:-1] + (nb - b.shape[-1],))], axis=-1)
        b = b[..., :nb]
        z = self.base + b @ self.dirs.T  # (..., V)
        hi, lo = np.argmax(z, axis=-1), np.argmin(z, axis=-1)
        h = np.take_along_axis(z, hi[..., None], -1)[..., 0]
        h = h - np.take_along_axis(z, lo[..., None], -1)[..., 0]
        return h, self.dirs[hi] - self.dirs[lo]


_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def height_model(model) -> HeightModel | None:
    """The (cached) :class:`HeightModel` of ``model``, or None for a model without a
    mesh and shape basis."""
    try:
        return _CACHE[model]
    except (KeyError, TypeError):
        pass
    if getattr(model, "v_template", None) is None or getattr(model, "shapedirs", None) is None:
        return None
    hm = HeightModel.from_model(model)
    try:
        _CACHE[model] = hm
    except TypeError:  # not weak-referenceable: no cache
        pass
    return hm


def shape_height(model, betas) -> float:
    """Standing height (metres) of one shape ``betas`` (nb,) of ``model``."""
    return float(HeightModel.from_model(model).height(np.asarray(betas, float)))
