"""Evaluation: accuracy and identity metrics, synthetic close-interaction scenes, bench tables.

Submodules: :mod:`~closecap.eval.metrics` (MPJPE, PA-MPJPE, PCK, PCP, PVE),
:mod:`~closecap.eval.markers` (marker-to-vertex error), :mod:`~closecap.eval.identity`
(identity switches, IDF1), :mod:`~closecap.eval.penetration` (interpenetration),
:mod:`~closecap.eval.rigs`, :mod:`~closecap.eval.noise`, :mod:`~closecap.eval.occlusion`,
:mod:`~closecap.eval.synth`, :mod:`~closecap.eval.panoptic`, :mod:`~closecap.eval.tables`.
"""
