"""End-to-end benchmarks: time per frame, streaming latency, peak memory, scaling, quality.

Runs the ``zedmap`` CLI in subprocesses (the way users run it) on the
simulator and on the real flights in ``../shared/data``, and writes one JSON
file per experiment to ``benchmarks/results/`` plus a markdown table
(``benchmarks/results/latest.md``), printed at the end.

Experiments (``--only`` picks some):

* ``datasets``: the default CPU stages at processing width 1024 on the
  simulated flight, Toledo, Brighton and seneca (no camera file): per-stage
  seconds per frame (from the run's ``run_summary.json``), end-to-end seconds
  per frame, peak resident memory of the process (sampled with psutil),
  product quality (DSM Eq. 5-7, the fraction of the ground two or more frames
  see that the DSM covers, cells far from the median, against the simulator's
  truth and Brighton's reference cloud); ``--depth-frames middle,cover`` runs
  each flight once per mode, side by side.
* ``backends``: the same flight with each installed matcher / BA backend /
  depth backend (diffusion backends only where weights are found).
* ``streaming``: ``zedmap watch`` while frames are copied in every
  ``--interval`` seconds: latency from a frame's arrival to the fusion of its
  cluster (median and 95th percentile).
* ``scaling``: 10, 20, 40, 80 simulated frames (time per frame and peak
  memory should stay flat) and processing widths 512, 1024, 2048.
* ``peers``: pycolmap's extraction, matching and incremental mapping on the
  same frames (delegates to ``bench_ba.py``, twice: on copies resized to
  1200 px against ours up to BA, and on the original frames, each tool at its
  defaults, against ours end to end; it summarises both JSON files).

Usage::

    python benchmarks/run.py                       # everything (about an hour on 2 cores)
    python benchmarks/run.py --only datasets,streaming
    python benchmarks/run.py --quick               # smoke: two tiny frames, seconds
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import psutil

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
RESULTS = ROOT / "benchmarks" / "results"
ZEDMAP = str(Path(sys.executable).with_name("zedmap"))
STAGES = ("ingest", "clustering", "matching", "ba_init", "ba", "localize", "depth_load", "depth",
          "fusion", "fusion_finalize", "products", "writing")


# --------------------------------------------------------------------------
# Measuring a subprocess
# --------------------------------------------------------------------------
class PeakMemory:
    """Samples the resident memory of a process and its children (bytes)."""

    def __init__(self, pid: int, period: float = 0.1) -> None:
        self.proc = psutil.Process(pid)
        self.peak = 0
        self.period = period
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                rss = self.proc.memory_info().rss
                for c in self.proc.children(recursive=True):
                    with contextlib.suppress(psutil.Error):
                        rss += c.memory_info().rss
                self.peak = max(self.peak, rss)
            except psutil.Error:
                return
            time.sleep(self.period)

    def stop(self) -> int:
        self._stop.set()
        self._thread.join(timeout=2)
        return self.peak


def run_cli(args: list[str], timeout: float = 3600) -> dict[str, Any]:
    """Run ``zedmap ARGS``; wall/CPU seconds, peak RSS (MiB), exit status, stderr tail."""
    import resource

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.Popen([ZEDMAP, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    mem = PeakMemory(proc.pid)
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        peak = mem.stop()
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return {
        "args": args,
        "returncode": proc.returncode,
        "wall_s": wall,
        "cpu_s": (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime),
        "peak_rss_mib": peak / 2**20,
        "stderr_tail": err[-2000:],
        "stdout_tail": out[-2000:],
    }


def per_frame(summary: dict[str, Any]) -> dict[str, float]:
    """Seconds per frame of each stage and in total, from ``run_summary.json``."""
    n = max(int(summary["frames_used"]), 1)
    t = summary["timings"]
    out = {s: t[s]["seconds"] / n for s in STAGES if s in t}
    out["features+matching"] = out.get("matching", 0.0) + out.get("localize", 0.0)
    out["end_to_end"] = summary["seconds"] / n
    return out


# --------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------
def simulated(out: Path, frames: int, strips: int, width: int, seed: int = 0) -> dict[str, Path]:
    """Simulate a flight (cached by parameters) and return its side files."""
    d = out / f"sim_{frames}f_{strips}s_{width}px_seed{seed}"
    if not (d / "camera.json").exists():
        r = run_cli(["simulate", str(d), "--frames", str(frames), "--strips", str(strips), "--width", str(width),
                     "--height", str(int(width * 0.75)), "--seed", str(seed), "--progress", "none"])
        if r["returncode"] != 0:
            raise RuntimeError(f"simulate failed: {r['stderr_tail']}")
    return {"images": d / "images", "gnss": d / "gnss.csv", "camera": d / "camera.json",
            "markers": d / "gcp_list.txt", "truth_dsm": d / "truth" / "dsm.tif", "root": d}


def dataset_inputs(name: str, work: Path, sim_frames: int = 20) -> dict[str, Path] | None:
    if name == "sim":
        return simulated(work, sim_frames, 2, 1600)
    d = DATA / name / "images"
    return {"images": d} if d.is_dir() else None


def pipeline_args(inp: dict[str, Path], out: Path, extra: list[str]) -> list[str]:
    args = ["run", str(inp["images"]), "-o", str(out), "--progress", "none", "-q"]
    for key, flag in (("gnss", "--gnss"), ("camera", "--camera"), ("markers", "--markers")):
        if key in inp:
            args += [flag, str(inp[key])]
    return args + extra


# --------------------------------------------------------------------------
# Quality of a finished run
# --------------------------------------------------------------------------
def quality(out: Path, inp: dict[str, Path], dataset: str) -> dict[str, Any]:
    import numpy as np

    from zedmap_gis.errors import ZedmapError
    from zedmap_gis.io import read_raster
    from zedmap_gis.metrics import cloud_to_cloud, compare_dsm, dsm_quality, heights_of, run_coverage

    q: dict[str, Any] = {}
    dsm = out / "dsm.tif"
    if not dsm.exists():
        return {"error": "no dsm.tif"}
    est = read_raster(dsm)
    q["dsm"] = dsm_quality(est)
    summary = json.loads((out / "run_summary.json").read_text())
    q["ba_rmse_px"] = [w["rmse_final"] for w in summary["windows"] if not w["fallback"]]
    q["windows_fallback"] = sum(w["fallback"] for w in summary["windows"])
    q["depth_maps"] = len(summary.get("depth_maps", []))
    try:
        q["seen_coverage"] = run_coverage(out)
    except ZedmapError as exc:
        q["seen_coverage"] = {"error": str(exc)}
    z, valid = heights_of(est)
    h = z[valid]
    q["far_from_median_30m"] = float((np.abs(h - np.median(h)) > 30.0).mean()) if h.size else float("nan")
    report = out / "report.json"
    if report.exists():
        q["frame_status"] = json.loads(report.read_text()).get("frames", {}).get("status")
    if "truth_dsm" in inp and inp["truth_dsm"].exists():
        ref = read_raster(inp["truth_dsm"])
        for align in ("xyz", "similarity"):
            c = compare_dsm(est, ref, align=align)
            q[f"vs_truth_{align}"] = {k: c[k] for k in ("offset", "aligned", "completeness")} | {
                "search": c.get("search", {})}
    if dataset == "brighton_beach":
        ref_cloud = DATA / "brighton_beach" / "reference_model.laz"
        if ref_cloud.exists() and (out / "points.laz").exists():
            from zedmap_gis.io import read_laz

            est_pts, _, _ = read_laz(out / "points.laz")
            ref_pts, _, _ = read_laz(ref_cloud)
            q["vs_reference_cloud"] = cloud_to_cloud(est_pts, ref_pts, align="xyz")
    return q


# --------------------------------------------------------------------------
# Experiments
# --------------------------------------------------------------------------
def exp_datasets(work: Path, args: argparse.Namespace) -> list[dict[str, Any]]:
    rows = []
    modes = args.depth_frames or [None]
    for name in args.datasets:
        inp = dataset_inputs(name, work, args.sim_frames)
        if inp is None:
            print(f"skip {name}: no data at {DATA / name}", file=sys.stderr)
            continue
        for mode in modes:
            out = work / (f"run_{name}" + (f"_{mode}" if mode else ""))
            shutil.rmtree(out, ignore_errors=True)
            extra = ["--width", str(args.width)] + (["--depth-frames", mode] if mode else [])
            for kv in args.set:
                extra += ["--set", kv]
            r = run_cli(pipeline_args(inp, out, extra))
            row = {"experiment": "datasets", "dataset": name, "width": args.width, "overrides": list(args.set), **r}
            if mode:
                row["depth_frames"] = mode
            if r["returncode"] == 0:
                s = json.loads((out / "run_summary.json").read_text())
                row.update(frames=s["frames_used"], clusters=len(s["clusters"]), per_frame=per_frame(s),
                           quality=quality(out, inp, name))
            rows.append(row)
            print(f"datasets {_label(row)}: {row.get('per_frame', {}).get('end_to_end', float('nan')):.2f} "
                  f"s/frame, peak {r['peak_rss_mib']:.0f} MiB, rc={r['returncode']}", file=sys.stderr)
    return rows


def _label(row: dict[str, Any]) -> str:
    """A table row's name: the flight, the backend variant or depth-frame mode if any."""
    return row["dataset"] + "".join(f" {row[k]}" for k in ("variant", "depth_frames") if k in row)


