"""The final georeference of a finished flight: GNSS, attitudes and ground control together."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ..errors import ZedmapError
from ..model import CameraModel, Frame, LocalFrame, Pose
from .control import GroundControl, control_observations, control_summary
from .georeferencer import Georeferencer
from .project import control_frame
from .similarity import Similarity


@dataclass
class FinalGeoref:
    """The similarity model -> project frame, its statistics (with ``control`` when ground
    control was given) and the project frame the products are in."""

    similarity: Similarity
    stats: dict[str, Any]
    frame: LocalFrame | None


def final_georeference(
    georef: Georeferencer,
    frame: LocalFrame | None,
    control: GroundControl | None = None,
    poses: dict[int, Pose] | None = None,
    cameras: dict[int, CameraModel] | None = None,
    frames: dict[int, Frame] | None = None,
    crs: str | None = None,
    reject_k: float = 4.0,
    warn: Callable[[str], None] = lambda message: None,
) -> FinalGeoref:
    """Fit the final similarity from every posed frame's observation and, with ``control``,
    from the control markers triangulated with the model-frame ``poses`` and full-resolution
    ``cameras`` of the adjusted frames.

    A flight without GNSS (``frame`` not georeferenced) gets its project frame from the
    control points (:func:`~zedmap_gis.georef.project.control_frame`, in ``crs``).
    Ground control that cannot be used is reported through ``warn`` and in the
    statistics; the fit then rests on GNSS.
    """
    observations, records, error, project = None, None, None, frame
    if control is not None:
        try:
            if project is None:
                raise ZedmapError("ground control: no frame was placed", control.gcp.path)
            if not project.georeferenced:
                project = control_frame(control.gcp, crs)
            observations, records = control_observations(control, poses or {}, cameras or {}, frames or {},
                                                         project, log=warn)
        except ZedmapError as exc:
            warn(f"ground control not used: {exc}")
            error = str(exc)
    similarity, stats = georef.final(observations, reject_k)
    if control is not None:
        stats["control"] = control_summary(control, records, stats, reject_k, error)
        used = stats["control"].get("names")
        if used is not None and len(used) < 3:
            warn(f"{control.gcp.path}: only {len(used)} control point(s) triangulated: "
                 "the georeference rests mostly on GNSS")
    if project is not frame and stats.get("status") != "ok":
        project = frame  # control could not georeference the flight: it stays in its local frame
    return FinalGeoref(similarity=similarity, stats=stats, frame=project)
