"""Synthetic drone flights with ground truth: the demo data and accuracy oracle of zedmap.

A procedural 2.5D world (rolling terrain, buildings with flat and gabled
roofs and vertical walls, trees, roads with markings, a pond, fields and
checker markers on the ground and on roofs) is built in a projected CRS and
flown over in a serpentine pattern; every frame is ray cast through a
pinhole camera with Brown distortion (real parallax and occlusion). The
frames are written as JPEGs with EXIF and DJI-like XMP, with a GNSS CSV, a
camera file and an OpenDroneMap GCP list, exactly as the ingestion reads a
real flight; the truth (poses, DSM, ortho, depth maps, markers) goes to
``truth/``.

Modules, one job each: :mod:`.params` (every parameter), :mod:`.scene`
(the world's rasters), :mod:`.objects` (buildings, trees, markers),
:mod:`.layout` (:func:`generate_scene`), :mod:`.draw` (drawing on the
rasters), :mod:`.materials` (material codes and palette), :mod:`.texture`
(procedural albedo), :mod:`.render` (the numba ray caster), :mod:`.flight`
(plan, attitudes, GNSS/IMU reports), :mod:`.write` (files),
:mod:`.visibility` (what the frames see), :mod:`.core` (:func:`simulate`).
The world's grid is the products' :class:`~zedmap_gis.products.grid.Grid`
(re-exported here).

Example::

    from zedmap_gis.simulate import SimParams, simulate
    result = simulate("sim", SimParams(frames=12, strips=2, width=1024, height=768, seed=3))
    result.images, result.poses["SIM_0001.JPG"], result.dsm
"""

from ..products.grid import Grid
from .core import SimResult, marker_observations, scene_cell, simulate
from .flight import FrameState, make_camera
from .layout import generate_scene
from .objects import Building, Marker, Tree
from .params import SimParams
from .render import Renderer, cast_rays, warmup
from .scene import Scene

__all__ = [
    "Building",
    "FrameState",
    "Grid",
    "Marker",
    "Renderer",
    "Scene",
    "SimParams",
    "SimResult",
    "Tree",
    "cast_rays",
    "generate_scene",
    "make_camera",
    "marker_observations",
    "scene_cell",
    "simulate",
    "warmup",
]