def installed(stage: str) -> list[str]:
    from zedmap_gis.plugins import load_registry

    return [r.impl.name for r in load_registry().all(stage) if r.impl.available()]


def exp_backends(work: Path, args: argparse.Namespace) -> list[dict[str, Any]]:
    inp = dataset_inputs(args.backend_dataset, work, args.sim_frames)
    if inp is None:
        return []
    variants: list[tuple[str, list[str]]] = [("default", [])]
    variants += [(f"matcher={m}", ["--matcher", m]) for m in installed("matcher") if m != "sift"]
    variants += [(f"ba={b}", ["--ba", b]) for b in installed("bundle_adjuster") if b != "scipy"]
    for d in installed("depth_model"):
        if d == "stereo":
            continue
        weights = os.environ.get("ZEDMAP_DEPTH_WEIGHTS")
        if not weights:
            print(f"skip depth={d}: no weights (set ZEDMAP_DEPTH_WEIGHTS to a local model folder)",
                  file=sys.stderr)
            continue
        variants.append((f"depth={d}", ["--depth", d, "--set", f"depth_model.depth_weights={weights}"]))
    rows = []
    for label, extra in variants:
        out = work / f"backend_{label.replace('=', '_')}"
        shutil.rmtree(out, ignore_errors=True)
        r = run_cli(pipeline_args(inp, out, ["--width", str(args.width), *extra]))
        row = {"experiment": "backends", "dataset": args.backend_dataset, "variant": label, **r}
        if r["returncode"] == 0:
            s = json.loads((out / "run_summary.json").read_text())
            row.update(per_frame=per_frame(s), quality=quality(out, inp, args.backend_dataset))
        rows.append(row)
        print(f"backends {label}: rc={r['returncode']} "
              f"{row.get('per_frame', {}).get('end_to_end', float('nan')):.2f} s/frame", file=sys.stderr)
    return rows


