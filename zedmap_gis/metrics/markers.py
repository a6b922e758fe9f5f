"""Marker accuracy (paper Eq. 4): markers triangulated with a run's final poses against their survey.

The markers come from a GCP list (:mod:`zedmap_gis.frames.gcp_list`), the poses
from a run's ``poses.json`` (:func:`read_poses`); triangulation is
:mod:`zedmap_gis.georef.markers`.

Eq. 4 (:func:`separation_errors`): for every pair of measured markers
(i, j), the horizontal separation ``d_xy = |(x_i, y_i) - (x_j, y_j)|`` and the
vertical separation ``d_z = |z_i - z_j|`` of the triangulated markers are
compared with those of the reference coordinates: error = ``|d_est - d_ref|``
(metres) and relative error = error / ``d_ref`` (percent), the latter only for
pairs whose reference separation is at least ``min_separation`` (1 m by
default; smaller ones are counted as skipped). The means are over pairs.
"""

from __future__ import annotations

import json
from itertools import combinations
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ZedmapError
from ..frames.gcp_list import GcpList, GcpObservation, parse_crs_line, parse_gcp_list
from ..georef.markers import PosedFrame, PoseSet, triangulate, triangulate_markers
from ..model import CameraModel, Pose


# --------------------------------------------------------------------------
# Final poses of a run
# --------------------------------------------------------------------------
def read_poses(path: str | Path) -> PoseSet:
    """Read final poses from a run folder (its ``poses.json``) or a poses JSON file.

    Format (written by the ``poses`` writer): ``{"crs": ..., "georeferenced": ...,
    "frames": [{"name", "index", "R" (world-to-camera), "C" (CRS metres),
    "camera" (CameraModel dict)}]}``; a top-level ``"camera"`` serves frames
    without their own (as in the simulator's ``truth/poses.json``).
    """
    p = Path(path)
    if p.is_dir():
        p = p / "poses.json"
        if not p.is_file():
            raise ZedmapError("run folder has no poses.json (run with the 'poses' writer)", path)
    if not p.is_file():
        raise ZedmapError("poses file not found", p)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ZedmapError(f"cannot read poses ({exc})", p) from None
    return pose_set_from_document(data, p)


