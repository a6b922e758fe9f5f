"""Error budget of the DSM on a simulated flight: how much of it the depth maps cause.

The same flight is mapped three times with the default pipeline; only the
depth maps differ (the bundle adjustment, the georeferencing, the fusion and
the products are the same code on the same frames):

* ``stereo``: the default depth backend, as a user runs it;
* ``oracle-on-stereo-pixels``: the simulator's true depth, but only on the
  pixels where stereo gave a depth (the stereo's holes kept);
* ``oracle``: the simulator's true depth on every pixel that sees the scene;
* ``direct``: no pipeline at all, the reference point: the true depth maps of
  the frames the pipeline fused, placed with the true poses and rasterised
  with the max rule on the oracle DSM's grid, compared without alignment.

The true depth maps are z-depth in metres of the simulated world; they are
brought into the run's model frame (metric up to the GNSS-derived scale) by
the median ratio of the stereo depth to the true depth on the pixels both
have. Each DSM is compared with the true DSM after a similarity alignment
(:func:`zedmap_gis.metrics.compare_dsm`, on the DSM's own cells), and the
height errors are split by the distance of the cell to the nearest height
step of the truth (cells on a step, the next cell, farther). What the
``oracle`` run still shows is what fusion and products cost; the gap to
``stereo`` is the depth maps'.

Prints a table and writes ``benchmarks/results/error_budget.json``::

    python benchmarks/bench_error_budget.py                  # the demo flight, 12 frames
    python benchmarks/bench_error_budget.py --frames 6 --strips 1 --width 480   # quick
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "benchmarks" / "results" / "error_budget.json"
VARIANTS = ("stereo", "oracle-on-stereo-pixels", "oracle")  # then "direct", from the oracle's frames


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=12, help="simulated frames (the demo's 12)")
    p.add_argument("--strips", type=int, default=2, help="simulated strips")
    p.add_argument("--width", type=int, default=1024, help="simulated frame width, pixels")
    p.add_argument("--seed", type=int, default=0, help="simulator seed")
    p.add_argument("--dsm-cell", type=float, default=0.0, help="DSM cell, metres (0 = the default, about 2 GSD)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON result file")
    p.add_argument("--keep", type=Path, default=None, help="keep the flight and the runs here")
    return p.parse_args(argv)


def oracle_plugin(truth_depths: list[Path], on_stereo_pixels: bool) -> object:
    """A plugin object registering the ``oracle`` depth backend: the stereo backend's
    depth map with its values replaced by the simulator's (``truth_depths[i]`` for the
    run's frame ``i``)."""
    from zedmap_plugins.depth.stereo.backend import StereoDepth
    from zedmap_plugins.depth.stereo.params import StereoParams

    from zedmap_gis.hookspecs import hookimpl
    from zedmap_gis.stages import Implementation

    class OracleDepth(StereoDepth):
        def predict(self, request: Any) -> Any:
            dm = super().predict(request)
            true = np.load(truth_depths[dm.frame]).astype(np.float32)
            if true.shape != dm.depth.shape:
                raise ValueError(f"true depth {truth_depths[dm.frame]} is {true.shape}, the depth map "
                                 f"{dm.depth.shape}: simulate at the processing width")
            both = np.isfinite(dm.depth) & np.isfinite(true) & (true > 0)
            scale = np.float32(np.median(dm.depth[both] / true[both])) if both.any() else np.float32(1.0)
            keep = np.isfinite(dm.depth) if on_stereo_pixels else np.isfinite(true)
            dm.depth = np.where(keep, true * scale, np.nan).astype(np.float32)
            dm.confidence = np.isfinite(dm.depth).astype(np.float32)
            dm.backend = "oracle"
            return dm

    class Plugin:
        @hookimpl
        def zedmap_gis_depth_models(self) -> list[Implementation]:
            return [Implementation(name="oracle", stage="depth_model", factory=OracleDepth, params=StereoParams,
                                   summary="the simulator's true depth (benchmark only)")]

    return Plugin()


def assess(dsm_path: Path, truth_dsm: Path, align: str = "similarity") -> dict[str, Any]:
    """Shape error of one DSM against the truth, split by distance to the truth's height steps."""
    from zedmap_gis.io import read_raster
    from zedmap_gis.metrics import compare_dsm

    est, ref = read_raster(dsm_path), read_raster(truth_dsm)
    res = compare_dsm(est, ref, align=align)
    bands = res["by_step_distance"]
    a = res["aligned"]
    return {"rmse_m": a["rmse"], "nmad_m": a["nmad"], "abs_p95_m": a["abs_p95"],
            "completeness": res["completeness"], "align": align,
            "rotation_deg": res.get("search", {}).get("rotation_deg", 0.0),
            "scale": res.get("search", {}).get("scale", 1.0), "by_step_distance": bands}


