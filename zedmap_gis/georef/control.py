"""Ground control points: surveyed markers that fix the final georeference.

The windowed bundle adjustment gives the reconstruction ("model frame") its
shape; GNSS fixes and gimbal attitudes then place it in the project frame
(:mod:`zedmap_gis.georef.similarity`), leaving the small common tilt, scale and
shift of their noise. Survey teams remove it with ground control points: markers
with surveyed coordinates, clicked in the images (OpenDroneMap's ``gcp_list.txt``).

Each control marker is triangulated with the final model-frame poses and cameras
(:mod:`zedmap_gis.georef.markers`) and becomes a point correspondence of the final
similarity, weighted by ``control.sigma_xy`` / ``control.sigma_z``. Markers named
in ``control.check_points`` are left out of the fit; the report evaluates Eq. 4
over the markers not used as control, so the check stays independent.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ZedmapError
from ..frames.gcp_list import GcpList, parse_gcp_list
from ..frames.intrinsics import camera_at_size
from ..model import CameraModel, Frame, LocalFrame, Pose
from .markers import PosedFrame, PoseSet, triangulate_markers
from .similarity import ControlObservation

MAX_REPROJECTION_PX = 5.0
"""A control marker whose observations disagree by more than this (RMS, full-resolution
pixels) after triangulation is not used (a mis-clicked or mislabelled observation)."""


@dataclass
class GroundControl:
    """A parsed GCP list and which of its markers control the georeference.

    ``check_points``: names kept out of the fit (each must be in the list).
    """

    gcp: GcpList
    check_points: set[str] = field(default_factory=set)
    sigma_xy: float = 0.03
    sigma_z: float = 0.05

    @property
    def control_names(self) -> list[str]:
        """Markers offered to the fit (every marker that is not a check point), sorted."""
        return sorted(set(self.gcp.markers) - self.check_points)


def load_ground_control(path: str | Path, check_points: list[str] | None = None,
                        sigma_xy: float = 0.03, sigma_z: float = 0.05) -> GroundControl:
    """Read a GCP list for ground control; unknown check-point names are an error
    naming the file (``ZedmapError``)."""
    gcp = parse_gcp_list(path)
    checks = {str(c).strip() for c in (check_points or []) if str(c).strip()}
    unknown = sorted(checks - set(gcp.markers))
    if unknown:
        known = ", ".join(sorted(gcp.markers)[:8])
        raise ZedmapError(f"check point(s) {', '.join(unknown)} not in the GCP list (it has {known})", path)
    if not set(gcp.markers) - checks:
        raise ZedmapError("every marker of the GCP list is a check point: none is left for control", path)
    return GroundControl(gcp=gcp, check_points=checks, sigma_xy=sigma_xy, sigma_z=sigma_z)


def control_observations(
    control: GroundControl,
    poses: dict[int, Pose],
    cameras: dict[int, CameraModel],
    frames: dict[int, Frame],
    local_frame: LocalFrame,
    log: Callable[[str], None] | None = None,
) -> tuple[list[ControlObservation], dict[str, dict[str, Any]]]:
    """The control markers triangulated in the model frame, paired with their surveyed
    positions in the project frame (CRS minus the local origin, metres).

    ``poses`` are model-frame poses (world-to-camera ``R``, centre ``C``) of the
    bundle-adjusted and localized frames, ``cameras`` their cameras in the flight's pixel
    grid (moved to a resized copy's own size, which its GCP-list pixels are in);
    ``log`` receives a one-line warning about observations outside their image.
    Returns the observations and, for every control marker, a record: ``status``
    (``"control"``, or ``"unused"`` with a ``reason``), ``n_views``,
    ``reprojection_px`` and ``max_angle_deg``.
    """
    if not local_frame.georeferenced or not local_frame.crs:
        raise ZedmapError("ground control needs a georeferenced run (GNSS): this one is in a local frame",
                          control.gcp.path)
    posed = {}
    for i, pose in poses.items():
        f, cam = frames.get(i), cameras.get(i)
        if f is None or cam is None:
            continue
        if f.file_size is not None:  # a resized copy: the GCP list has the file's own pixels
            cam = camera_at_size(cam, *f.file_size)
        posed[f.name] = PosedFrame(name=f.name, pose=pose, camera=cam, index=i)
    names = control.control_names
    sub = GcpList(crs=control.gcp.crs, path=control.gcp.path,
                  markers={k: control.gcp.markers[k] for k in names},
                  observations=[o for o in control.gcp.observations if o.name in names])
    tri = triangulate_markers(sub, PoseSet(crs=None, frames=posed, georeferenced=False))
    outside = [(k, o) for k, v in tri.items() for o in v.get("outside_image", [])]
    if outside and log is not None:
        k, o = outside[0]
        cam = posed[o["image"]].camera
        log(f"{control.gcp.path}: {len(outside)} control observation(s) outside their image, not used "
            f"(first: {k}, line {o['line']}, pixel {o['pixel'][0]:g}, {o['pixel'][1]:g} in {o['image']}, "
            f"{cam.width} x {cam.height} px: measured on a resized copy?)")
    surveyed = control.gcp.to_crs(local_frame.crs)
    out: list[ControlObservation] = []
    records: dict[str, dict[str, Any]] = {}
    for name in names:
        t = tri[name]
        rec: dict[str, Any] = {"n_views": t["n_views"], "n_observations": t["n_observations"]}
        if t["status"] != "measured":
            rec.update(status="unused", reason=t["reason"])
        elif t["reprojection_px"] > MAX_REPROJECTION_PX:
            rec.update(status="unused", reprojection_px=t["reprojection_px"],
                       reason=f"its observations disagree by {t['reprojection_px']:.1f} px RMS "
                              f"(more than {MAX_REPROJECTION_PX:g})")
        else:
            rec.update(status="control", reprojection_px=t["reprojection_px"], max_angle_deg=t["max_angle_deg"])
            out.append(ControlObservation(
                name=name, model=np.asarray(t["estimate"], dtype=float),
                world=local_frame.to_local(np.asarray(surveyed[name], dtype=float)[None])[0],
                sigma_xy=control.sigma_xy, sigma_z=control.sigma_z,
            ))
        records[name] = rec
    return out, records


def control_summary(
    control: GroundControl,
    records: dict[str, dict[str, Any]] | None,
    fit_stats: dict[str, Any],
    reject_k: float,
    error: str | None = None,
) -> dict[str, Any]:
    """What the report says of the ground control: the fit's ``control`` statistics (taken
    out of ``fit_stats``), the GCP list and check points, and, unless ``error`` (why no
    control point could be used), every control marker's record (from
    :func:`control_observations`) with its fit residual and final status, and ``names``,
    the points the fit used."""
    summary: dict[str, Any] = dict(fit_stats.pop("control", None) or {"points": 0, "used": 0})
    summary.update(gcp=str(control.gcp.path), check_points=sorted(control.check_points))
    if error is not None:
        summary["error"] = error
        return summary
    res = summary.pop("residuals", {})
    for name, rec in (records or {}).items():
        if name in res:
            rec.update(res[name])
            if not res[name]["used"]:
                rec["status"] = "rejected"
                rec["reason"] = f"more than {reject_k:g} sigmas off the others' fit"
        elif rec["status"] == "control":  # no fit was made (too few fixes and points)
            rec["status"] = "unused"
            rec["reason"] = f"not used: {fit_stats.get('status', 'no georeference')}"
    summary["markers"] = records or {}
    summary["names"] = sorted(n for n, r in (records or {}).items() if r["status"] == "control")
    return summary


def spread_markers(markers: dict[str, np.ndarray], n: int) -> list[str]:
    """``n`` marker names spread over the area: the one farthest from the markers' centre,
    then each time the one farthest (horizontally) from those chosen."""
    names = sorted(markers)
    if n >= len(names):
        return names
    xy = np.array([markers[k][:2] for k in names], dtype=float)
    chosen = [int(np.argmax(np.linalg.norm(xy - xy.mean(0), axis=1)))]
    while len(chosen) < n:
        d = np.min(np.linalg.norm(xy[:, None] - xy[chosen][None], axis=2), axis=1)
        d[chosen] = -1.0
        chosen.append(int(np.argmax(d)))
    return sorted(names[i] for i in chosen)


def choose_control_points(gcp: GcpList, n: int, min_views: int = 3) -> list[str]:
    """``n`` markers of ``gcp`` to use as control points, as a surveyor would pick them: among
    those observed in at least ``min_views`` images, spread over the area (:func:`spread_markers`)."""
    seen = {k: sum(o.name == k for o in gcp.observations) for k in gcp.markers}
    return spread_markers({k: v for k, v in gcp.markers.items() if seen[k] >= min_views}, n)


__all__ = [
    "MAX_REPROJECTION_PX",
    "GroundControl",
    "choose_control_points",
    "control_observations",
    "control_summary",
    "load_ground_control",
    "spread_markers",
]
