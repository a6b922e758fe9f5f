"""Georeferencing: everything that ties the reconstruction to a CRS.

* :mod:`.crs`: WGS84 fixes to the project's metric CRS (pyproj);
* :mod:`.project`: the project frame (CRS, local origin) and each frame's GNSS position in it;
* :mod:`.similarity`: the similarity model frame -> project frame from GNSS, attitudes and control points;
* :mod:`.georeferencer`: its running estimate while windows are solved;
* :mod:`.control`, :mod:`.markers`: ground control points triangulated in the model frame;
* :mod:`.final`: the final georeference of a finished flight.

``world = s R model + t``, world = project CRS minus the local origin (metres).
"""

from .georeferencer import Georeferencer
from .priors import NADIR, prior_axis
from .similarity import ControlObservation, GeorefObservation, Similarity, estimate_similarity

__all__ = [
    "NADIR",
    "ControlObservation",
    "GeorefObservation",
    "Georeferencer",
    "Similarity",
    "estimate_similarity",
    "prior_axis",
]