def direct_dsm(sim: Any, frames: list[str], truth_depths: dict[str, Path], like: Path, out: Path) -> Path:
    """The DSM of the true depth maps of ``frames`` with the true poses (max rule, CRS
    heights, metres) on the grid of the DSM ``like``, written to ``out``."""
    from zedmap_gis.io import read_raster, write_cog
    from zedmap_gis.model import Raster, pixel_ray_grid
    from zedmap_gis.products.dsm import MaxRaster
    from zedmap_gis.products.grid import Grid

    ref = read_raster(like)
    t = ref.transform
    rows, cols = ref.data.shape[-2:]
    acc = MaxRaster(Grid(x0=t.c, y1=t.f, cell=t.a, rows=rows, cols=cols))
    for name in frames:
        depth = np.load(truth_depths[name]).astype(np.float64)
        cam = sim.camera if sim.camera.width == depth.shape[1] else sim.camera.scaled(depth.shape[1] / sim.camera.width)
        pose = sim.poses[name]
        ok = np.isfinite(depth)
        acc.add((pixel_ray_grid(cam)[ok] * depth[ok][:, None]) @ np.asarray(pose.R) + np.asarray(pose.C))
    H, _ = acc.result()
    write_cog(out, Raster(np.where(np.isfinite(H), H, -9999.0)[None].astype(np.float32), t, ref.crs, -9999.0))
    return out


def run(args: argparse.Namespace) -> dict[str, Any]:
    from zedmap_gis.config import load_config
    from zedmap_gis.pipeline import Runner
    from zedmap_gis.plugins import load_registry
    from zedmap_gis.simulate import SimParams, simulate

    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="zedmap_budget_"))
    params = SimParams(frames=args.frames, strips=args.strips, width=args.width,
                       height=int(round(args.width * 0.75)), seed=args.seed)
    sim = simulate(work / "flight", params)
    images = sorted(sim.images)
    truth_depths = [work / "flight" / "truth" / "depth" / (Path(p).stem + ".npy") for p in images]
    results: dict[str, Any] = {}
    for variant in VARIANTS:
        extra = [] if variant == "stereo" else [oracle_plugin(truth_depths, variant != "oracle")]
        registry = load_registry(extra_plugins=extra)
        over: dict[str, Any] = {"input": {"images": str(sim.images_dir), "gnss": str(sim.gnss_csv),
                                          "camera": str(sim.camera_json)},
                                "depth_model": {"name": "stereo" if variant == "stereo" else "oracle"},
                                "depth": {"width": args.width},
                                "products": {"dsm_cell": args.dsm_cell}}
        cfg = load_config(registry, None, over)
        t0 = time.perf_counter()
        summary = Runner(cfg, registry, work / variant).run(images, total=len(images))
        seconds = time.perf_counter() - t0
        res = assess(work / variant / "dsm.tif", sim.dsm)
        res["seconds"] = seconds
        res["depth_maps"] = len(summary.depth_maps)
        results[variant] = res
        print(f"  {variant}: shape RMSE {res['rmse_m']:.3f} m ({seconds:.1f} s)", file=sys.stderr)
        if variant == "oracle":
            names = [Path(images[r["frame"]]).name for r in summary.depth_maps]
            by_name = {Path(p).name: d for p, d in zip(images, truth_depths, strict=True)}
            path = direct_dsm(sim, names, by_name, work / variant / "dsm.tif", work / "direct_dsm.tif")
            res = assess(path, sim.dsm, align="none")
            res["frames"] = names
            results["direct"] = res
    return {
        "benchmark": "error_budget",
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": {"platform": platform.platform(), "python": platform.python_version()},
        "flight": {"frames": args.frames, "strips": args.strips, "width": args.width, "seed": args.seed,
                   "gsd_m": sim.gsd},
        "step_m": 0.5,
        "dsm_cell_m": args.dsm_cell,
        "variants": results,
    }


def table(out: dict[str, Any]) -> str:
    gsd = out["flight"]["gsd_m"]
    lines = [f"DSM error budget, simulated flight of {out['flight']['frames']} frames "
             f"({out['flight']['strips']} strips, {out['flight']['width']} px, GSD {gsd * 100:.1f} cm); "
             "shape error after a similarity, on the DSM's cells", "",
             "| depth maps | shape RMSE m | NMAD m | 95 % within m | completeness | RMSE on a step / next cell / "
             "farther m | share of squared error on a step / next / farther |",
             "|---|---|---|---|---|---|---|"]
    for name, r in out["variants"].items():
        b = r["by_step_distance"]
        lines.append(f"| {name} | {r['rmse_m']:.3f} | {r['nmad_m']:.3f} | {r['abs_p95_m']:.3f} | "
                     f"{r['completeness'] * 100:.1f} % | "
                     + " / ".join(f"{x['rmse_m']:.2f}" for x in b) + " | "
                     + " / ".join(f"{x['share_of_squared_error'] * 100:.0f} %" for x in b) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    out = run(args)
    print(table(out))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(out, indent=2))
    tmp.replace(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
