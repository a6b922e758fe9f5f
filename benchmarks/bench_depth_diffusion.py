"""Time per frame of the diffusion depth backends (marigold-dc, unguided, murre).

Each backend predicts the depth of a synthetic drone frame (a nadir view of a
tilted ground plane with a building, known depth, ``--anchors`` noisy anchors)
at the paper's processing width (1024 px, 4:3 -> 1024 x 768) with the paper's
settings (10 denoising steps, ensemble of 5) unless told otherwise.

Weights. This machine has no GPU and no internet, so by default the backends
run TINY RANDOMLY INITIALISED models (``tiny-random``, a few 10^4 parameters,
see ``zedmap_plugins.depth.diffusion.tiny``): their timings show the cost of
the pipeline around the networks on full-size images with networks far
smaller than Marigold's (~865 M parameters), and their depth is meaningless.
They are NOT the time a real model takes. With ``--weights DIR`` (a Marigold
model in diffusers layout, or a Hugging Face repo id already in the local
cache) marigold-dc and unguided are also timed with real weights, and with
``--murre-weights DIR`` murre is.

Prints a table and writes ``benchmarks/results/depth_diffusion.json``::

    python benchmarks/bench_depth_diffusion.py                   # tiny models, 1024 px
    python benchmarks/bench_depth_diffusion.py --weights ~/models/marigold-depth-v1-0
    python benchmarks/bench_depth_diffusion.py --width 256 --steps 2 --ensemble 1  # quick
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "benchmarks" / "results" / "depth_diffusion.json"
BACKENDS = ("marigold-dc", "unguided", "murre")
TINY_NOTE = (
    "tiny-random: randomly initialised tiny models built from config (no real weights on "
    "this machine); times show the pipeline on full-size images with tiny networks, NOT the "
    "cost of the real ~865M-parameter models, and the depth is meaningless"
)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--width", type=int, default=1024, help="processing width, pixels")
    p.add_argument("--height", type=int, default=0, help="pixels (0 = 3/4 of the width)")
    p.add_argument("--steps", type=int, default=10, help="denoising steps (paper: 10)")
    p.add_argument("--ensemble", type=int, default=5, help="ensemble size (paper: 5)")
    p.add_argument("--repeats", type=int, default=1, help="frames timed per backend")
    p.add_argument("--anchors", type=int, default=2000, help="anchors per frame")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument("--dtype", default="auto", help="auto, float32, float16, bfloat16")
    p.add_argument("--backends", default=",".join(BACKENDS), help="comma-separated subset")
    p.add_argument("--weights", default="", help="Marigold weights (dir or cached repo id)")
    p.add_argument("--murre-weights", default="", help="Murre checkpoint directory")
    p.add_argument("--no-tiny", action="store_true", help="skip the tiny random models")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = default)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON results file")
    return p.parse_args(argv)


def machine_info(device: str) -> dict[str, Any]:
    import diffusers
    import torch

    info: dict[str, Any] = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "diffusers": diffusers.__version__,
        "cuda_available": bool(torch.cuda.is_available()),
    }
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    info["device_requested"] = device
    return info


def make_backend(name: str, weights: str | None, args: argparse.Namespace):
    """A backend with tiny random components (weights None) or loading ``weights``."""
    from zedmap_plugins.depth.diffusion.marigold_dc import MarigoldDCDepth
    from zedmap_plugins.depth.diffusion.murre import MurreDepth
    from zedmap_plugins.depth.diffusion.params import (
        MarigoldDCParams,
        MurreParams,
        UnguidedParams,
    )
    from zedmap_plugins.depth.diffusion.tiny import build_tiny_components
    from zedmap_plugins.depth.diffusion.unguided import UnguidedDepth

    cls, params_cls, flavour = {
        "marigold-dc": (MarigoldDCDepth, MarigoldDCParams, "marigold"),
        "unguided": (UnguidedDepth, UnguidedParams, "marigold"),
        "murre": (MurreDepth, MurreParams, "murre"),
    }[name]
    params = params_cls(
        dtype=args.dtype,
        steps=args.steps,
        ensemble=args.ensemble,
        depth_weights=weights or "",
    )
    components = build_tiny_components(flavour, seed=0) if weights is None else None
    return cls(params, None, components)


def bench_one(name: str, weights: str | None, args: argparse.Namespace, scene) -> dict[str, Any]:
    from zedmap_plugins.depth.diffusion.synthetic import synthetic_request

    height = args.height or args.width * 3 // 4
    backend = make_backend(name, weights, args)
    frames = []
    for i in range(args.repeats):
        request, truth = synthetic_request(args.width, height, n_anchors=args.anchors, seed=i, scene=scene)
        request = dataclasses.replace(request, device=args.device)  # depth.device: the request carries it
        t0 = time.perf_counter()
        dm = backend.predict(request)
        wall = time.perf_counter() - t0
        err = dm.depth.astype(np.float64) - truth
        frames.append(
            {
                "seed": i,
                "seconds": wall,
                "seconds_diffusion": dm.info.get("seconds_diffusion"),
                "seconds_load": dm.info.get("seconds_load"),
                "anchor_residual_before_m": dm.info.get("anchor_residual_before_m"),
                "anchor_residual_after_m": dm.info.get("anchor_residual_after_m"),
                "rmse_vs_truth_m": float(np.sqrt(np.nanmean(err**2))),
                "valid_fraction": dm.valid_fraction(),
                "device": dm.info.get("device"),
                "dtype": dm.info.get("dtype"),
                "processing_size": dm.info.get("processing_size"),
            }
        )
        print(f"  {name:12s} frame {i}: {wall:8.2f} s", flush=True)
    secs = [f["seconds"] - (f["seconds_load"] or 0.0) for f in frames]
    return {
        "backend": name,
        "weights": "tiny-random" if weights is None else weights,
        "real_weights": weights is not None,
        "note": TINY_NOTE if weights is None else "",
        "width": args.width,
        "height": height,
        "steps": args.steps,
        "ensemble": args.ensemble,
        "anchors": args.anchors,
        "device": frames[0]["device"],
        "dtype": frames[0]["dtype"],
        "seconds_per_frame_median": float(np.median(secs)),
        "seconds_load_first": frames[0]["seconds_load"],
        "frames": frames,
    }


def write_json(path: Path, data: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    tmp.replace(path)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # the benchmark never downloads
    import torch
    from zedmap_plugins.depth.diffusion.synthetic import Scene

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    names = [n.strip() for n in args.backends.split(",") if n.strip()]
    unknown = sorted(set(names) - set(BACKENDS))
    if unknown:
        print(f"unknown backend(s): {', '.join(unknown)}", file=sys.stderr)
        return 2
    runs: list[tuple[str, str | None]] = []
    for name in names:
        if not args.no_tiny:
            runs.append((name, None))
        real = args.murre_weights if name == "murre" else args.weights
        if real:
            runs.append((name, real))
    scene = Scene()
    results = []
    started = time.perf_counter()
    for name, weights in runs:
        print(f"{name} ({'tiny-random' if weights is None else weights})", flush=True)
        results.append(bench_one(name, weights, args, scene))
    data = {
        "benchmark": "depth_diffusion",
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "description": (
            "time per frame of each diffusion depth backend on a synthetic frame at the "
            "processing width; seconds_per_frame excludes the one-off weights loading"
        ),
        "machine": machine_info(args.device),
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "scene": dataclasses.asdict(scene),
        "results": results,
        "total_seconds": time.perf_counter() - started,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }
    write_json(args.out, data)

    head = f"{'backend':12s} {'weights':14s} {'device':6s} {'size':>10s} {'steps x ens':>11s} "
    head += f"{'s/frame':>9s} {'load s':>7s} {'resid m':>8s}"
    print()
    print(head)
    print("-" * len(head))
    for r in results:
        w = "tiny-random" if not r["real_weights"] else Path(r["weights"]).name[:14]
        resid = r["frames"][0]["anchor_residual_after_m"]
        print(
            f"{r['backend']:12s} {w:14s} {r['device']:6s} {r['width']:>5d}x{r['height']:<4d} "
            f"{r['steps']:>5d} x {r['ensemble']:<3d} {r['seconds_per_frame_median']:9.2f} "
            f"{(r['seconds_load_first'] or 0.0):7.2f} {resid:8.3f}"
        )
    if any(not r["real_weights"] for r in results):
        print(f"\nNOTE {TINY_NOTE}.")
    print(f"written {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
