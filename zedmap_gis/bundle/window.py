"""Bundle adjustment of one cluster window with pose anchors (paper 3.1-3.2).

For each closed cluster, :meth:`WindowSolver.solve`:

1. matches the window's frames (the middle frame and its neighbours) and the
   pose-anchor frames of earlier windows, and builds tracks;
2. initialises the poses (:mod:`.initialise`): by PnP on the tie-points carried
   over in the anchor frames (:mod:`.chain`), or, for the first window or after a
   break in the chain, from a two-view reconstruction aligned to GNSS and gravity;
3. solves the Huber-robust BA with the chosen backend (:mod:`.problem`), removes
   outlier observations and solves again;
4. hands its tie-points to the chain, its frames to the georeference and its
   camera, ground level and heading offset to the flight state;
5. makes the middle frame's sparse depth anchors with uncertainties (:mod:`.anchors`).

The cluster's other frames are then posed by PnP (:mod:`.members`). A window
that fails (too few matches, no convergence, high error) is a result, not an
exception: its frames fall back to GNSS/metadata poses, flagged ``fallback``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..config import BundleConfig
from ..flight import FlightState
from ..geometry import ypr_from_rotation
from ..georef import Georeferencer
from ..matching import FeatureStore, match_window
from ..model import BAStats, CameraModel, Cluster, Frame, Pose, WindowResult
from ..stages import BundleAdjuster, Matcher
from .anchors import SolvedPoints, save_anchors
from .chain import Chain, pairs_to_match
from .final import FinalAdjustment
from .flight_adjust import adjust_flight, self_calibrate
from .gates import gnss_agreement, gnss_contradiction, implausible_attitude
from .initialise import initialise_window, metadata_pose_of
from .members import localize_members
from .problem import RobustSolution, WindowTracks2D, build_problem, refined_intrinsics, solve_robust, window_tracks


class WindowError(Exception):
    """A window cannot be adjusted (the reason). ``retry``: solving it again from two views
    (a new start from GNSS, without the pose anchors) may succeed."""

    def __init__(self, reason: str, retry: bool = False) -> None:
        super().__init__(reason)
        self.retry = retry


class WindowSolver:
    """Solves cluster windows one after another, carrying pose anchors forward.

    The pipeline owns and hands in the feature ``store``, the running
    ``georef`` (read for GNSS and gravity in the model frame, written with each
    posed frame) and the ``flight`` state (its camera is read and refined; its
    ground level and heading offset are learnt here). ``log(event, **fields)``
    writes the run log, ``timer(stage, seconds)`` books time; ``work_dir`` gets
    each window's anchors (``anchors_NNNN.npz``). ``keep_tracks`` keeps every
    window's tie-points for a flight-level adjustment (always with
    ``bundle.final_adjustment``).
    """

    def __init__(
        self,
        store: FeatureStore,
        matcher: Matcher,
        backend: BundleAdjuster,
        backend_name: str,
        bundle: BundleConfig,
        georef: Georeferencer,
        flight: FlightState,
        log: Callable[..., None],
        timer: Callable[[str, float], None],
        work_dir: Path | None = None,
        keep_tracks: bool = False,
    ) -> None:
        self.store = store
        self.matcher = matcher
        self.backend = backend
        self.backend_name = backend_name
        self.bundle = bundle
        self.georef = georef
        self.flight = flight
        self.log = log
        self.timer = timer
        self.work_dir = work_dir
        self.chain = Chain(store, track_log=[] if keep_tracks or bundle.final_adjustment else None)
        self.segment = 0  # the current segment of the pose chain (see :meth:`_new_segment`)
        self._pending: tuple[WindowResult, Cluster, dict[int, Frame], SolvedPoints] | None = None

    def keep_tracks(self) -> None:
        """Keep every window solved from now on for a flight-level adjustment."""
        if self.chain.track_log is None:
            self.chain.track_log = []

    # ------------------------------------------------------------------
    def solve(
        self, cluster: Cluster, frames: dict[int, Frame], previous: WindowResult | None, defer_members: bool = False
    ) -> WindowResult:
        """Bundle-adjust ``cluster.window`` with earlier windows' nearest frames fixed.

        The cluster's other members are then posed by PnP on the window's
        tie-points (``localized``, with their anchors and GNSS fixes for the
        georeference). With ``defer_members`` that step waits for
        :meth:`localize_pending`, so that a caller can hand the middle frame's
        depth to another thread first; the result is completed in place.
        """
        self.localize_pending()  # a previous window's members come first
        t_start = time.perf_counter()
        window = list(cluster.window)
        try:
            return self._solve(cluster, frames, window, previous, defer_members, t_start)
        except WindowError as failed:
            if not failed.retry:
                return self._fallback(cluster, frames, window, str(failed), t_start)
            first = str(failed)
        self.log("window_rejected", level="warning", cluster=cluster.id, reason=first,
                 message=f"cluster {cluster.id}: window rejected ({first}); solving it again from two views")
        try:
            result = self._solve(cluster, frames, window, None, defer_members, t_start)
        except WindowError as again:
            return self._fallback(cluster, frames, window, f"{first}; from two views: {again}", t_start)
        result.stats.rejected = first
        return result

    def _solve(self, cluster: Cluster, frames: dict[int, Frame], window: list[int], previous: WindowResult | None,
               defer_members: bool, t_start: float) -> WindowResult:
        """One attempt; ``previous`` ``None`` starts from two views (no pose anchors)."""
        camera = self.flight.camera
        # While the focal length is refined (anchored windows, guessed intrinsics) the carried
        # tie-points are held fixed, and fewer anchors serve better (docs/tuning.md#bundle).
        holding = "f" in refined_intrinsics(self.bundle.refine_intrinsics, camera, anchored=True)
        n_anchors = min(self.bundle.anchor_frames, self.bundle.held_anchor_frames) if holding \
            else self.bundle.anchor_frames
        target = self.georef.gnss_in_model(frames[window[len(window) // 2]])
        anchors = self.chain.choose_anchors(window, target, n_anchors, previous is not None)
        t2d, pairs = self._match(cluster, frames, window, anchors, camera)
        carried = self.chain.carried_points(t2d.track_frames, t2d.kp_idx, anchors)
        n_carried = int(np.isfinite(carried[:, 0]).sum())
        poses, points, anchors = self._initialise(cluster, frames, t2d, pairs, anchors, carried, n_carried)
        refine = refined_intrinsics(self.bundle.refine_intrinsics, camera, anchored=bool(anchors))
        try:
            wp = build_problem(t2d, poses, points, carried, anchors, frames, self.georef, self.bundle, camera,
                               refine, holding)
            if isinstance(wp, str):
                raise WindowError(wp)
            rs = self._adjust(wp)
            if cluster.middle not in rs.solution.poses:
                raise WindowError(f"the middle frame {cluster.middle} could not be posed")
            stats = self._gate(rs, t2d, t_start, "pnp-on-anchors" if anchors else "two-view", n_carried, refine)
            self._check_geometry(rs, frames)
        except WindowError as exc:  # an anchored window may succeed from two views
            raise WindowError(str(exc), retry=bool(anchors)) from None
        if not anchors and self.chain.posed and self._without_gnss(window, frames):
            self._new_segment(cluster)
        full_cam = self._commit(rs, t2d, frames, carried, anchors, window, camera)
        return self._result(cluster, frames, rs, t2d, stats, full_cam, defer_members, t_start)

    def _without_gnss(self, window: list[int], frames: dict[int, Frame]) -> bool:
        """Whether a two-view start of ``window`` had no GNSS to tie it to the earlier windows."""
        return sum(frames[f].position is not None for f in window) < 2

    def _new_segment(self, cluster: Cluster) -> None:
        """The chain broke where nothing ties the new window to the earlier ones (no GNSS): it
        starts a new segment in a model frame of its own, and the old chain is dropped."""
        self.segment += 1
        self.chain.reset()
        self.log("segment_started", level="warning", cluster=cluster.id, segment=self.segment,
                 message=f"cluster {cluster.id}: the pose chain broke without GNSS to bridge it: segment "
                         f"{self.segment} starts here (ground control can georeference it)")

    def _match(self, cluster: Cluster, frames: dict[int, Frame], window: list[int], anchors: list[int],
               camera: CameraModel) -> tuple[WindowTracks2D, dict[tuple[int, int], Any]]:
        """Tracks over the window and anchor frames (matched pairs: :func:`pairs_to_match`)."""
        fr = [frames[i] for i in sorted(set(window) | set(anchors))]
        t = time.perf_counter()
        try:
            tracks, pairs, mtimes = match_window(self.store, self.matcher, fr, camera, threshold_px=1.0,
                                                 only_pairs=pairs_to_match(window, anchors))
        except Exception as exc:
            raise WindowError(f"matching failed: {exc}") from None
        self.timer("matching", time.perf_counter() - t)
        for k, v in (mtimes or {}).items():
            self.log("matching_timing", cluster=cluster.id, stage=k, seconds=v)
        if len(np.asarray(tracks.index)) < self.bundle.min_inliers:
            raise WindowError(f"only {len(np.asarray(tracks.index))} tracks (min {self.bundle.min_inliers})")
        return window_tracks(tracks, self.store, frames, camera), pairs

    def _initialise(self, cluster: Cluster, frames: dict[int, Frame], t2d: WindowTracks2D,
                    pairs: dict[tuple[int, int], Any], anchors: list[int], carried: np.ndarray,
                    n_carried: int) -> tuple[dict[int, Pose], np.ndarray, list[int]]:
        """Initial poses and points; without enough carried tie-points the chain breaks and
        the window starts from two views (no anchors then)."""
        t = time.perf_counter()
        poses: dict[int, Pose] = {f: self.chain.posed[f] for f in anchors}
        two_view = not anchors or n_carried < 12
        if two_view:
            if anchors:
                self.log("chain_break", cluster=cluster.id, level="warning",
                         message=f"cluster {cluster.id}: only {n_carried} tie-points carried over; "
                         "re-initialising from GNSS (scale continuity is lost here)")
            poses, anchors = {}, []
        poses, points = initialise_window(t2d.track_frames, frames, t2d.rays, t2d.has, pairs, poses, carried,
                                          two_view, self.bundle.min_inliers, self.flight, self.georef)
        self.timer("ba_init", time.perf_counter() - t)
        if poses is None:
            raise WindowError("could not initialise the window")
        return poses, points, anchors

    def _adjust(self, wp: Any) -> RobustSolution:
        t = time.perf_counter()
        try:
            return solve_robust(self.backend, wp, self.bundle.max_reprojection_px)
        except Exception as exc:
            raise WindowError(f"solver failed: {exc}") from None
        finally:
            self.timer("ba", time.perf_counter() - t)

    def _gate(self, rs: RobustSolution, t2d: WindowTracks2D, t_start: float, init_mode: str, n_carried: int,
              refine: tuple[str, ...]) -> BAStats:
        """The window's statistics; a solution that did not converge, ends above twice the
        outlier limit or keeps too few points is rejected."""
        sol = rs.solution
        stats = BAStats(
            backend=self.backend_name,
            converged=bool(sol.converged),
            iterations=rs.iterations,
            rmse_initial=rs.rmse_initial,
            rmse_final=float(sol.rmse_final),
            n_points=len(sol.points),
            n_observations=len(rs.problem.obs_point),
            seconds=time.perf_counter() - t_start,
            status="ok",
            message=f"init={init_mode}; pixels at matching scale {t2d.scale[0]:.4g}; "
            f"{rs.removed} outlier observations removed; carried points {n_carried}; "
            f"refined {','.join(refine) or 'nothing'}",
        )
        too_high = not np.isfinite(sol.rmse_final) or sol.rmse_final > 2.0 * self.bundle.max_reprojection_px
        if not sol.converged or too_high or len(sol.points) < self.bundle.min_inliers:
            raise WindowError(
                f"BA rejected (converged={sol.converged}, rmse={sol.rmse_final:.2f} px, "
                f"points={len(sol.points)}{'; ' + sol.message if sol.message else ''})")
        return stats

    def _check_geometry(self, rs: RobustSolution, frames: dict[int, Frame]) -> None:
        """The geometry gates (:mod:`.gates`): a window whose baselines or centres contradict
        GNSS, or whose cameras look implausibly, is rejected."""
        poses, fixed = rs.solution.poses, rs.problem.fixed
        agreement = gnss_agreement(poses, fixed, frames, self.georef, self.bundle)
        self.log("window_gnss_agreement", baseline_sigmas=round(agreement.baseline, 2),
                 centre_sigmas=None if agreement.centre is None else round(agreement.centre, 2),
                 frames=agreement.frames)
        reason = gnss_contradiction(agreement, self.bundle.gnss_gate_k) or \
            implausible_attitude(poses, fixed, frames, self.georef, self.bundle)
        if reason is not None:
            raise WindowError(reason)

    def _commit(self, rs: RobustSolution, t2d: WindowTracks2D, frames: dict[int, Frame], carried: np.ndarray,
                anchors: list[int], window: list[int], camera: CameraModel) -> CameraModel:
        """Hand the solved window on: the refined camera to the flight, its frames to the
        georeference, its tie-points to the chain, the heading offset to the flight."""
        sol = rs.solution
        sx, sy = t2d.scale
        full_cam = dataclasses.replace(
            camera, fx=sol.camera.fx / sx, fy=sol.camera.fy / sy, k1=sol.camera.k1, k2=sol.camera.k2
        )
        self.flight.camera = full_cam
        for f, p in sol.poses.items():
            if f not in rs.problem.fixed:
                self.georef.observe(frames[f], p)
        self.chain.remember(t2d.track_frames, t2d.kp_idx[rs.pts_idx], sol.points, carried[rs.pts_idx], anchors,
                            t2d.feats, dict(sol.poses), window)
        self.georef.update()
        offset = heading_offset(frames, sol.poses, self.georef)
        if offset is not None:
            self.flight.heading_offset = offset
        self.flight.learn_ground(sol.points)
        return full_cam

    def _result(self, cluster: Cluster, frames: dict[int, Frame], rs: RobustSolution, t2d: WindowTracks2D,
                stats: BAStats, full_cam: CameraModel, defer_members: bool, t_start: float) -> WindowResult:
        """The window's result: poses, tie-points (coloured from the middle frame), anchors."""
        sol, track_frames = rs.solution, t2d.track_frames
        fixed = rs.problem.fixed
        points = SolvedPoints.from_solution(sol, rs.problem.obs_point, rs.problem.obs_frame, track_frames, full_cam,
                                            1.0 / t2d.scale[0], self.bundle.max_reprojection_px,
                                            self.bundle.min_triangulation_deg)
        result_poses = dict(sol.poses)
        anchors_mid = points.anchors(cluster.middle, sol.poses[cluster.middle], points.seen_by(cluster.middle))
        # The cluster's other posed frames keep the reliable points they observe.
        frame_anchors = {cluster.middle: anchors_mid}
        for f in track_frames:
            if f in cluster.frames and f != cluster.middle and f in result_poses and f not in fixed:
                frame_anchors[f] = points.anchors(f, result_poses[f], points.seen_by(f))
        if self.work_dir is not None:
            save_anchors(self.work_dir / f"anchors_{cluster.id:04d}.npz", anchors_mid, full_cam,
                         sol.poses[cluster.middle])
        colors = None
        mid_feat = t2d.feats.get(cluster.middle)
        if cluster.middle in track_frames and mid_feat is not None and mid_feat.colors is not None:
            rows = t2d.kp_idx[rs.pts_idx, track_frames.index(cluster.middle)]
            colors = np.zeros((len(sol.points), 3), np.uint8)
            colors[rows >= 0] = mid_feat.colors[rows[rows >= 0]]
        stats.seconds = time.perf_counter() - t_start
        result = WindowResult(
            cluster=cluster.id, poses=result_poses, localized={}, stats=stats, points=sol.points,
            point_colors=colors, residuals=sol.residuals, anchors=anchors_mid, fixed=sorted(fixed),
            fallback=False, camera=full_cam, frame_anchors=frame_anchors, segment=self.segment,
        )
        self._pending = (result, cluster, frames, points)
        if not defer_members:
            self.localize_pending()
        return result

    def localize_pending(self) -> None:
        """Pose the last solved window's other cluster members (see :meth:`solve`): PnP poses
        into ``result.localized``, their anchors into ``result.frame_anchors``, their GNSS
        fixes into the georeference. Does nothing when nothing is pending."""
        pending, self._pending = self._pending, None
        if pending is None:
            return
        result, cluster, frames, points = pending
        t = time.perf_counter()
        members: dict[int, Pose] = {}
        if self.bundle.localize_members:
            members = localize_members(cluster, frames, result.camera, result.poses, self.chain, self.matcher,
                                       self.bundle.member_width, self.log)
        self.timer("localize", time.perf_counter() - t)
        for f, p in members.items():
            self.georef.observe(frames[f], p)
            result.frame_anchors.setdefault(f, points.anchors(f, p))
        if members:
            self.georef.update()
        result.localized = members

    # ------------------------------------------------------------------
    def calibrate(self, frames: dict[int, Frame], refine: tuple[str, ...]) -> FinalAdjustment | None:
        """Self-calibration of the camera from every window kept (``zedmap calibrate``; needs
        :meth:`keep_tracks` before the flight): see :func:`.flight_adjust.self_calibrate`."""
        self.localize_pending()
        if self.flight.camera is None:
            return None
        return self_calibrate(self.chain.track_log or [], self.backend, self.flight.camera, frames,
                              self.georef, self.bundle, refine)

    def adjust_globally(self, frames: dict[int, Frame], windows: list[WindowResult]) -> FinalAdjustment | None:
        """The final adjustment of every window solved so far (:func:`.flight_adjust.adjust_flight`);
        ``bundle.final_intrinsics`` are shared by the flight when the windows refine intrinsics."""
        self.localize_pending()
        camera = self.flight.camera
        if not self.chain.track_log or camera is None:
            return None
        refine = self.bundle.final_intrinsics_names() \
            if refined_intrinsics(self.bundle.refine_intrinsics, camera, anchored=True) else ()
        result = adjust_flight(self.chain.track_log, self.backend, camera, frames, windows, self.georef,
                               self.bundle, refine, self.log, self.timer)
        if result is not None:
            self.flight.camera = result.camera
        return result

    # ------------------------------------------------------------------
    def _fallback(self, cluster: Cluster, frames: dict[int, Frame], window: list[int], reason: str,
                  t_start: float) -> WindowResult:
        """GNSS/metadata-only poses for a failed window (flagged, the run continues)."""
        poses = {}
        for f in window:
            pose = metadata_pose_of(frames[f], frames, self.flight, self.georef)
            if pose is not None:
                poses[f] = pose
        self.log("window_failed", level="warning", cluster=cluster.id, reason=reason,
                 message=f"cluster {cluster.id}: bundle adjustment failed ({reason}); "
                 "its frames use GNSS-only poses")
        return WindowResult(
            cluster=cluster.id,
            poses=poses,
            stats=BAStats(backend=self.backend_name, converged=False, status="failed",
                          message=reason, seconds=time.perf_counter() - t_start),
            points=np.zeros((0, 3)),
            anchors=None,
            fixed=[],
            fallback=True,
            camera=self.flight.camera,
            segment=self.segment,
        )


def heading_offset(frames: dict[int, Frame], poses: dict[int, Pose], georef: Georeferencer) -> float | None:
    """Camera yaw relative to the direction of travel (degrees, rounded to a multiple of 90)
    from a solved window, for frames without heading metadata; ``None`` when not learnt."""
    ids = sorted(poses)
    if len(ids) < 2:
        return None
    a, b = frames[ids[0]], frames[ids[-1]]
    if a.heading is not None or a.position is None or b.position is None:
        return None
    d = b.position[:2] - a.position[:2]
    if np.hypot(*d) < 1.0:
        return None
    track = np.degrees(np.arctan2(d[0], d[1]))
    yaw = ypr_from_rotation(georef.similarity.apply_pose(poses[ids[len(ids) // 2]]).R)[0]
    off = (yaw - track + 180.0) % 360.0 - 180.0
    return float(round(off / 90.0) * 90.0)
