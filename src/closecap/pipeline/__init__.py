"""The ``closecap run`` job: stages, resumable outputs, exports and report.

A package rather than one ``pipeline.py``: orchestration (``run``: ``run_pipeline``,
``RunResult``), settings (``config``: ``RunConfig``, ``STAGES``), the output folder's lock
(``outdir``), gathering a sequence (``sequence``), exports (``export``) and pictures
(``pictures``) are separate concepts, each small enough to read alone. Import them from their
modules: the package itself imports none of them, so that a command needing one small
module (``closecap detect`` the output lock) does not import the whole run (the fitter,
SciPy's optimisers: about 0.7 s of CPU time).
"""
