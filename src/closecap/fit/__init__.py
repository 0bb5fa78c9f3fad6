"""Multi-view multi-person body fitting (paper section 3.3, Eq. 8-11, and beyond).

``fit_sequence(tracks, cams, model, config) -> Iterator[FrameBodies]``; see
:mod:`closecap.fit.sequence` for the modes and ``docs/fitting.md`` for the energy.
"""

from closecap.fit.config import DEFAULT_STAGES, PAPER_STAGES, FitConfig, Stage
from closecap.fit.sequence import SequenceFitter, fit_sequence

__all__ = ["FitConfig", "Stage", "PAPER_STAGES", "DEFAULT_STAGES", "fit_sequence", "SequenceFitter"]
