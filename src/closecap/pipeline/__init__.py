"""The ``closecap run`` job: stages, resumable outputs, exports and report.

A package rather than one ``pipeline.py``: orchestration (``run``), settings
(``config``), the output folder's lock (``outdir``), gathering a sequence
(``sequence``), exports (``export``) and pictures (``pictures``) are separate
concepts, each small enough to read alone.
"""

from closecap.pipeline.config import STAGES, DetectOptions, ExportOptions, RunConfig
from closecap.pipeline.run import RunResult, run_pipeline

__all__ = ["STAGES", "DetectOptions", "ExportOptions", "RunConfig", "RunResult", "run_pipeline"]
