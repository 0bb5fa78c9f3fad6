"""Body models: SMPL-layout linear blend skinning, COCO23 keypoints, analytic Jacobians.

``load_body_model("default")`` gives the embedded anny-derived model;
``load_body_model(path)`` reads an SMPL ``.pkl`` (no chumpy needed) or ``.npz``.
See ``docs/body_models.md`` for the conventions (axes, units, ``Rh``/``Th``).
"""

from closecap.body.model import BodyJacobian, BodyModel, BodyOutput, build_model, load_body_model

__all__ = ["BodyJacobian", "BodyModel", "BodyOutput", "build_model", "load_body_model"]
