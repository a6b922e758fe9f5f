"""The mapping pipeline: one incremental runner from a frame stream to products.

:class:`Runner` reads as the sequence of stages (:mod:`.runner`); each stage's
state lives in a named object: :mod:`.ingest` (frames into the project frame),
:class:`~zedmap_gis.flight.FlightState`, :class:`~zedmap_gis.clustering.Clusterer`,
:class:`~zedmap_gis.bundle.WindowSolver`, :mod:`.scheduler` (depth maps on the
executor), :mod:`.fusion`, :mod:`.previews` (live previews), :mod:`.finish`
(products) and :mod:`.summary` (timings, the run summary).
"""

from .runner import STOP_POINTS, Runner
from .summary import RunSummary, StageTimer

__all__ = ["STOP_POINTS", "RunSummary", "Runner", "StageTimer"]