def _at_stream_end(reason: str) -> bool:
    """True for a cluster closed by the stream's pause or end (``"pause"``, ``"overlap+end"``...)."""
    return "end" in reason or "pause" in reason


def exp_streaming(work: Path, args: argparse.Namespace) -> list[dict[str, Any]]:
    rows = []
    for name in args.stream_datasets:
        inp = dataset_inputs(name, work, args.sim_frames)
        if inp is None:
            continue
        frames = sorted(p for p in inp["images"].iterdir() if p.suffix.lower() in (".jpg", ".jpeg"))
        live = work / f"live_{name}"
        out = work / f"stream_{name}"
        shutil.rmtree(live, ignore_errors=True)
        shutil.rmtree(out, ignore_errors=True)
        live.mkdir(parents=True)
        extra = ["--width", str(args.width), "--idle-timeout", str(max(10.0, 4 * args.interval)),
                 "--poll", "0.2", "--set", "frame_source.settle_seconds=0.3"]
        for kv in args.stream_set:
            extra += ["--set", kv]
        cli = pipeline_args({**inp, "images": live}, out, extra)
        cli[0] = "watch"
        proc = subprocess.Popen([ZEDMAP, *cli], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        mem = PeakMemory(proc.pid)
        arrivals: dict[str, float] = {}
        for f in frames:
            tmp = live / (f.name + ".part")
            shutil.copyfile(f, tmp)
            tmp.rename(live / f.name)  # appears complete, like a camera's finished write
            arrivals[f.name] = time.time()
            time.sleep(args.interval)
        _, err = proc.communicate(timeout=3600)
        peak = mem.stop()
        events = [json.loads(line) for line in (out / "run_log.jsonl").read_text().splitlines()]
        wall0 = next(e["wall_time"] for e in events if e["event"] == "run_started")
        index_name = {e["index"]: e["name"] for e in events if e["event"] == "frame_ingested"}
        cluster_frames = {e["cluster"]: e["frames"] for e in events if e["event"] == "cluster_closed"}
        # The frame whose arrival completed each cluster: the last frame ingested before it closed.
        closed_by: dict[int, str] = {}
        last_frame = None
        for e in events:
            if e["event"] == "frame_ingested":
                last_frame = e["name"]
            elif e["event"] == "cluster_closed" and last_frame is not None and not _at_stream_end(e["reason"]):
                # (a cluster closed by the stream's pause or end waits for the pause time or
                # the idle timeout after its last frame, not for a next frame: left out)
                closed_by[e["cluster"]] = last_frame
        # A cluster is fused when its last depth map is (one per cluster by default).
        fused_at: dict[int, float] = {}
        for e in events:
            if e["event"] == "depth_done":
                fused_at[e["cluster"]] = max(fused_at.get(e["cluster"], 0.0), wall0 + e["t"])
        # A depth map skipped to keep up (depth.max_waiting, zedmap watch --live) is
        # superseded by a newer cluster's map, which covers its ground: its frames count as
        # fused when that map is (following the chain if that one was skipped too).
        superseded = {e["cluster"]: e["superseded_by"] for e in events if e["event"] == "depth_skipped"}
        for cluster in superseded:
            c = cluster
            while c in superseded and c not in fused_at:
                c = superseded[c]
            if c in fused_at:
                fused_at[cluster] = fused_at[c]
        # The stream's last cluster closes only when the watch sees the stream pause (a few
        # frame intervals without a frame) or end (the idle timeout): its frames' latency
        # measures that setting, so it is also reported without them.
        end_clusters = {e["cluster"] for e in events
                        if e["event"] == "cluster_closed" and _at_stream_end(e["reason"])}
        paused_clusters = sorted(e["cluster"] for e in events
                                 if e["event"] == "cluster_closed" and "pause" in e["reason"])
        lat, lat_live, lag = [], [], []
        for cluster, done in fused_at.items():
            for i in cluster_frames.get(cluster, []):
                frame_name = index_name.get(i)
                if frame_name in arrivals:
                    lat.append(done - arrivals[frame_name])
                    if cluster not in end_clusters:
                        lat_live.append(done - arrivals[frame_name])
            if closed_by.get(cluster) in arrivals:
                lag.append(done - arrivals[closed_by[cluster]])
        row = {"experiment": "streaming", "dataset": name, "interval_s": args.interval, "frames": len(frames),
               "overrides": list(args.stream_set),
               "frames_fused": len(lat),
               "clusters_fused": len({e["cluster"] for e in events if e["event"] == "depth_done"}),
               "depth_maps_skipped": len(superseded),
               "frames_skipped": sum(len(cluster_frames.get(c, [])) for c in superseded),
               "clusters_closed_by_pause": paused_clusters,
               "peak_rss_mib": peak / 2**20,
               "returncode": proc.returncode, "stderr_tail": err[-1500:]}

        def pct(v: list[float], q: float) -> float:
            v = sorted(v)
            return v[int(round(q * (len(v) - 1)))]

        if lat:
            row.update(latency_median_s=statistics.median(lat), latency_p95_s=pct(lat, 0.95), latency_max_s=max(lat),
                       latency_over_interval_p95=pct(lat, 0.95) / args.interval)
        if lat_live:
            row.update(latency_excl_end_median_s=statistics.median(lat_live),
                       latency_excl_end_p95_s=pct(lat_live, 0.95),
                       latency_excl_end_over_interval_p95=pct(lat_live, 0.95) / args.interval)
        if lag:
            row.update(cluster_lag_median_s=statistics.median(lag), cluster_lag_p95_s=pct(lag, 0.95),
                       cluster_lag_over_interval_p95=pct(lag, 0.95) / args.interval)
        rows.append(row)
        print(f"streaming {name}: p95 frame latency {row.get('latency_p95_s', float('nan')):.1f} s "
              f"({row.get('latency_over_interval_p95', float('nan')):.1f} x interval), p95 lag after a cluster "
              f"completes {row.get('cluster_lag_p95_s', float('nan')):.1f} s", file=sys.stderr)
    return rows


def exp_scaling(work: Path, args: argparse.Namespace) -> list[dict[str, Any]]:
    rows = []
    for n in args.scaling_frames:
        inp = simulated(work, n, max(2, n // 10), 1024, seed=3)
        out = work / f"scale_{n}"
        shutil.rmtree(out, ignore_errors=True)
        r = run_cli(pipeline_args(inp, out, ["--width", "1024"]))
        row = {"experiment": "scaling_frames", "frames": n, **r}
        if r["returncode"] == 0:
            row["per_frame"] = per_frame(json.loads((out / "run_summary.json").read_text()))
        rows.append(row)
        print(f"scaling {n} frames: {row.get('per_frame', {}).get('end_to_end', float('nan')):.2f} s/frame, "
              f"peak {r['peak_rss_mib']:.0f} MiB", file=sys.stderr)
    inp = simulated(work, 20, 2, 2048, seed=3)
    for w in args.scaling_widths:
        out = work / f"width_{w}"
        shutil.rmtree(out, ignore_errors=True)
        r = run_cli(pipeline_args(inp, out, ["--width", str(w)]))
        row = {"experiment": "scaling_width", "width": w, **r}
        if r["returncode"] == 0:
            row["per_frame"] = per_frame(json.loads((out / "run_summary.json").read_text()))
        rows.append(row)
        print(f"scaling width {w}: {row.get('per_frame', {}).get('end_to_end', float('nan')):.2f} s/frame",
              file=sys.stderr)
    return rows


def exp_peers(work: Path, args: argparse.Namespace) -> list[dict[str, Any]]:
    """pycolmap against ours on the real frames, in ``bench_ba.py``'s two modes.

    ``resized``: copies 1200 px wide, our matcher at full scale of the copies,
    ours up to BA (the same pixels for both). ``original``: the data sets'
    own frames, each tool at its defaults (COLMAP's SIFT caps images at
    3200 px), ours end to end at the processing width.
    """
    script = ROOT / "benchmarks" / "bench_ba.py"
    datasets = [d for d in args.datasets if d != "sim"]
    modes = {"resized": ["--width", "1200", "--ours", "ba"],
             "original": ["--width", "0", "--ours", "all"]}
    rows = []
    for mode, extra in modes.items():
        out = args.results / ("ba.json" if mode == "resized" else "ba_original.json")
        cmd = [sys.executable, str(script), "--no-synthetic", "--datasets", *datasets, *extra, "--out", str(out)]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=7200)
        data = json.loads(out.read_text()) if r.returncode == 0 and out.exists() else {}
        for v in data.get("vs_colmap", []):
            if v.get("status") == "missing":
                continue
            rows.append({"experiment": "peers", "mode": mode, "dataset": v["dataset"], "frames": v["frames"],
                         "ours_stop_after": v.get("ours_stop_after", "ba"),
                         "colmap_registered": v["colmap_registered"], "ours_adjusted": v["ours_adjusted"],
                         "colmap_s_per_frame": v["colmap_s_per_frame"], "ours_s_per_frame": v["ours_s_per_frame"],
                         "colmap_times_s": v["colmap"].get("times_s", {}),
                         "ratio": v["time_ratio_colmap_over_ours"],
                         "mapping_ratio": v.get("time_ratio_colmap_mapping_over_ours", float("nan")),
                         "centre_rmse_m": v["centres"].get("rmse_m", float("nan"))})
        if r.returncode != 0 or not data:
            rows.append({"experiment": "peers", "mode": mode, "returncode": r.returncode,
                         "stderr_tail": r.stderr[-1500:]})
    return rows


EXPERIMENTS = {
    "datasets": exp_datasets,
    "backends": exp_backends,
    "streaming": exp_streaming,
    "scaling": exp_scaling,
    "peers": exp_peers,
}


# --------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------
def machine() -> dict[str, Any]:
    return {
        "cpu": platform.processor() or platform.machine(),
        "cores": psutil.cpu_count(logical=True),
        "memory_gib": round(psutil.virtual_memory().total / 2**30, 1),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "load_average_start": os.getloadavg(),
        "date": time.strftime("%Y-%m-%d %H:%M"),
    }


def markdown(rows: list[dict[str, Any]], info: dict[str, Any]) -> str:
    lines = [f"Measured {info['date']} on {info['cores']} cores, {info['memory_gib']} GiB, {info['platform']} "
             f"(load average at start {info['load_average_start'][0]:.1f}).", ""]
    ds = [r for r in rows if r["experiment"] in ("datasets", "backends") and "per_frame" in r]
    if ds:
        lines += ["| run | frames | ingest | features+matching | BA | depth | fusion | writing | end-to-end s/frame "
                  "| peak MiB |", "|---|---|---|---|---|---|---|---|---|---|"]
        for r in ds:
            pf = r["per_frame"]
            label = _label(r)
            lines.append(
                f"| {label} | {r.get('frames', '')} | {pf.get('ingest', 0):.3f} | "
                f"{pf.get('features+matching', 0):.3f} | "
                f"{pf.get('ba', 0) + pf.get('ba_init', 0):.3f} | {pf.get('depth', 0) + pf.get('depth_load', 0):.3f} | "
                f"{pf.get('fusion', 0) + pf.get('fusion_finalize', 0):.3f} | "
                f"{pf.get('writing', 0) + pf.get('products', 0):.3f} | **{pf['end_to_end']:.2f}** | "
                f"{r['peak_rss_mib']:.0f} |")
        lines.append("")
    st = [r for r in rows if r["experiment"] == "streaming" and "latency_p95_s" in r]
    if st:
        lines += ["| streaming | interval s | frames fused (of them with a skipped depth map) "
                  "| frame latency median / p95 s | p95 / interval "
                  "| without the last cluster (closed by the pause or the idle timeout): "
                  "median / p95 s, p95 / interval "
                  "| lag after the cluster's last frame median / p95 s |", "|---|---|---|---|---|---|---|"]
        for r in st:
            live = (f"{r['latency_excl_end_median_s']:.1f} / {r['latency_excl_end_p95_s']:.1f}, "
                    f"{r['latency_excl_end_over_interval_p95']:.2f}" if "latency_excl_end_p95_s" in r else "")
            fused = f"{r['frames_fused']} ({r.get('frames_skipped', 0)})"
            lines.append(f"| {r['dataset']} | {r['interval_s']} | {fused} | {r['latency_median_s']:.1f} / "
                         f"{r['latency_p95_s']:.1f} | {r['latency_over_interval_p95']:.2f} | {live} | "
                         f"{r.get('cluster_lag_median_s', float('nan')):.1f} / "
                         f"{r.get('cluster_lag_p95_s', float('nan')):.1f} |")
        lines.append("")
    sc = [r for r in rows if r["experiment"].startswith("scaling") and "per_frame" in r]
    if sc:
        lines += ["| scaling | s/frame | peak MiB |", "|---|---|---|"]
        for r in sc:
            what = f"{r['frames']} frames" if r["experiment"] == "scaling_frames" else f"width {r['width']}"
            lines.append(f"| {what} | {r['per_frame']['end_to_end']:.2f} | {r['peak_rss_mib']:.0f} |")
        lines.append("")
    pe = [r for r in rows if r["experiment"] == "peers" and "ratio" in r]
    if pe:
        lines += ["| peers: pycolmap vs ours | frames | pycolmap s/frame (extract / match / map) | ours s/frame "
                  "| ratio | mapping alone / ours | centres RMSE m |", "|---|---|---|---|---|---|---|"]
        for r in pe:
            n = r["frames"]
            ts = r["colmap_times_s"]
            parts = " / ".join(f"{ts[k] / n:.2f}" for k in ts)
            what = ("resized 1200 px, ours to BA" if r["mode"] == "resized"
                    else "original frames, ours end to end")
            lines.append(f"| {r['dataset']} ({what}) | {n} | {r['colmap_s_per_frame']:.2f} ({parts}) | "
                         f"{r['ours_s_per_frame']:.2f} | {r['ratio']:.1f} x | {r['mapping_ratio']:.1f} x | "
                         f"{r['centre_rmse_m']:.2f} |")
        lines.append("")
    q = [r for r in rows if r["experiment"] == "datasets" and "quality" in r]
    if q:
        lines += ["| quality | depth maps | DSM coverage | ground seen by 2+ frames: DSM covers | cells > 30 m "
                  "from the median | NMAD m | local std m | vs truth: shape RMSE / NMAD m (similarity) |",
                  "|---|---|---|---|---|---|---|---|"]
        for r in q:
            d = r["quality"].get("dsm", {})
            t = r["quality"].get("vs_truth_similarity", {}).get("aligned", {})
            c2c = r["quality"].get("vs_reference_cloud")
            seen = r["quality"].get("seen_coverage", {})
            extra = f"{t.get('rmse', float('nan')):.3f} / {t.get('nmad', float('nan')):.3f}" if t else (
                f"vs reference cloud: vertical offset {c2c.get('vertical_offset', float('nan')):+.2f} m, "
                f"median distance {c2c['aligned']['median']:.2f} m after a shift" if c2c else "")
            lines.append(f"| {_label(r)} | {r['quality'].get('depth_maps', '')} | "
                         f"{100 * d.get('coverage', float('nan')):.1f} % | "
                         f"{100 * seen.get('fraction', float('nan')):.1f} % of "
                         f"{seen.get('area_m2', float('nan')):.0f} m² | "
                         f"{100 * r['quality'].get('far_from_median_30m', float('nan')):.2f} % | "
                         f"{d.get('nmad', float('nan')):.3f} | {d.get('mean_local_std', float('nan')):.3f} | {extra} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", default=",".join(EXPERIMENTS), help="experiments, comma separated")
    ap.add_argument("--datasets", default="sim,toledo,brighton_beach,seneca")
    ap.add_argument("--depth-frames", default="", metavar="MODE[,MODE]",
                    help="datasets: run each flight once per depth-frame mode (default: the default mode, once)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="config override for the datasets runs (repeatable)")
    ap.add_argument("--stream-datasets", default="toledo")
    ap.add_argument("--stream-set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="config override for the streaming runs (repeatable)")
    ap.add_argument("--backend-dataset", default="toledo")
    ap.add_argument("--width", type=int, default=1024, help="processing width (pixels)")
    ap.add_argument("--interval", type=float, default=2.0, help="seconds between frames when streaming")
    ap.add_argument("--sim-frames", type=int, default=20)
    ap.add_argument("--scaling-frames", default="10,20,40,80")
    ap.add_argument("--scaling-widths", default="512,1024,2048")
    ap.add_argument("--work", type=Path, default=None, help="work folder (default: a temporary one)")
    ap.add_argument("--results", type=Path, default=RESULTS)
    ap.add_argument("--cli", default=None, metavar="PATH",
                    help="the zedmap executable to run (default: the one beside this Python); a wrapper "
                         "around an older checkout measures before and after side by side")
    ap.add_argument("--quick", action="store_true", help="smoke run: two tiny simulated frames")
    args = ap.parse_args(argv)
    if args.cli:
        global ZEDMAP
        ZEDMAP = args.cli
    args.datasets = [d for d in args.datasets.split(",") if d]
    args.depth_frames = [m for m in args.depth_frames.split(",") if m]
    args.stream_datasets = [d for d in args.stream_datasets.split(",") if d]
    args.scaling_frames = [int(x) for x in args.scaling_frames.split(",") if x]
    args.scaling_widths = [int(x) for x in args.scaling_widths.split(",") if x]
    work = args.work or Path(tempfile.mkdtemp(prefix="zedmap_bench_"))
    work.mkdir(parents=True, exist_ok=True)
    args.results.mkdir(parents=True, exist_ok=True)
    info = machine()
    if args.quick:
        inp = simulated(work, 2, 1, 320)
        out = work / "quick"
        r = run_cli(pipeline_args(inp, out, ["--width", "320"]))
        row = {"experiment": "quick", **r}
        if r["returncode"] == 0:
            row["per_frame"] = per_frame(json.loads((out / "run_summary.json").read_text()))
        (args.results / "quick.json").write_text(json.dumps({"machine": info, "rows": [row]}, indent=2))
        print(json.dumps(row.get("per_frame", {}), indent=1))
        return 0 if r["returncode"] == 0 else 1
    rows: list[dict[str, Any]] = []
    for name in [x for x in args.only.split(",") if x]:
        t = time.perf_counter()
        new = EXPERIMENTS[name](work, args)
        rows += new
        (args.results / f"{name}.json").write_text(
            json.dumps({"machine": info, "seconds": time.perf_counter() - t, "rows": new}, indent=2, default=str))
    md = markdown(rows, info)
    (args.results / "latest.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
