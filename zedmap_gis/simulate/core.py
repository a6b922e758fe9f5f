"""``simulate()``: generate a world, fly over it, write frames, side files and truth."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..georef.crs import GeoConverter, crs_string, resolve_crs
from ..model import CameraModel, Pose
from ..progress import Progress, silent
from .fixedwing import plan_fixed_wing
from .flight import (
    FrameState,
    finalize_flight,
    footprint_bounds,
    inner_box,
    make_camera,
    plan_flight,
)
from .image import finish_frame
from .layout import generate_scene
from .objects import Marker
from .params import SimParams
from .render import Renderer, cast_rays
from .scene import Scene
from .write import (
    geodetic,
    write_camera,
    write_depth,
    write_frame,
    write_gcp_list,
    write_gnss,
    write_markers,
    write_poses,
    write_truth_rasters,
)


@dataclass
class SimResult:
    """Everything :func:`simulate` wrote, and the truth it wrote it from.

    Paths are absolute. ``poses`` are the true poses by frame name (CRS
    metres, world-to-camera ``R``); ``gnss`` the reported positions (CRS
    metres) or ``None``; ``camera_json`` ``None`` when no camera file was
    written; ``observations`` the marker sightings
    ``(marker id, frame name, u, v)`` in distorted pixels (OpenCV
    convention); ``gsd`` the nominal ground sample distance (m/pixel at
    the take-off elevation), ``cell`` the truth rasters' cell size (m).
    """

    out_dir: Path
    images_dir: Path
    images: list[Path]
    frame_names: list[str]
    gnss_csv: Path | None
    camera_json: Path | None
    gcp_list: Path
    truth_dir: Path
    poses_json: Path
    dsm: Path | None
    ortho: Path | None
    depth: dict[str, Path]
    markers_csv: Path
    crs: str
    camera: CameraModel
    poses: dict[str, Pose]
    gnss: dict[str, np.ndarray | None]
    gsd: float
    cell: float
    markers: list[Marker]
    observations: list[tuple[str, str, float, float]]
    takeoff: tuple[float, float, float]
    params: SimParams
    frames: list[FrameState] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    scene: Scene | None = None


def scene_cell(params: SimParams) -> float:
    """Cell size (m) of the height field and truth rasters: ``scene_resolution_m``, or GSD / 2
    (a fixed-wing's: 3/4 GSD) rounded down to half a millimetre."""
    if params.scene_resolution_m is not None:
        return float(params.scene_resolution_m)
    share = 0.75 if params.is_fixed_wing else 0.5
    return max(0.002, math.floor(params.gsd_m * share * 2000.0) / 2000.0)


def marker_observations(
    scene: Scene, frames: list[FrameState], camera: CameraModel, tolerance: float = 0.03
) -> list[tuple[Marker, str, float, float]]:
    """Sightings of every marker: projected through the true pose, inside the frame and
    not hidden (a ray from the camera reaches within ``tolerance`` m of the marker)."""
    out: list[tuple[Marker, str, float, float]] = []
    if not scene.markers:
        return out
    X = np.array([[m.x, m.y, m.z] for m in scene.markers])
    for f in frames:
        Xc = (X - f.C) @ f.R.T
        front = Xc[:, 2] > 0.1
        uv = np.full((len(X), 2), np.nan)
        uv[front] = camera.project(Xc[front])
        inside = front & (uv[:, 0] >= 0) & (uv[:, 0] <= camera.width - 1) & (uv[:, 1] >= 0) & (
            uv[:, 1] <= camera.height - 1
        )
        if not inside.any():
            continue
        idx = np.flatnonzero(inside)
        d = X[idx] - f.C
        t, _kind, hits = cast_rays(scene, np.repeat(f.C[None], len(idx), 0), d)
        ok = np.isfinite(t) & (np.linalg.norm(hits - X[idx], axis=1) < tolerance)
        for k, i in enumerate(idx):
            if ok[k]:
                out.append((scene.markers[i], f.name, float(uv[i, 0]), float(uv[i, 1])))
    return out


def simulate(
    out_dir: str | Path,
    params: SimParams | None = None,
    progress: Progress | None = None,
    *,
    keep_scene: bool = False,
) -> SimResult:
    """Simulate a flight and write it to ``out_dir`` (see :mod:`zedmap_gis.simulate`).

    Writes ``images/*.JPG``, ``gnss.csv`` (unless ``params.gnss`` is false),
    ``camera.json`` (unless ``params.write_camera_file`` is false),
    ``gcp_list.txt`` and ``truth/`` (``poses.json``,
    ``dsm.tif``, ``ortho.tif``, ``depth/*.npy``, ``markers.csv``). The same
    parameters (seed included) give byte-identical files. ``keep_scene``
    keeps the generated world (about 10 bytes per cell) in the result.
    Raises :class:`zedmap_gis.errors.ZedmapError` for invalid parameters.
    """
    p = (params or SimParams()).validate()
    progress = progress or silent()
    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    out = Path(out_dir).resolve()
    images_dir = out / "images"
    truth = out / "truth"
    depth_dir = truth / "depth"
    for d in (images_dir, truth) + ((depth_dir,) if p.write_depth else ()):
        d.mkdir(parents=True, exist_ok=True)

    seeds = np.random.SeedSequence(int(p.seed)).spawn(4)
    rng_flight, rng_scene, rng_reports, rng_image = (np.random.default_rng(s) for s in seeds)
    crs = resolve_crs(p.crs)
    crs_name = crs_string(crs)
    conv = GeoConverter(crs)
    centre = conv.to_projected(p.center_lat, p.center_lon, 0.0)[0]
    centre_xy = (round(float(centre[0]), -1), round(float(centre[1]), -1))
    camera = make_camera(p)
    gsd = p.gsd_m
    cell = scene_cell(p)

    # Plan, then the world under it.
    t = time.perf_counter()
    plan = plan_fixed_wing if p.is_fixed_wing else plan_flight
    frames = plan(p, camera, centre_xy, rng_flight)
    drop = p.terrain_relief_m + p.relief_m + 3.0 * p.position_jitter_m[1] + 1.0
    xmin, ymin, xmax, ymax = footprint_bounds(frames, camera, drop, p.view_limit)
    m = p.margin_m
    bounds = (xmin - m, ymin - m, xmax + m, ymax + m)
    inner = inner_box(frames, camera, p.altitude_m)
    scene = generate_scene(bounds, cell, p, rng_scene, inner=inner,
                           takeoff_xy=(float(frames[0].C[0]), float(frames[0].C[1])),
                           crs=crs_name)
    timings["scene_geometry_s"] = time.perf_counter() - t
    t = time.perf_counter()
    scene.shade_albedo()
    timings["scene_texture_s"] = time.perf_counter() - t
    finalize_flight(frames, scene.takeoff[2], p, rng_reports)

    t = time.perf_counter()
    renderer = Renderer(scene, camera, p.supersample)
    timings["renderer_setup_s"] = time.perf_counter() - t

    _remove_stale(out, p, [f.name for f in frames])

    # Frames.
    images: list[Path] = []
    depth_paths: dict[str, Path] = {}
    render_s = 0.0
    write_s = 0.0
    progress.start("simulate", total=len(frames), desc="simulating frames")
    try:
        for f in frames:
            t = time.perf_counter()
            rgb, depth = renderer.render(Pose(f.R, f.C))
            gain = 2.0 ** float(rng_image.normal(0.0, p.exposure_sigma_ev)) \
                if p.exposure_sigma_ev > 0 else 1.0
            v_cam = f.R @ f.velocity
            img = finish_frame(rgb, rng_image, gain=gain, blur_px=p.motion_blur_px,
                               blur_dir=(float(v_cam[0]), float(v_cam[1])),
                               noise_sigma=p.noise_sigma)
            f.extra["exposure_gain"] = gain
            render_s += time.perf_counter() - t
            t = time.perf_counter()
            latlon = geodetic(conv, f.gnss) if f.gnss is not None else None
            path = write_frame(images_dir / f.name, img, f, camera, latlon, p.jpeg_quality,
                               exposure_s=gain / 1000.0, style=p.exif_kind,
                               focal_plane=p.focal_plane_exif)
            images.append(path)
            if p.write_depth:
                dpath = depth_dir / (Path(f.name).stem + ".npy")
                write_depth(dpath, depth)
                depth_paths[f.name] = dpath
            write_s += time.perf_counter() - t
            progress.update("simulate", 1, f.name)
    finally:
        progress.finish("simulate")
    timings["render_s"] = render_s
    timings["render_per_frame_s"] = render_s / len(frames)
    timings["write_frames_s"] = write_s

    # Side files and truth.
    t = time.perf_counter()
    gnss_csv = write_gnss(out / "gnss.csv", frames, conv, heading=not p.is_fixed_wing) \
        if p.gnss else None
    camera_json = write_camera(out / "camera.json", camera) if p.write_camera_file else None
    observations = marker_observations(scene, frames, camera)
    gcp_list = write_gcp_list(out / "gcp_list.txt", crs_name, observations)
    markers_csv = write_markers(truth / "markers.csv", scene.markers)
    dsm = ortho = None
    if p.write_truth_rasters:
        dsm, ortho = write_truth_rasters(truth, scene)
    poses_json = write_poses(truth / "poses.json", _poses_document(p, scene, frames, camera,
                                                                   crs_name, gsd, cell))
    timings["write_truth_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t_all

    return SimResult(
        out_dir=out,
        images_dir=images_dir,
        images=images,
        frame_names=[f.name for f in frames],
        gnss_csv=gnss_csv,
        camera_json=camera_json,
        gcp_list=gcp_list,
        truth_dir=truth,
        poses_json=poses_json,
        dsm=dsm,
        ortho=ortho,
        depth=depth_paths,
        markers_csv=markers_csv,
        crs=crs_name,
        camera=camera,
        poses={f.name: Pose(f.R.copy(), f.C.copy()) for f in frames},
        gnss={f.name: (None if f.gnss is None else f.gnss.copy()) for f in frames},
        gsd=gsd,
        cell=cell,
        markers=list(scene.markers),
        observations=[(mk.id, name, u, v) for mk, name, u, v in observations],
        takeoff=scene.takeoff,
        params=p,
        frames=frames,
        timings=timings,
        scene=scene if keep_scene else None,
    )


def _remove_stale(out: Path, p: SimParams, names: list[str]) -> None:
    """Delete files an earlier simulation into ``out`` wrote and this one will not rewrite
    (frames and depth maps with this name prefix, a GNSS CSV, a camera file, truth rasters)."""
    keep = set(names)
    stems = {Path(n).stem for n in names} if p.write_depth else set()
    for f in (out / "images").glob(f"{p.name_prefix}*.JPG"):
        if f.name not in keep:
            f.unlink()
    depth_dir = out / "truth" / "depth"
    if depth_dir.is_dir():
        for f in depth_dir.glob(f"{p.name_prefix}*.npy"):
            if f.stem not in stems:
                f.unlink()
    stale = [] if p.gnss else [out / "gnss.csv"]
    if not p.write_camera_file:
        stale.append(out / "camera.json")
    if not p.write_truth_rasters:
        stale += [out / "truth" / "dsm.tif", out / "truth" / "ortho.tif"]
    for f in stale:
        if f.is_file():
            f.unlink()


def _poses_document(
    p: SimParams, scene: Scene, frames: list[FrameState], camera: CameraModel, crs: str,
    gsd: float, cell: float,
) -> dict[str, Any]:
    g = scene.grid
    return {
        "crs": crs,
        "camera": camera.to_dict(),
        "seed": p.seed,
        "gsd": gsd,
        "cell": cell,
        "takeoff": list(scene.takeoff),
        "conventions": (
            "C: camera centre in the CRS (easting, northing, up; m); R: world-to-camera rotation "
            "(OpenCV camera frame: x right, y down, z forward), X_cam = R (X - C); yaw/pitch/roll "
            "as zedmap_gis.geometry.rotation_from_ypr (pitch -90 = nadir); body: a fixed-wing's "
            "true airframe (heading, nose-up pitch, right-wing-down roll) in degrees, the camera "
            "fixed to it; phase: strip or turn; depth maps: z-depth (m) along the optical axis in "
            "the distorted pixel grid, NaN = nothing hit (with a far ground, rays beyond the "
            "scene's grid hit the bare ground continued, which the true DSM does not hold)"
        ),
        "frames": [
            {
                "name": f.name,
                "index": f.index,
                "strip": f.strip,
                "time": f.time.isoformat(),
                "C": f.C.tolist(),
                "R": np.asarray(f.R).tolist(),
                "yaw": f.yaw,
                "pitch": f.pitch,
                "roll": f.roll,
                "gnss": None if f.gnss is None else f.gnss.tolist(),
                "gimbal": list(f.gimbal),
                "flight": list(f.flight),
                "relative_altitude": f.relative_altitude,
                "velocity": f.velocity.tolist(),
                "phase": f.phase,
                "body": None if f.body is None else list(f.body),
                "exposure_gain": f.extra.get("exposure_gain", 1.0),
                "depth": f"depth/{Path(f.name).stem}.npy" if p.write_depth else None,
            }
            for f in frames
        ],
        "scene": {
            # The file's "y0" is the grid's north edge (Grid.y1): the poses.json format is unchanged.
            "grid": {"x0": g.x0, "y0": g.y1, "cell": g.cell, "rows": g.rows, "cols": g.cols},
            "bounds": list(g.bounds),
            "z_range": list(scene.z_range),
            "buildings": [b.to_dict() for b in scene.buildings],
            "trees": len(scene.trees),
            "markers": [mk.to_dict() for mk in scene.markers],
            "far_ground": scene.far is not None,
            **scene.info,
        },
        "params": p.to_dict(),
    }
