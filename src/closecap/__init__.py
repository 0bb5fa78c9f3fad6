"""closecap: markerless multi-view capture of closely interacting people."""

__version__ = "0.1.0"
