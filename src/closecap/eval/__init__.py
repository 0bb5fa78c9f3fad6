"""Evaluation: accuracy and identity metrics, synthetic close-interaction scenes, bench tables.

Metrics: :mod:`~closecap.eval.metrics` (MPJPE, PA-MPJPE, PCK, PCP, PVE),
:mod:`~closecap.eval.markers` (38-marker error), :mod:`~closecap.eval.identity`
(identity switches, IDF1), :mod:`~closecap.eval.penetration` (interpenetration).
Scenes: :mod:`~closecap.eval.rigs`, :mod:`~closecap.eval.occlusion`,
:mod:`~closecap.eval.noise`, :mod:`~closecap.eval.synth`, :mod:`~closecap.eval.images`,
:mod:`~closecap.eval.panoptic`, :mod:`~closecap.eval.toybody`.
Tables: :mod:`~closecap.eval.tables`, :mod:`~closecap.eval.bench`. See docs/evaluation.md.
"""
