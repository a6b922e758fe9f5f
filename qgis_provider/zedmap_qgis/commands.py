"""Command lines of the ``zedmap`` sub-commands the algorithms run (standard library only).

The flags are those of ``zedmap run --help`` (and ``zedmap watch --help``),
``zedmap evaluate --help`` and ``zedmap simulate --help``. Every command asks for ``--progress json`` so
that the provider can drive QGIS's progress bar.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

PROGRESS = ("--progress", "json")


def number(value: Any) -> str:
    """A number as the CLI reads it: integers without a decimal point, floats round-trip exact."""
    if isinstance(value, bool):
        raise TypeError("a boolean is not a number")
    if isinstance(value, int):
        return str(value)
    f = float(value)
    if not math.isfinite(f):
        raise ValueError(f"not a finite number: {value!r}")
    if f.is_integer() and abs(f) < 1e15:
        return str(int(f))
    return repr(f)


def normalise_crs(crs: str | None) -> str | None:
    """The ``--crs`` value, or None for automatic (empty, ``auto`` or an invalid CRS)."""
    if crs is None:
        return None
    text = str(crs).strip()
    if not text or text.lower() == "auto":
        return None
    return text


def run_command(exe: str, images: str, output: str, **options: Any) -> list[str]:
    """``zedmap run IMAGES -o OUT --progress json [...]``. ``options``: the files ``gnss``,
    ``camera``, ``markers``, ``gcp`` (ground control) and ``config``; ``check_points`` (marker
    names of the ``gcp`` list kept out of the fit, comma-separated); the stages ``matcher``, ``ba``, ``depth`` and
    ``fuser``; ``width`` (pixels), ``dsm_cell`` (metres), ``crs``, ``depth_frames`` (left out
    for the default, ``middle``) and ``extra`` arguments; what is None is left out."""
    return _pipeline_command(exe, "run", images, output, **options)


def watch_command(
    exe: str,
    folder: str,
    output: str,
    *,
    idle_timeout: float | None = None,
    pause_intervals: float | None = None,
    live_windows: bool = False,
    **options: Any,
) -> list[str]:
    """``zedmap watch FOLDER -o OUT --progress json [...]``: the ``options`` of :func:`run_command`,
    plus ``--idle-timeout`` (seconds without a new frame before the products are written),
    ``--pause-intervals`` (frame intervals without one before the open cluster is mapped) and
    ``--live`` (``live_windows``: every frame mapped in a window of its own as it arrives)."""
    extra = list(options.pop("extra", ()))
    if idle_timeout is not None:
        extra += ["--idle-timeout", number(idle_timeout)]
    if pause_intervals is not None:
        extra += ["--pause-intervals", number(pause_intervals)]
    if live_windows:
        extra.append("--live")
    return _pipeline_command(exe, "watch", folder, output, extra=extra, **options)


def _pipeline_command(
    exe: str,
    sub: str,
    images: str,
    output: str,
    *,
    gnss: str | None = None,
    camera: str | None = None,
    markers: str | None = None,
    gcp: str | None = None,
    check_points: str | None = None,
    config: str | None = None,
    matcher: str | None = None,
    ba: str | None = None,
    depth: str | None = None,
    fuser: str | None = None,
    width: int | None = None,
    dsm_cell: float | None = None,
    crs: str | None = None,
    depth_frames: str | None = None,
    extra: Sequence[str] = (),
) -> list[str]:
    cmd = [exe, sub, str(images), "-o", str(output), *PROGRESS]
    for flag, value in (("--config", config), ("--gnss", gnss), ("--camera", camera), ("--markers", markers),
                        ("--gcp", gcp)):
        if value:
            cmd += [flag, str(value)]
    names = ",".join(n.strip() for n in (check_points or "").split(",") if n.strip())
    if gcp and names:
        cmd += ["--check-points", names]
    for flag, value in (("--matcher", matcher), ("--ba", ba), ("--depth", depth), ("--fuser", fuser)):
        if value:
            cmd += [flag, str(value)]
    if width is not None:
        cmd += ["--width", number(int(width))]
    if dsm_cell is not None:
        cmd += ["--dsm-cell", number(dsm_cell)]
    if depth_frames and depth_frames != "middle":
        cmd += ["--depth-frames", str(depth_frames)]
    crs = normalise_crs(crs)
    if crs:
        cmd += ["--crs", crs]
    cmd += list(extra)
    return cmd


def calibrate_command(
    exe: str,
    images: str,
    output: str,
    *,
    gnss: str | None = None,
    camera: str | None = None,
    intrinsics: str | None = None,
) -> list[str]:
    """``zedmap calibrate IMAGES -o OUT --progress json [...]``: ``gnss`` and ``camera`` (the
    starting camera) files, ``intrinsics`` the comma-separated names to estimate (None: the
    command's default); writes OUT/camera.json and OUT/calibration.json."""
    cmd = [exe, "calibrate", str(images), "-o", str(output), *PROGRESS]
    for flag, value in (("--gnss", gnss), ("--camera", camera), ("--intrinsics", intrinsics)):
        if value:
            cmd += [flag, str(value)]
    return cmd


def evaluate_command(
    exe: str,
    dsm: str,
    *,
    reference: str | None = None,
    align: str | None = None,
    window: int | None = None,
    area: str | None = None,
    markers: str | None = None,
    run: str | None = None,
    min_separation: float | None = None,
    output_json: str | None = None,
) -> list[str]:
    """``zedmap evaluate DSM [...] --json [-o REPORT_JSON] --progress json``."""
    if bool(markers) != bool(run):
        raise ValueError("markers and run go together")
    cmd = [exe, "evaluate", str(dsm), *PROGRESS]
    if window is not None:
        cmd += ["--window", number(int(window))]
    if area:
        cmd += ["--area", str(area)]
    if reference:
        cmd += ["--reference", str(reference)]
        if align:
            cmd += ["--align", str(align)]
    if markers:
        cmd += ["--markers", str(markers), "--run", str(run)]
        if min_separation is not None:
            cmd += ["--min-separation", number(min_separation)]
    cmd.append("--json")
    if output_json:
        cmd += ["-o", str(output_json)]
    return cmd


def simulate_command(
    exe: str,
    output: str,
    *,
    frames: int | None = None,
    strips: int | None = None,
    altitude: float | None = None,
    width: int | None = None,
    height: int | None = None,
    gnss_sigma: tuple[float, float] | None = None,
    seed: int | None = None,
    crs: str | None = None,
    no_gnss: bool = False,
) -> list[str]:
    """``zedmap simulate OUT [...] --json --progress json``."""
    cmd = [exe, "simulate", str(output), *PROGRESS]
    for flag, value in (("--frames", frames), ("--strips", strips), ("--width", width),
                        ("--height", height), ("--seed", seed)):
        if value is not None:
            cmd += [flag, number(int(value))]
    if altitude is not None:
        cmd += ["--altitude", number(altitude)]
    if no_gnss:
        cmd.append("--no-gnss")
    elif gnss_sigma is not None:
        cmd += ["--gnss-sigma", ",".join(number(v) for v in gnss_sigma)]
    crs = normalise_crs(crs)
    if crs:
        cmd += ["--crs", crs]
    cmd.append("--json")
    return cmd


def plugins_command(exe: str) -> list[str]:
    return [exe, "plugins", "--json"]
