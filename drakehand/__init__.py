"""drakehand: biomechanics-aware multi-view markerless motion capture of the arm and hand."""

__version__ = "0.1.0"
