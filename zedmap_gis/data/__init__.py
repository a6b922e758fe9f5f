"""Data files shipped with the package: the camera sensor database (``sensor_data.json``,
from OpenSfM, Simplified BSD licence: ``LICENSE.OpenSfM``; attribution in
``sensor_data.readme.txt``), read by :mod:`zedmap_gis.frames.sensors`."""