def pose_set_from_document(data: Any, path: Path | None = None) -> PoseSet:
    """A :class:`PoseSet` from a parsed poses document (see :func:`read_poses`)."""
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list):
        raise ZedmapError("not a poses file: no 'frames' list", path)
    frames: dict[str, PosedFrame] = {}
    shared = data.get("camera")  # one camera for every frame (the simulator's truth/poses.json)
    for k, f in enumerate(data["frames"]):
        try:
            R = np.asarray(f["R"], dtype=float).reshape(3, 3)
            C = np.asarray(f["C"], dtype=float).reshape(3)
            cam = CameraModel.from_dict(f.get("camera") or shared)
            name = str(f["name"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ZedmapError(f"frame {k}: bad pose record ({type(exc).__name__}: {exc})", path) from None
        frames[name] = PosedFrame(name=name, pose=Pose(R=R, C=C), camera=cam, index=int(f.get("index", k)))
    control = data.get("ground_control") or []
    if not isinstance(control, list):
        raise ZedmapError("'ground_control' must be a list of marker names", path)
    return PoseSet(crs=data.get("crs"), frames=frames,
                   georeferenced=bool(data.get("georeferenced", data.get("crs") is not None)), path=path,
                   control=[str(c) for c in control])


# --------------------------------------------------------------------------
# Eq. 4
# --------------------------------------------------------------------------
def separation_errors(
    estimated: dict[str, np.ndarray], reference: dict[str, np.ndarray], min_separation: float = 1.0
) -> dict[str, Any]:
    """Paper Eq. 4 over every pair of markers present in both dicts (x, y, z metres).

    Per pair: reference and estimated horizontal / vertical separations,
    ``err_xy``/``err_z`` = |d_est - d_ref| (m) and ``rel_xy``/``rel_z`` (%,
    ``None`` when the reference separation is below ``min_separation`` m).
    Means: ``mean_err_xy``, ``mean_err_z`` over all pairs, ``mean_rel_xy``,
    ``mean_rel_z`` over the pairs with a relative error, with the counts.
    """
    names = sorted(set(estimated) & set(reference))
    pairs = []
    for a, b in combinations(names, 2):
        e_a, e_b = np.asarray(estimated[a], float), np.asarray(estimated[b], float)
        r_a, r_b = np.asarray(reference[a], float), np.asarray(reference[b], float)
        dxy_e = float(np.hypot(*(e_a[:2] - e_b[:2])))
        dxy_r = float(np.hypot(*(r_a[:2] - r_b[:2])))
        dz_e = float(abs(e_a[2] - e_b[2]))
        dz_r = float(abs(r_a[2] - r_b[2]))
        err_xy = abs(dxy_e - dxy_r)
        err_z = abs(dz_e - dz_r)
        pairs.append({
            "a": a, "b": b,
            "ref_xy": dxy_r, "est_xy": dxy_e, "err_xy": err_xy,
            "rel_xy": 100.0 * err_xy / dxy_r if dxy_r >= min_separation else None,
            "ref_z": dz_r, "est_z": dz_e, "err_z": err_z,
            "rel_z": 100.0 * err_z / dz_r if dz_r >= min_separation else None,
        })

    def mean(key: str) -> tuple[float, int]:
        v = [p[key] for p in pairs if p[key] is not None]
        return (float(np.mean(v)) if v else float("nan")), len(v)

    m_xy, _ = mean("err_xy")
    m_z, _ = mean("err_z")
    r_xy, n_rxy = mean("rel_xy")
    r_z, n_rz = mean("rel_z")
    return {
        "n_markers": len(names),
        "n_pairs": len(pairs),
        "min_separation": float(min_separation),
        "mean_err_xy": m_xy,
        "mean_err_z": m_z,
        "mean_rel_xy": r_xy,
        "mean_rel_z": r_z,
        "n_rel_xy": n_rxy,
        "n_rel_z": n_rz,
        "skipped_rel_xy": len(pairs) - n_rxy,
        "skipped_rel_z": len(pairs) - n_rz,
        "note": (f"relative errors skip pairs whose reference separation is below {min_separation:g} m"),
        "pairs": pairs,
    }


def evaluate_markers(gcp: GcpList, poses: PoseSet, min_separation: float = 1.0) -> dict[str, Any]:
    """Triangulate the markers with the final poses and compute Eq. 4 (see the module docstring).

    Also reports the absolute error of the measured markers (estimate minus
    reference: mean vector, horizontal and vertical RMSE, metres), which
    includes the run's georeferencing offset that Eq. 4 cancels.
    Markers named in ``poses.control`` (ground control points the run's
    georeference was fitted to, :mod:`zedmap_gis.georef.control`) are
    triangulated and listed with status ``"control"`` but left out of Eq. 4 and
    of the absolute error, so that both measure independent check points only.
    """
    tri = triangulate_markers(gcp, poses)
    used_control = sorted(set(poses.control) & set(tri))
    for k in used_control:
        if tri[k]["status"] == "measured":
            tri[k]["status"] = "control"
    est = {k: np.asarray(v["estimate"]) for k, v in tri.items() if v["status"] == "measured"}
    ref = {k: np.asarray(v["reference"]) for k, v in tri.items()}
    sep = separation_errors(est, ref, min_separation)
    errs = np.array([tri[k]["error"] for k in sorted(est)]) if est else np.zeros((0, 3))
    absolute: dict[str, Any] = {"n": len(errs)}
    if len(errs):
        absolute.update(
            mean=errs.mean(axis=0).tolist(),
            rmse_xy=float(np.sqrt(np.mean(np.sum(errs[:, :2] ** 2, axis=1)))),
            rmse_z=float(np.sqrt(np.mean(errs[:, 2] ** 2))),
        )
    warnings = []
    outside = [(k, o) for k, v in tri.items() for o in v.get("outside_image", [])]
    if outside:
        k, o = outside[0]
        w = poses.frames[o["image"]].camera
        warnings.append(
            f"{len(outside)} marker observation(s) outside their image, not used (first: {k} on line "
            f"{o['line']}, pixel {o['pixel'][0]:g}, {o['pixel'][1]:g} in {o['image']}, {w.width} x {w.height} px: "
            "measured on a resized copy?)")
    if not poses.georeferenced or poses.crs is None:
        warnings.append("the run is not georeferenced: horizontal/vertical separations are in its local frame")
    return {
        "gcp_list": str(gcp.path) if gcp.path else None,
        "crs": poses.crs,
        "gcp_crs": gcp.crs,
        "n_markers": len(gcp.markers),
        "n_measured": len(est),
        "unmeasured": sorted(k for k, v in tri.items() if v["status"] == "unmeasured"),
        "control": used_control,
        "markers": tri,
        "separations": sep,
        "absolute": absolute,
        "warnings": warnings,
    }


__all__ = [
    "GcpList",
    "GcpObservation",
    "PoseSet",
    "PosedFrame",
    "evaluate_markers",
    "parse_crs_line",
    "parse_gcp_list",
    "pose_set_from_document",
    "read_poses",
    "separation_errors",
    "triangulate",
    "triangulate_markers",
]
