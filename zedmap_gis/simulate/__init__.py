"""Synthetic drone flights with ground truth: the demo data and accuracy oracle of zedmap.

A procedural 2.5D world (rolling terrain, optionally with tens of metres of
relief, buildings with flat and gabled roofs and vertical walls, trees, roads
with markings, a pond, fields and checker markers on the ground and on roofs)
is built in a projected CRS and flown over in a serpentine pattern, by a
multirotor with a gimballed nadir camera or by a fixed-wing whose camera is
fixed to the airframe and banks in the turns; every frame is ray cast through
a pinhole camera with Brown distortion (real parallax and occlusion). The
frames are written as JPEGs with EXIF and DJI-like XMP (a fixed-wing's: a
compact camera's EXIF), with a GNSS CSV, a camera file and an OpenDroneMap GCP
list, exactly as the ingestion reads a real flight; the truth (poses, DSM,
ortho, depth maps, markers) goes to ``truth/``.

Modules, one job each: :mod:`.params` (every parameter), :mod:`.scene`
(the world's rasters), :mod:`.objects` (buildings, trees, markers),
:mod:`.terrain` (the ground as a function, and beyond the grid),
:mod:`.layout` (:func:`generate_scene`), :mod:`.draw` (drawing on the
rasters), :mod:`.materials` (material codes and palette), :mod:`.texture`
(procedural albedo), :mod:`.render` (the numba ray caster), :mod:`.image`
(exposure, blur, noise), :mod:`.flight` (multirotor plan, attitudes, GNSS/IMU
reports), :mod:`.fixedwing` (the fixed-wing's track and attitudes),
:mod:`.write` (files), :mod:`.visibility` (what the frames see), :mod:`.core`
(:func:`simulate`).
The world's grid is the products' :class:`~zedmap_gis.products.grid.Grid`
(re-exported here).

Example::

    from zedmap_gis.simulate import SimParams, simulate
    result = simulate("sim", SimParams(frames=12, strips=2, width=1024, height=768, seed=3))
    result.images, result.poses["SIM_0001.JPG"], result.dsm
    fixed_wing = simulate("fw", SimParams.fixed_wing(width=1024, height=768, relief_m=30))
"""

from ..products.grid import Grid
from .core import SimResult, marker_observations, scene_cell, simulate
from .fixedwing import airframe_rotation, plan_fixed_wing
from .flight import FrameState, make_camera
from .layout import generate_scene
from .objects import Building, Marker, Tree
from .params import SimParams
from .render import Renderer, cast_rays, warmup
from .scene import Scene
from .terrain import TerrainField

__all__ = [
    "Building",
    "FrameState",
    "Grid",
    "Marker",
    "Renderer",
    "Scene",
    "SimParams",
    "SimResult",
    "TerrainField",
    "Tree",
    "airframe_rotation",
    "cast_rays",
    "generate_scene",
    "make_camera",
    "marker_observations",
    "plan_fixed_wing",
    "scene_cell",
    "simulate",
    "warmup",
]
