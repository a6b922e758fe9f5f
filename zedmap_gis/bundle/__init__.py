"""Window bundle adjustment (paper 3.1-3.2) and the flight-level adjustments.

The solver itself is a plugin (``bundle_adjuster`` stage); this package builds
each window's problem and interprets the result, the same for every backend:
:mod:`.window` (the sequence of steps), :mod:`.initialise`, :mod:`.chain` (pose
anchors and carried tie-points), :mod:`.problem`, :mod:`.anchors` (sparse depth
anchors), :mod:`.members` (PnP poses of the other cluster frames),
:mod:`.bootstrap` (the ground level before the first window),
:mod:`.flight_adjust` and :mod:`.final` (self-calibration, final adjustment).
"""

from .window import WindowSolver

__all__ = ["WindowSolver"]
