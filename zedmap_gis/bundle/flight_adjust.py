"""Flight-level adjustments over every window's tie-points: self-calibration and the final adjustment.

Both adjust all frames and tie-points of the flight at once
(:func:`~zedmap_gis.bundle.final.adjust_globally`), with every frame's GNSS
prior at full weight and its attitude prior (model frame, through the running
georeference). Self-calibration (``zedmap calibrate``) frees the gauge and
estimates the camera; the final adjustment (``bundle.final_adjustment``)
keeps the first window fixed and replaces the windows' poses.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from ..config import BundleConfig
from ..georef import Georeferencer
from ..model import CameraModel, Frame, WindowResult
from ..stages import BundleAdjuster
from .final import FinalAdjustment, WindowTracks, adjust_globally, moved_with, with_intrinsics


def flight_priors(
    frames: dict[int, Frame], log: list[WindowTracks], georef: Georeferencer, bundle: BundleConfig
) -> tuple[dict[int, tuple[np.ndarray, np.ndarray]], dict[int, tuple[np.ndarray, float]]]:
    """GNSS priors at full weight (model frame, metres) and attitude priors of every frame in ``log``."""
    sig = np.array([bundle.gnss_sigma_xy] * 2 + [bundle.gnss_sigma_z]) / georef.similarity.s
    priors, axes = {}, {}
    for f in {f for tr in log for f in tr.poses}:
        g = georef.gnss_in_model(frames[f])
        if g is not None:
            priors[f] = (g, sig)
        axes[f] = georef.axis_prior_model(frames[f])
    return priors, axes


def self_calibrate(
    log: list[WindowTracks], backend: BundleAdjuster, camera: CameraModel, frames: dict[int, Frame],
    georef: Georeferencer, bundle: BundleConfig, refine: tuple[str, ...],
) -> FinalAdjustment | None:
    """The camera from every window's tie-points, the intrinsics ``refine`` shared by the flight.

    A free gauge: the GNSS priors (at least three) and attitude priors hold it,
    so no frame keeps the principal point the windows assumed. Only the
    camera is meant to be used (for a new run): the poses may wander along the
    block's weak directions. The windows are left unchanged.
    """
    if not log:
        return None
    priors, axes = flight_priors(frames, log, georef, bundle)
    fixed = set() if len(priors) >= 3 else set(log[0].poses)
    return adjust_globally(log, backend, camera, priors, axes, refine, bundle.huber_px,
                           bundle.max_iterations, bundle.max_reprojection_px, fixed=fixed)


def adjust_flight(
    log: list[WindowTracks],
    backend: BundleAdjuster,
    camera: CameraModel,
    frames: dict[int, Frame],
    windows: list[WindowResult],
    georef: Georeferencer,
    bundle: BundleConfig,
    refine: tuple[str, ...],
    run_log: Callable[..., None],
    timer: Callable[[str, float], None],
) -> FinalAdjustment | None:
    """The final adjustment of every window solved so far; the windows change in place.

    The first window's frames stay fixed (they define the model frame, as in
    the chain); ``refine`` the intrinsics shared by the flight. On success the
    windows' poses (``poses``, and the PnP ``localized`` members moved with
    their nearest adjusted frame) and cameras are replaced, and the
    georeference observations follow; otherwise nothing changes and ``None``
    is returned (the reason is logged ``final_adjustment``).
    """
    n_frames = len({f for tr in log for f in tr.poses})
    if not log:
        return None
    if n_frames > bundle.final_max_frames:
        run_log("final_adjustment", level="warning", status="skipped",
                message=f"final adjustment skipped: {n_frames} frames (bundle.final_max_frames = "
                f"{bundle.final_max_frames})")
        return None
    priors, axes = flight_priors(frames, log, georef, bundle)
    t = time.perf_counter()
    try:
        result = adjust_globally(log, backend, camera, priors, axes, refine, bundle.huber_px,
                                 bundle.max_iterations, bundle.max_reprojection_px, fixed=set(log[0].poses))
    except Exception as exc:  # the windows' poses stay: a failed refinement loses nothing
        run_log("final_adjustment", level="warning", status="failed",
                message=f"final adjustment failed ({type(exc).__name__}: {exc}); the windows' poses are kept")
        return None
    finally:
        timer("final_adjustment", time.perf_counter() - t)
    if result is None:
        run_log("final_adjustment", level="warning", status="rejected",
                message="final adjustment did not converge below the windows' error; their poses are kept")
        return None
    _apply(result, windows, frames, georef)
    run_log("final_adjustment", status="ok", **result.stats)
    return result


def _apply(result: FinalAdjustment, windows: list[WindowResult], frames: dict[int, Frame],
           georef: Georeferencer) -> None:
    """Replace the windows' poses and cameras by the adjusted ones (members move rigidly
    with their nearest adjusted frame) and re-observe the georeference."""
    new = result.poses
    for w in windows:
        if w.fallback:
            continue
        old = dict(w.poses)
        w.poses = {f: new.get(f, p) for f, p in old.items()}
        for m, p in list(w.localized.items()):
            ref = min((f for f in old if f in new), key=lambda f: abs(f - m), default=None)
            if ref is not None:
                w.localized[m] = moved_with(p, old[ref], new[ref])
        if w.camera is not None:
            w.camera = with_intrinsics(w.camera, result.camera)
        for f, p in {**w.localized, **w.poses}.items():
            if f in georef.observations:
                georef.observe(frames[f], p)
