"""Segments of a flight without GNSS, each georeferenced by the control points it sees.

Without GNSS nothing bridges a break in the pose chain: the windows after it
are solved in a model frame of their own (a new *segment*,
:attr:`~zedmap_gis.model.WindowResult.segment`). Ground control points that a
segment's frames see fix its similarity to the project frame on their own
(three or more); a segment that sees fewer cannot be placed and is left out
of the georeferenced products.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from ..errors import ZedmapError
from ..model import CameraModel, Frame, LocalFrame, Pose, WindowResult
from .control import GroundControl, control_observations
from .similarity import Similarity, estimate_similarity


@dataclass
class SegmentGeoref:
    """One segment: its windows (cluster ids), and its similarity model -> project frame
    (``None`` when it could not be georeferenced: ``reason``)."""

    segment: int
    clusters: list[int]
    frames: int
    similarity: Similarity | None = None
    stats: dict[str, Any] = field(default_factory=dict)
    reason: str = ""


def segments_of(windows: list[WindowResult]) -> dict[int, list[WindowResult]]:
    """The solved (not fallback) windows by segment, in order."""
    out: dict[int, list[WindowResult]] = {}
    for w in windows:
        if not w.fallback:
            out.setdefault(w.segment, []).append(w)
    return out


def georeference_segments(
    windows: list[WindowResult],
    control: GroundControl,
    frames: dict[int, Frame],
    project: LocalFrame,
    poses_of: Callable[[list[WindowResult]], dict[int, Pose]],
    cameras_of: Callable[[list[WindowResult]], dict[int, CameraModel]],
    reject_k: float = 4.0,
    warn: Callable[[str], None] = lambda message: None,
) -> list[SegmentGeoref]:
    """Each segment's similarity from the control points triangulated with its own poses
    (model frame; ``poses_of`` / ``cameras_of`` give a set of windows' poses and
    full-resolution cameras) into ``project``."""
    out = []
    for seg, ws in segments_of(windows).items():
        poses = poses_of(ws)
        rec = SegmentGeoref(segment=seg, clusters=[w.cluster for w in ws], frames=len(poses))
        try:
            obs, _ = control_observations(control, poses, cameras_of(ws), frames, project, log=warn)
        except ZedmapError as exc:
            obs, rec.reason = [], str(exc)
        if len(obs) < 3:
            rec.reason = rec.reason or f"it sees {len(obs)} control point(s), 3 are needed"
            out.append(rec)
            continue
        sim, stats = estimate_similarity([], control.sigma_xy, control.sigma_z, control=obs, control_k=reject_k)
        if stats.get("status") != "ok":
            rec.reason = f"its control points give no similarity ({stats.get('status')})"
        else:
            rec.similarity, rec.stats = sim, stats
        out.append(rec)
    return out
