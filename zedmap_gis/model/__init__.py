"""The data model passed between stages: plain data classes, no behaviour hidden.

Units and frames (see :mod:`zedmap_gis.geometry` for the conventions):
metres in the project's local world frame (project CRS minus
:attr:`LocalFrame.origin`), pixels in OpenCV's convention, world-to-camera
rotations ``R`` with camera centres ``C``.
"""

from .camera import CameraModel, Pose, pixel_ray_grid
from .cloud import CloudChunks, PointCloud, Products, Raster, cloud_chunks
from .depth import DepthMap, DepthRequest, View
from .frame import Attitude, Frame, GnssFix, LocalFrame
from .window import Anchors, BAStats, Cluster, Features, WindowResult

__all__ = [
    "Anchors",
    "Attitude",
    "BAStats",
    "CameraModel",
    "CloudChunks",
    "Cluster",
    "DepthMap",
    "DepthRequest",
    "Features",
    "Frame",
    "GnssFix",
    "LocalFrame",
    "PointCloud",
    "Pose",
    "Products",
    "Raster",
    "View",
    "WindowResult",
    "cloud_chunks",
    "pixel_ray_grid",
]
