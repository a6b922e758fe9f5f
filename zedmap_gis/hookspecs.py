"""Hook specifications: the documented contract between the core and its plugins.

A plugin is a module (or object) registered with pluggy. Packages expose
plugins through the ``zedmap_gis`` entry-point group, built-in ones exactly
like third-party ones::

    # pyproject.toml of a third-party package
    [project.entry-points.zedmap_gis]
    my_depth = "my_package.zedmap_plugin"

    # my_package/zedmap_plugin.py
    from zedmap_gis import hookimpl
    from zedmap_gis.stages import DepthParams, Implementation

    @hookimpl
    def zedmap_gis_depth_models():
        return [Implementation("my-depth", "depth_model", "my_package.depth:MyDepth",
                               params=DepthParams, summary="...")]

Each hook returns a list of :class:`zedmap_gis.stages.Implementation` records;
the factory of a record is called as ``factory(params, context)`` and must
return an object following the stage's protocol in :mod:`zedmap_gis.stages`.
Names must be unique within a stage.
"""

from __future__ import annotations

import pluggy

from .stages import Implementation

PROJECT_NAME = "zedmap_gis"

hookspec = pluggy.HookspecMarker(PROJECT_NAME)
hookimpl = pluggy.HookimplMarker(PROJECT_NAME)


@hookspec
def zedmap_gis_frame_sources() -> list[Implementation]:
    """Frame sources (protocol :class:`~zedmap_gis.stages.FrameSource`).

    A source yields image paths in processing order: a folder read once
    (``folder``) or watched for new files (``watch``). A live source may
    yield :data:`~zedmap_gis.stages.PAUSE` when no new frame has come for a
    while; the open cluster is then mapped at once.
    """


@hookspec
def zedmap_gis_matchers() -> list[Implementation]:
    """Feature matchers (protocol :class:`~zedmap_gis.stages.Matcher`).

    Extract keypoints in full-resolution pixels from a downsampled grey image
    and return putative matches (ratio test + mutual check). The core does
    the geometric verification and the tracks.
    """


@hookspec
def zedmap_gis_bundle_adjusters() -> list[Implementation]:
    """Bundle-adjustment solvers (protocol :class:`~zedmap_gis.stages.BundleAdjuster`).

    Solve a :class:`~zedmap_gis.stages.BAProblem` (a window's cameras, fixed
    pose anchors, GNSS camera-centre priors in metres, points, pixel
    observations) by minimising Huber-robust reprojection error.
    """


@hookspec
def zedmap_gis_depth_models() -> list[Implementation]:
    """Dense depth models (protocol :class:`~zedmap_gis.stages.DepthModel`).

    Turn a :class:`~zedmap_gis.model.DepthRequest` (middle frame, neighbours,
    metric anchors with sigmas) into a :class:`~zedmap_gis.model.DepthMap`:
    z-depth in metres along the optical axis, NaN where unknown.
    """


@hookspec
def zedmap_gis_fusers() -> list[Implementation]:
    """Depth-map fusers (protocol :class:`~zedmap_gis.stages.Fuser`).

    Integrate each depth map as its cluster finishes and return a point
    cloud (model-frame metres, RGB): a :class:`~zedmap_gis.model.PointCloud`
    or, for clouds larger than memory, a
    :class:`~zedmap_gis.model.CloudChunks` store that the products stage
    reads one chunk at a time.
    """


@hookspec
def zedmap_gis_writers() -> list[Implementation]:
    """Product writers (protocol :class:`~zedmap_gis.stages.Writer`).

    Write :class:`~zedmap_gis.model.Products` to files (COG rasters, LAZ,
    GeoJSON, reports), atomically: temporary name first, then rename.
    """


@hookspec
def zedmap_gis_executors() -> list[Implementation]:
    """Executors of per-cluster depth and fusion tasks (protocol
    :class:`~zedmap_gis.stages.Executor`): serial, threads, or a cluster."""


STAGE_HOOKS = {
    "frame_source": "zedmap_gis_frame_sources",
    "matcher": "zedmap_gis_matchers",
    "bundle_adjuster": "zedmap_gis_bundle_adjusters",
    "depth_model": "zedmap_gis_depth_models",
    "fuser": "zedmap_gis_fusers",
    "writer": "zedmap_gis_writers",
    "executor": "zedmap_gis_executors",
}
