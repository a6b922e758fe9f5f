"""Ground-control markers: GCP-list parsing, triangulation with final poses, paper Eq. 4.

GCP list (OpenDroneMap's ``gcp_list.txt``): the first non-comment line is the
CRS of the marker coordinates (``EPSG:32633``, ``WGS84 UTM 33N``, a proj
string or WKT); every other line is
``geo_x geo_y geo_z im_x im_y image_name [gcp_name] [extra fields...]``
with ``#`` starting a comment. Coordinates are metres in that CRS (longitude,
latitude in degrees for a geographic CRS; heights are never transformed);
``im_x im_y`` are pixels of the full-resolution image in OpenCV's convention
(centre of the top-left pixel at 0, 0). Lines without a name are grouped by
their coordinates.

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
import math
import re
from dataclasses import dataclass, field
from itertools import combinations
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ZedmapError
from ..model import CameraModel, Pose


# --------------------------------------------------------------------------
# GCP list
# --------------------------------------------------------------------------
@dataclass
class GcpObservation:
    """One image observation of a marker: pixel (u, v) in image ``image`` (file name)."""

    name: str
    image: str
    uv: np.ndarray
    line: int


@dataclass
class GcpList:
    """A parsed GCP list: marker reference coordinates (in ``crs``) and their observations."""

    crs: str
    path: Path | None
    markers: dict[str, np.ndarray] = field(default_factory=dict)
    observations: list[GcpObservation] = field(default_factory=list)

    def to_crs(self, target: str | None) -> dict[str, np.ndarray]:
        """Marker coordinates (x, y, z) in ``target`` (metres; z passed through)."""
        if target is None or _same_crs(self.crs, target):
            return {k: v.copy() for k, v in self.markers.items()}
        from pyproj import Transformer

        tr = Transformer.from_crs(self.crs, target, always_xy=True)
        out = {}
        for k, v in self.markers.items():
            x, y = tr.transform(v[0], v[1])
            out[k] = np.array([float(x), float(y), float(v[2])])
        return out


_UTM_RE = re.compile(r"^\s*WGS\s*-?\s*84\s+UTM\s+(\d{1,2})\s*([NS])\s*$", re.IGNORECASE)


def parse_crs_line(text: str) -> str:
    """A CRS line of a GCP list to a pyproj-readable string; ``ValueError`` if unknown."""
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    t = text.strip()
    m = _UTM_RE.match(t)
    if m:
        zone = int(m.group(1))
        if not 1 <= zone <= 60:
            raise ValueError(f"UTM zone {zone} out of range")
        return f"EPSG:{(32600 if m.group(2).upper() == 'N' else 32700) + zone}"
    try:
        crs = CRS.from_user_input(t)
    except CRSError as exc:
        raise ValueError(str(exc).splitlines()[0]) from None
    code = crs.to_epsg()
    return f"EPSG:{code}" if code is not None else crs.to_wkt()


def parse_gcp_list(path: str | Path) -> GcpList:
    """Read an OpenDroneMap GCP list; errors are one line naming the file and line."""
    path = Path(path)
    if not path.is_file():
        raise ZedmapError("GCP list not found", path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise ZedmapError(f"cannot read GCP list ({exc})", path) from None
    crs: str | None = None
    gl: GcpList | None = None
    seen: dict[str, tuple[np.ndarray, int]] = {}
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if crs is None:
            try:
                crs = parse_crs_line(line)
            except ValueError as exc:
                raise ZedmapError(f"line {lineno}: unknown CRS {line!r} ({exc})", path) from None
            gl = GcpList(crs=crs, path=path)
            continue
        parts = line.split()
        if len(parts) < 6:
            raise ZedmapError(
                f"line {lineno}: expected 'geo_x geo_y geo_z im_x im_y image_name [gcp_name]', "
                f"got {len(parts)} field(s)", path)
        try:
            vals = [float(p) for p in parts[:5]]
        except ValueError:
            raise ZedmapError(f"line {lineno}: the first five fields must be numbers: {line!r}", path) from None
        if not all(math.isfinite(v) for v in vals):
            raise ZedmapError(f"line {lineno}: coordinates must be finite numbers", path)
        geo = np.array(vals[:3])
        uv = np.array(vals[3:5])
        image = parts[5]
        name = parts[6] if len(parts) > 6 else f"{geo[0]:.3f}_{geo[1]:.3f}_{geo[2]:.3f}"
        if name in seen:
            prev, prev_line = seen[name]
            if np.max(np.abs(prev - geo)) > 1e-6:
                raise ZedmapError(
                    f"line {lineno}: marker {name!r} has coordinates different from line {prev_line}", path)
        else:
            seen[name] = (geo, lineno)
            assert gl is not None
            gl.markers[name] = geo
        assert gl is not None
        gl.observations.append(GcpObservation(name=name, image=image, uv=uv, line=lineno))
    if gl is None:
        raise ZedmapError("GCP list is empty (no CRS line)", path)
    if not gl.observations:
        raise ZedmapError("GCP list has a CRS line but no observations", path)
    return gl


# --------------------------------------------------------------------------
# Final poses of a run
# --------------------------------------------------------------------------
@dataclass
class PosedFrame:
    """A frame with its final pose in CRS metres and its full-resolution camera."""

    name: str
    pose: Pose
    camera: CameraModel
    index: int = -1


@dataclass
class PoseSet:
    """Final poses of a run (``OUT/poses.json``): CRS, frames by file name, and the
    markers the run's georeference was fitted to (``control``, ground control points)."""

    crs: str | None
    frames: dict[str, PosedFrame]
    georeferenced: bool = True
    path: Path | None = None
    control: list[str] = field(default_factory=list)

    def find(self, image: str) -> PosedFrame | None:
        """The frame of an image name (exact, then base name, then case-insensitive)."""
        if image in self.frames:
            return self.frames[image]
        base = Path(image.replace("\\", "/")).name
        if base in self.frames:
            return self.frames[base]
        low = base.lower()
        for k, v in self.frames.items():
            if k.lower() == low:
                return v
        return None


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
# Triangulation
# --------------------------------------------------------------------------
def triangulate(
    rays: np.ndarray, poses: list[Pose], iterations: int = 10
) -> tuple[np.ndarray, np.ndarray]:
    """A point from two or more views.

    ``rays`` (M, 2) undistorted normalised image coordinates (x/z, y/z) of
    the observations, ``poses`` the M camera poses (world-to-camera ``R``,
    centre ``C``, metres). Linear (DLT) solution in coordinates centred on the
    cameras, refined by Gauss-Newton on the normalised reprojection error.
    Returns (X (3,), residuals (M, 2) normalised).
    """
    M = len(poses)
    if M < 2:
        raise ValueError("triangulation needs at least two views")
    centre = np.mean([p.C for p in poses], axis=0)
    A = np.zeros((2 * M, 4))
    for k, (xy, p) in enumerate(zip(rays, poses)):
        P = np.hstack([p.R, (-p.R @ (p.C - centre))[:, None]])
        A[2 * k] = xy[0] * P[2] - P[0]
        A[2 * k + 1] = xy[1] * P[2] - P[1]
    _, _, Vt = np.linalg.svd(A)
    h = Vt[-1]
    if abs(h[3]) < 1e-12:
        X = centre + h[:3] * 1e6
    else:
        X = centre + h[:3] / h[3]

    def residual(Xw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = np.zeros(2 * M)
        J = np.zeros((2 * M, 3))
        for k, (xy, p) in enumerate(zip(rays, poses)):
            q = p.R @ (Xw - p.C)
            z = q[2]
            u, v = q[0] / z, q[1] / z
            r[2 * k], r[2 * k + 1] = u - xy[0], v - xy[1]
            J[2 * k] = (p.R[0] - u * p.R[2]) / z
            J[2 * k + 1] = (p.R[1] - v * p.R[2]) / z
        return r, J

    r, J = residual(X)
    cost = float(r @ r)
    for _ in range(iterations):
        try:
            step = np.linalg.lstsq(J, -r, rcond=None)[0]
        except np.linalg.LinAlgError:
            break
        Xn = X + step
        rn, Jn = residual(Xn)
        cn = float(rn @ rn)
        if not math.isfinite(cn) or cn > cost:
            break
        X, r, J, cost = Xn, rn, Jn, cn
        if np.linalg.norm(step) < 1e-10 * (1.0 + np.linalg.norm(X - centre)):
            break
    return X, r.reshape(M, 2)


def triangulate_markers(gcp: GcpList, poses: PoseSet) -> dict[str, dict[str, Any]]:
    """Every marker of ``gcp`` triangulated with the final ``poses`` (CRS metres).

    An observation outside its image (full-resolution pixels, e.g. clicked on a
    resized copy) is not used; it is listed in ``outside_image`` (image, GCP-list
    line, pixel).

    Returns per marker: ``status`` (``"measured"`` or ``"unmeasured"`` with a
    ``reason``), ``n_views`` (posed observations), ``n_observations`` (all),
    ``estimate`` and ``reference`` (x, y, z in the poses' CRS), ``error``
    (estimate - reference, metres), ``reprojection_px`` (RMS, full-resolution
    pixels) and ``max_angle_deg`` (largest angle between two rays).
    """
    ref = gcp.to_crs(poses.crs)
    by_marker: dict[str, list[GcpObservation]] = {}
    for o in gcp.observations:
        by_marker.setdefault(o.name, []).append(o)
    out: dict[str, dict[str, Any]] = {}
    for name in gcp.markers:
        obs = by_marker.get(name, [])
        views: list[tuple[PosedFrame, np.ndarray]] = []
        used: set[str] = set()
        outside = []
        for o in obs:
            pf = poses.find(o.image)
            if pf is None or pf.name in used:
                continue
            w, h = pf.camera.width, pf.camera.height
            if not (-0.5 <= o.uv[0] <= w - 0.5 and -0.5 <= o.uv[1] <= h - 0.5):
                outside.append({"image": pf.name, "line": o.line, "pixel": o.uv.tolist()})
                continue
            used.add(pf.name)
            views.append((pf, o.uv))
        rec: dict[str, Any] = {"n_observations": len(obs), "n_views": len(views),
                               "reference": ref[name].tolist()}
        if outside:
            rec["outside_image"] = outside
        if len(views) < 2:
            rec.update(status="unmeasured",
                       reason=f"seen in {len(views)} posed frame(s), triangulation needs 2")
            out[name] = rec
            continue
        rays = np.array([pf.camera.pixel_rays(uv[None])[0, :2] for pf, uv in views])
        pose_list = [pf.pose for pf, _ in views]
        X, res = triangulate(rays, pose_list)
        depths = [float((p.R @ (X - p.C))[2]) for p in pose_list]
        if min(depths) <= 0 or not np.all(np.isfinite(X)):
            rec.update(status="unmeasured", reason="triangulated behind a camera (inconsistent observations)")
            out[name] = rec
            continue
        f = np.array([[pf.camera.fx, pf.camera.fy] for pf, _ in views])
        rp = float(np.sqrt(np.mean(np.sum((res * f) ** 2, axis=1))))
        rays_w = np.array([X - p.C for p in pose_list])
        rays_w /= np.linalg.norm(rays_w, axis=1, keepdims=True)
        cosmin = float(np.clip(np.min(rays_w @ rays_w.T), -1.0, 1.0))
        rec.update(status="measured", estimate=X.tolist(), error=(X - ref[name]).tolist(),
                   reprojection_px=rp, max_angle_deg=math.degrees(math.acos(cosmin)),
                   images=[pf.name for pf, _ in views])
        out[name] = rec
    return out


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
    georeference was fitted to, :mod:`zedmap_gis.control`) are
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


def _same_crs(a: str | None, b: str | None) -> bool:
    if a is None or b is None:
        return True
    if a == b:
        return True
    from pyproj import CRS

    return CRS.from_user_input(a) == CRS.from_user_input(b)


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
