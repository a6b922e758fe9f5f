"""Bundle adjustment of one cluster window with pose anchors (paper 3.1-3.2).

For each closed cluster, :class:`WindowSolver`:

1. matches the window's frames (the middle frame and its neighbours) and the
   pose-anchor frames kept from the previous window, and builds tracks;
2. initialises the poses: by PnP against the previous window's tie-points
   seen in the anchor frames (which carries scale and orientation over), or,
   for the first window or after a break in the chain, from a two-view
   reconstruction aligned to GNSS and the gravity direction;
3. solves the Huber-robust BA with the chosen backend: anchor frames fixed
   (the carried tie-points too when one anchor alone, or a refined focal
   length, leaves the gauge weak; otherwise they are re-adjusted), GNSS
   camera-centre priors on the others, a
   gravity prior on the tilt when nothing is fixed, shared intrinsics refined
   when they were only guessed from EXIF; outlier observations are removed
   and the window solved again;
4. makes the middle frame's sparse depth anchors with uncertainties.

A window that fails (too few matches, no convergence, high error) is a
result, not an exception: its frames fall back to GNSS/metadata poses,
flagged ``fallback``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import ZedmapError
from ..geometry import rotation_from_ypr
from ..georef import ControlObservation, GeorefObservation, Similarity, estimate_similarity
from ..matching import FeatureStore, match_window
from ..model import Anchors, BAStats, CameraModel, Cluster, Frame, Pose, WindowResult
from ..stages import BAProblem, BundleAdjuster, BundleParams, Matcher, MatcherParams
from .anchors import make_anchors, save_anchors
from .final import FinalAdjustment, WindowTracks, adjust_globally, moved_with, with_intrinsics
from .triangulate import max_ray_angle, triangulate_tracks

NADIR = np.array([0.0, 0.0, -1.0])


def metadata_pose(frame: Frame, heading: float | None, center: np.ndarray) -> Pose:
    """Pose from metadata alone: ``center`` (world metres) and gimbal/heading attitude."""
    yaw = heading if heading is not None else 0.0
    pitch, roll = -90.0, 0.0
    if frame.gimbal is not None and frame.gimbal.pitch < -30.0:
        pitch, roll = frame.gimbal.pitch, frame.gimbal.roll
    return Pose(R=rotation_from_ypr(yaw, pitch, roll), C=np.asarray(center, dtype=float))


def prior_axis(
    frame: Frame, gimbal_sigma_deg: float = 0.5, nadir_sigma_deg: float = 3.0
) -> tuple[np.ndarray, float]:
    """Expected optical axis (world) and its sigma (radians): the gimbal's if reported,
    else straight down (a mapping flight without attitude metadata)."""
    if frame.gimbal is not None and frame.gimbal.pitch < -30.0:
        R = rotation_from_ypr(frame.gimbal.yaw, frame.gimbal.pitch, frame.gimbal.roll)
        return R[2].copy(), np.radians(gimbal_sigma_deg)
    return NADIR.copy(), np.radians(nadir_sigma_deg)


class WindowSolver:
    """Solves cluster windows one after another, carrying pose anchors forward.

    Keeps the chain state: the previous window's poses, tie-points and their
    keypoints in each frame; the running georeference (model -> project frame)
    estimated from every adjusted frame's GNSS fix; the refined camera.
    """

    def __init__(
        self,
        matcher: Matcher,
        matcher_params: MatcherParams,
        backend: BundleAdjuster,
        backend_name: str,
        params: BundleParams,
        log: Callable[..., None],
        timer: Callable[[str, float], None],
        work_dir: Path | None = None,
        metric: bool = True,
        flight_height: float | None = None,
    ) -> None:
        self.matcher = matcher
        self.matcher_params = matcher_params
        self.backend = backend
        self.backend_name = backend_name
        self.params = params
        self.log = log
        self.timer = timer
        self.work_dir = work_dir
        self.metric = metric
        self.flight_height = flight_height
        self.store = FeatureStore(matcher, matcher_params)
        self.georef_obs: dict[int, GeorefObservation] = {}
        self.georef = Similarity()
        # Chain state: a local map of recent tie-points (model frame) and, for each
        # recently adjusted frame, its pose and keypoint index -> map point id.
        self._map_xyz = np.zeros((0, 3))
        self._kp_pid: dict[int, np.ndarray] = {}
        self._posed: dict[int, Pose] = {}
        self._camera: CameraModel | None = None
        # Every solved window's tie-points, for the final adjustment (it grows with the
        # flight: kept only when that is on, or when a caller sets a list, e.g.
        # benchmarks/bench_global_ba.py; see :meth:`_remember`).
        self.track_log: list[WindowTracks] | None = [] if params.final_adjustment else None
        self._pending: tuple[Any, ...] | None = None  # members of the last window still to pose
        self._heading_offset: float | None = None

    # ------------------------------------------------------------------
    def _prior_axis(self, frame: Frame) -> tuple[np.ndarray, float]:
        return prior_axis(frame, self.params.gimbal_sigma_deg, self.params.nadir_sigma_deg)

    def _refine_names(self, camera: CameraModel, anchored: bool) -> tuple[str, ...]:
        mode = self.params.refine_intrinsics
        if mode == "none":
            return ()
        if mode == "auto" and not camera.guessed:
            return ()
        if mode not in ("auto", "focal+radial", "radial"):
            raise ZedmapError(
                f"bundle_adjuster.refine_intrinsics must be auto, none, radial or focal+radial, not {mode!r}"
            )
        # Focal length is only well determined once pose anchors fix the scale.
        if mode == "radial" or not anchored:
            return ("k1", "k2")
        return ("f", "k1", "k2")

    def _heading(self, frame: Frame, frames: dict[int, Frame]) -> float | None:
        if frame.heading is not None:
            return frame.heading
        prev = frames.get(frame.index - 1)
        nxt = frames.get(frame.index + 1)
        a, b = (prev, frame) if prev is not None else (frame, nxt)
        if a is None or b is None or a.position is None or b.position is None:
            return None
        d = b.position[:2] - a.position[:2]
        if np.hypot(*d) < 1e-3:
            return None
        return float(np.degrees(np.arctan2(d[0], d[1])) + (self._heading_offset or 0.0))

    def _gnss_model(self, frame: Frame) -> np.ndarray | None:
        """The frame's GNSS position mapped into the model frame (metres)."""
        if frame.position is None:
            return None
        return self.georef.inverse_apply(frame.position[None])[0]

    # ------------------------------------------------------------------
    def solve(
        self,
        cluster: Cluster,
        frames: dict[int, Frame],
        camera: CameraModel,
        previous: WindowResult | None,
        defer_members: bool = False,
    ) -> WindowResult:
        """Bundle-adjust ``cluster.window`` with the previous window's last frames fixed.

        The cluster's other members are then posed by PnP on the window's
        tie-points (``localized``, with their anchors and GNSS fixes for the
        georeference). With ``defer_members`` that step waits for
        :meth:`localize_pending`, so that a caller can hand the middle frame's
        depth to another thread first; the result is completed in place.
        """
        self.localize_pending()  # a previous window's members come first
        t_start = time.perf_counter()
        if self._camera is None:
            self._camera = camera
        camera = self._camera
        window = list(cluster.window)
        # While the focal length is refined (anchored windows, guessed intrinsics) the
        # carried tie-points are held fixed (see below), and fewer anchors serve better:
        # more fixed structure from older windows raised Toledo's reprojection RMSE
        # (0.45 -> 0.56 px) and its time.
        holding = "f" in self._refine_names(camera, anchored=True)
        n_anchors = min(self.params.anchor_frames, self.params.held_anchor_frames) if holding \
            else self.params.anchor_frames
        anchors = self._choose_anchors(window, frames, previous, n_anchors)
        all_ids = sorted(set(window) | set(anchors))
        fr = [frames[i] for i in all_ids]

        t = time.perf_counter()
        try:
            tracks, pairs, mtimes = match_window(
                self.store, self.matcher, fr, camera, threshold_px=1.0,
                only_pairs=self._pairs_to_match(window, anchors),
            )
        except Exception as exc:
            return self._fallback(cluster, frames, window, anchors, previous, f"matching failed: {exc}", t_start)
        self.timer("matching", time.perf_counter() - t)
        for k, v in (mtimes or {}).items():
            self.log("matching_timing", cluster=cluster.id, stage=k, seconds=v)

        track_frames = list(tracks.frames)
        kp_idx = np.asarray(tracks.index)  # (T, F), -1 = missing
        sx, sy = self.store.scales_of(track_frames[0])
        cam_m = dataclasses.replace(
            camera,
            width=int(round(camera.width * sx)),
            height=int(round(camera.height * sy)),
            fx=camera.fx * sx,
            fy=camera.fy * sy,
            cx=(camera.cx + 0.5) * sx - 0.5,
            cy=(camera.cy + 0.5) * sy - 0.5,
        )
        if len(kp_idx) < self.params.min_inliers:
            return self._fallback(cluster, frames, window, anchors, previous,
                                  f"only {len(kp_idx)} tracks (min {self.params.min_inliers})", t_start)
        feats = {f: self.store.get(frames[f]) for f in track_frames}
        T, F = kp_idx.shape
        uv_full = np.full((T, F, 2), np.nan)
        for j, f in enumerate(track_frames):
            m = kp_idx[:, j] >= 0
            uv_full[m, j] = feats[f].keypoints[kp_idx[m, j]]
        has = kp_idx >= 0
        rays = np.full((T, F, 2), np.nan)
        for j in range(F):
            m = has[:, j]
            if m.any():
                rays[m, j] = camera.pixel_rays(uv_full[m, j])[:, :2]

        # ---- carried tie-points (structure anchors) --------------------
        carried = np.full((T, 3), np.nan)
        for j, f in enumerate(track_frames):
            lut = self._kp_pid.get(f)
            if f not in anchors or lut is None:
                continue
            m = has[:, j] & ~np.isfinite(carried[:, 0])  # the first anchor's point wins
            m &= kp_idx[:, j] < len(lut)
            pid = np.full(T, -1)
            pid[m] = lut[kp_idx[m, j]]
            ok = pid >= 0
            carried[ok] = self._map_xyz[pid[ok]]
        n_carried = int(np.isfinite(carried[:, 0]).sum())

        # ---- initial poses ----------------------------------------------
        t = time.perf_counter()
        poses: dict[int, Pose] = {f: self._posed[f] for f in anchors}
        init_mode = "pnp-on-anchors"
        if not anchors or n_carried < 12:
            if anchors:
                self.log("chain_break", cluster=cluster.id, level="warning",
                         message=f"cluster {cluster.id}: only {n_carried} tie-points carried over; "
                         "re-initialising from GNSS (scale continuity is lost here)")
            poses = {}
            anchors = []
            init_mode = "two-view"
        poses, points = self._initialise(
            cluster, frames, track_frames, rays, has, pairs, poses, carried, init_mode
        )
        self.timer("ba_init", time.perf_counter() - t)
        if poses is None:
            return self._fallback(cluster, frames, window, anchors, previous,
                                  "could not initialise the window", t_start)

        # ---- BA problem --------------------------------------------------
        fixed = set(anchors)
        fixed_pts = np.isfinite(carried[:, 0])
        valid_pt = np.isfinite(points[:, 0])
        pose_list = [poses.get(f) for f in track_frames]
        centers = np.array([p.C if p is not None else [np.nan] * 3 for p in pose_list])
        obs_mask = has & np.array([p is not None for p in pose_list])[None, :] & valid_pt[:, None]
        angles = max_ray_angle(np.nan_to_num(points), obs_mask, np.nan_to_num(centers))
        good = valid_pt & (obs_mask.sum(1) >= 2) & ((angles >= 0.5 * self.params.min_triangulation_deg) | fixed_pts)
        # Cheirality and a coarse reprojection check at initialisation.
        for j, f in enumerate(track_frames):
            p = poses.get(f)
            if p is None:
                continue
            z = ((points - p.C) @ p.R.T)[:, 2]
            good &= ~(obs_mask[:, j] & ~(z > 0))
        pts_idx = np.nonzero(good)[0]
        if len(pts_idx) < self.params.min_inliers:
            return self._fallback(cluster, frames, window, anchors, previous,
                                  f"only {len(pts_idx)} points triangulated", t_start)
        remap = np.full(T, -1)
        remap[pts_idx] = np.arange(len(pts_idx))
        o_t, o_j = np.nonzero(obs_mask[pts_idx])
        obs_frame = np.array([track_frames[j] for j in o_j])
        obs_point = o_t
        uv_m = uv_full[pts_idx[o_t], o_j]
        obs_uv = np.column_stack([(uv_m[:, 0] + 0.5) * sx - 0.5, (uv_m[:, 1] + 0.5) * sy - 0.5])

        priors: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        gs = self.georef.s
        factor = self.params.anchored_prior_factor if fixed else 1.0
        for f in track_frames:
            if f in fixed or f not in poses or factor <= 0:
                continue
            g = self._gnss_model(frames[f])
            if g is not None:
                sig = np.array([self.params.gnss_sigma_xy] * 2 + [self.params.gnss_sigma_z]) * factor / gs
                priors[f] = (g, sig)
        axis_priors: dict[int, tuple[np.ndarray, float]] = {}
        if not fixed:
            for f in track_frames:
                if f in poses:
                    a, s_a = self._prior_axis(frames[f])
                    axis_priors[f] = (self.georef.R.T @ a, s_a)
        if not fixed and not priors and not self.metric:
            fixed = {track_frames[0]}  # no GNSS: fix the gauge on the first camera
        elif not fixed and not priors:
            fixed = {track_frames[0]}
        refine = self._refine_names(camera, anchored=bool(anchors))
        # Two or more fixed poses hold the gauge (position, orientation, scale) on
        # their own: the carried tie-points then start from their old positions but
        # are re-adjusted with the new views. Held fixed, their triangulation errors
        # from the earlier window bend the chain (simulated 40-frame 4-strip flights:
        # camera-centre RMSE 6.2 -> 4.0 cm, last cluster 10.6 -> 4.3 cm). They stay
        # fixed with a single anchor pose (the scale would be free) and while the
        # focal length is refined: over flat ground, focal length and the new frames'
        # heights trade off once the points may move, and LM creeps along that
        # direction without converging (two of Brighton's windows at 1200 px).
        hold_pts = fixed_pts & ((len(fixed) < 2) | holding)
        problem = BAProblem(
            camera=cam_m,
            poses={f: poses[f] for f in track_frames if f in poses},
            fixed=fixed,
            priors=priors,
            points=points[pts_idx].copy(),
            obs_frame=obs_frame,
            obs_point=obs_point,
            obs_uv=obs_uv,
            huber_px=self.params.huber_px,
            max_iterations=self.params.max_iterations,
            refine_intrinsics=refine,
            fixed_points=hold_pts[pts_idx],
            axis_priors=axis_priors,
        )
        t = time.perf_counter()
        try:
            sol = self.backend.solve(problem)
            rmse_initial = sol.rmse_initial
            iters = sol.iterations
            # Second round without outlier observations.
            e = np.linalg.norm(sol.residuals, axis=1)
            keep_obs = e <= self.params.max_reprojection_px
            counts = np.bincount(obs_point[keep_obs], minlength=len(pts_idx))
            keep_pt = (counts >= 2) | problem.fixed_points
            keep_obs &= keep_pt[obs_point]
            n_removed = int((~keep_obs).sum())
            if n_removed:
                new_id = np.full(len(pts_idx), -1)
                new_id[keep_pt] = np.arange(int(keep_pt.sum()))
                problem = dataclasses.replace(
                    problem,
                    camera=sol.camera,
                    poses=sol.poses,
                    points=sol.points[keep_pt],
                    obs_frame=obs_frame[keep_obs],
                    obs_point=new_id[obs_point[keep_obs]],
                    obs_uv=obs_uv[keep_obs],
                    fixed_points=problem.fixed_points[keep_pt],
                )
                pts_idx = pts_idx[keep_pt]
                obs_frame, obs_point = problem.obs_frame, problem.obs_point
                sol = self.backend.solve(problem)
                iters += sol.iterations
        except Exception as exc:
            self.timer("ba", time.perf_counter() - t)
            return self._fallback(cluster, frames, window, anchors, previous, f"solver failed: {exc}", t_start)
        self.timer("ba", time.perf_counter() - t)

        # ---- quality gate --------------------------------------------------
        stats = BAStats(
            backend=self.backend_name,
            converged=bool(sol.converged),
            iterations=int(iters),
            rmse_initial=float(rmse_initial),
            rmse_final=float(sol.rmse_final),
            n_points=len(sol.points),
            n_observations=len(obs_point),
            seconds=time.perf_counter() - t_start,
            status="ok",
            message=f"init={init_mode}; pixels at matching scale {sx:.4g}; "
            f"{n_removed} outlier observations removed; carried points {n_carried}; "
            f"refined {','.join(refine) or 'nothing'}",
        )
        too_high = not np.isfinite(sol.rmse_final) or sol.rmse_final > 2.0 * self.params.max_reprojection_px
        if not sol.converged or too_high or len(sol.points) < self.params.min_inliers:
            return self._fallback(
                cluster, frames, window, anchors, previous,
                f"BA rejected (converged={sol.converged}, rmse={sol.rmse_final:.2f} px, "
                f"points={len(sol.points)}{'; ' + sol.message if sol.message else ''})", t_start,
            )

        # ---- chain state, georeference --------------------------------------
        full_cam = dataclasses.replace(
            camera, fx=sol.camera.fx / sx, fy=sol.camera.fy / sy, k1=sol.camera.k1, k2=sol.camera.k2
        )
        self._camera = full_cam
        result_poses = {f: sol.poses[f] for f in sol.poses}
        for f, p in result_poses.items():
            if f not in fixed:
                self._observe_georef(frames[f], p)
        self._remember(track_frames, kp_idx[pts_idx], sol.points, carried[pts_idx], anchors,
                       feats, result_poses, window)
        self._update_georef()
        self._learn_heading(frames, result_poses)

        # ---- anchors of the middle frame -----------------------------------
        e = np.linalg.norm(sol.residuals, axis=1)
        n_obs = np.bincount(obs_point, minlength=len(sol.points))
        sq = np.bincount(obs_point, weights=e * e, minlength=len(sol.points))
        point_rms = np.sqrt(sq / np.maximum(n_obs, 1))
        max_e = np.zeros(len(sol.points))
        np.maximum.at(max_e, obs_point, e)
        cent = np.array([sol.poses[f].C for f in track_frames])
        obs_full = np.zeros((len(sol.points), F), bool)
        obs_full[obs_point, [track_frames.index(f) for f in obs_frame]] = True
        ang = max_ray_angle(sol.points, obs_full, cent)
        jm = track_frames.index(cluster.middle) if cluster.middle in track_frames else None
        reliable = (max_e <= self.params.max_reprojection_px) & (ang >= self.params.min_triangulation_deg)

        def anchors_of(f: int, pose: Pose, sel: np.ndarray) -> Anchors:
            return make_anchors(f, pose, full_cam, sol.points[sel], point_rms[sel], n_obs[sel], ang[sel],
                                sol.rmse_final, 1.0 / sx)

        anchors_mid = anchors_of(cluster.middle, sol.poses[cluster.middle],
                                 reliable & obs_full[:, jm] if jm is not None else reliable)
        # Every other posed frame of the cluster: window frames keep the points they
        # observe; members (PnP-posed) get the window's points projected.
        frame_anchors = {cluster.middle: anchors_mid}
        for j, f in enumerate(track_frames):
            if f in cluster.frames and f != cluster.middle and f in result_poses and f not in fixed:
                frame_anchors[f] = anchors_of(f, result_poses[f], reliable & obs_full[:, j])
        if self.work_dir is not None:
            save_anchors(self.work_dir / f"anchors_{cluster.id:04d}.npz", anchors_mid, full_cam,
                         sol.poses[cluster.middle])
        colors = None
        mid_feat = feats.get(cluster.middle)
        if jm is not None and mid_feat is not None and mid_feat.colors is not None:
            rows = kp_idx[pts_idx, jm]
            colors = np.zeros((len(sol.points), 3), np.uint8)
            colors[rows >= 0] = mid_feat.colors[rows[rows >= 0]]
        stats.seconds = time.perf_counter() - t_start
        result = WindowResult(
            cluster=cluster.id,
            poses=result_poses,
            localized={},
            stats=stats,
            points=sol.points,
            point_colors=colors,
            residuals=sol.residuals,
            anchors=anchors_mid,
            fixed=sorted(fixed),
            fallback=False,
            camera=full_cam,
            frame_anchors=frame_anchors,
        )
        self._pending = (result, cluster, frames, lambda f, p: anchors_of(f, p, reliable))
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
        result, cluster, frames, member_anchors = pending
        t = time.perf_counter()
        members = self._localize_members(cluster, frames, result.camera, result.poses)
        self.timer("localize", time.perf_counter() - t)
        for f, p in members.items():
            self._observe_georef(frames[f], p)
            result.frame_anchors.setdefault(f, member_anchors(f, p))
        if members:
            self._update_georef()
        result.localized = members

    # ------------------------------------------------------------------
    def _localize_members(
        self, cluster: Cluster, frames: dict[int, Frame], camera: CameraModel, poses: dict[int, Pose]
    ) -> dict[int, Pose]:
        """Poses of the cluster's frames outside the BA window, by PnP on the window's tie-points.

        Each member is matched against the nearest window frame; its keypoints
        matched to tie-points of that frame give 2D-3D correspondences for a
        RANSAC PnP and a refinement on the inliers. Members are not added to the
        map (the BA window stays the paper's three frames); their poses give
        every frame a refined camera and add their GNSS fixes to the
        georeference.
        """
        out: dict[int, Pose] = {}
        if not self.params.localize_members:
            return out
        ids = [f for f in cluster.frames if f not in poses]
        for f in ids:
            ref = min((w for w in cluster.window if w in self._kp_pid), key=lambda w: abs(w - f), default=None)
            if ref is None:
                continue
            try:
                fm = self.store.get(frames[f], max_width=self.params.member_width or None)
                fr = self.store.get(frames[ref])
                matches = self.matcher.match(fm, fr)
            except Exception as exc:
                self.log("member_unlocalized", frame=f, reason=str(exc))
                continue
            lut = self._kp_pid[ref]
            if len(matches) == 0:
                continue
            pid = lut[np.clip(matches[:, 1], 0, len(lut) - 1)]
            ok = (pid >= 0) & (matches[:, 1] < len(lut))
            if ok.sum() < 20:
                self.log("member_unlocalized", frame=f, reason=f"{int(ok.sum())} 2D-3D matches")
                continue
            obj = self._map_xyz[pid[ok]]
            img = camera.pixel_rays(fm.keypoints[matches[ok, 0]])[:, :2]
            thr = 2.0 / (camera.fx * self.store.scale_of(f))
            good, rvec, tvec, inl = cv2.solvePnPRansac(
                obj, img, np.eye(3), None, reprojectionError=thr, iterationsCount=300,
                confidence=0.999, flags=cv2.SOLVEPNP_EPNP,
            )
            if not good or inl is None or len(inl) < 15:
                self.log("member_unlocalized", frame=f, reason="PnP failed")
                continue
            inl = inl.ravel()
            rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], np.eye(3), None, rvec, tvec)
            R, _ = cv2.Rodrigues(rvec)
            out[f] = Pose(R=R, C=(-R.T @ tvec).ravel())
        # Members are not kept in the feature store: no later window needs them.
        for f in ids:
            if f not in self._kp_pid:
                self.store.drop(f)
        return out

    @staticmethod
    def _pairs_to_match(window: list[int], anchors: list[int]) -> list[tuple[int, int]]:
        """Every pair of window frames, and each anchor frame with the two window frames
        nearest to it in the stream (anchor-anchor pairs add nothing: both are fixed)."""
        out = [(a, b) for i, a in enumerate(window) for b in window[i + 1:]]
        for a in anchors:
            for w in sorted(window, key=lambda f: abs(f - a))[:2]:
                out.append((a, w))
        return out

    def _choose_anchors(
        self, window: list[int], frames: dict[int, Frame], previous: WindowResult | None, m: int
    ) -> list[int]:
        """Pose anchors: the ``m`` adjusted frames nearest to the window.

        Candidates are the recently adjusted frames whose tie-points are kept;
        nearest means the horizontal distance from the candidate's centre to
        the window's middle frame (its GNSS position in the model frame, or the
        last adjusted frame when there is no GNSS). Along a straight strip these
        are the last frames of the previous window; after a turn they include
        the side-neighbours on the previous strip, which keeps the heading from
        drifting at strip changes.
        """
        cands = [f for f in self._posed if f not in window and f in self._kp_pid]
        if m <= 0 or not cands or previous is None:
            return []
        mid = frames[window[len(window) // 2]]
        target = self._gnss_model(mid)
        if target is None:
            target = self._posed[max(self._posed)].C
        last = max(self._posed)
        d = {f: float(np.hypot(*(self._posed[f].C[:2] - target[:2]))) for f in cands}
        chosen = sorted(cands, key=lambda f: d[f])[:m]
        if last in cands and last not in chosen:
            chosen[-1] = last  # always keep the chain's newest frame
        return sorted(chosen)

    def _remember(
        self,
        track_frames: list[int],
        kp_rows: np.ndarray,
        points: np.ndarray,
        carried: np.ndarray,
        anchors: list[int],
        feats: dict[int, Any],
        poses: dict[int, Pose],
        window: list[int],
        keep_frames: int = 12,
    ) -> None:
        """Add the window's tie-points to the local map and forget old frames.

        With :attr:`track_log` a list (``bundle_adjuster.final_adjustment``, or set by a
        caller), the window's tie-points are also appended to it as a
        :class:`~zedmap_gis.bundle.final.WindowTracks` (full-resolution pixels).
        """
        if self.track_log is not None:
            t_idx, j_idx = np.nonzero(kp_rows >= 0)
            uv = np.empty((len(t_idx), 2))
            for j, f in enumerate(track_frames):
                sel = j_idx == j
                uv[sel] = feats[f].keypoints[kp_rows[t_idx[sel], j]]
            self.track_log.append(WindowTracks(
                obs_frame=np.asarray(track_frames, dtype=np.int64)[j_idx], obs_point=t_idx.astype(np.int64),
                obs_uv=uv, points=np.array(points, dtype=float, copy=True), poses=dict(poses),
                scale=self.store.scales_of(track_frames[0]),
            ))
        carried_ok = np.isfinite(carried[:, 0])
        gid = np.full(len(points), -1)
        # A carried point keeps its id (found through any anchor frame's lookup).
        for j, f in enumerate(track_frames):
            lut = self._kp_pid.get(f)
            if lut is None or f not in anchors:
                continue
            rows = kp_rows[:, j]
            sel = carried_ok & (gid < 0) & (rows >= 0) & (rows < len(lut))
            gid[sel] = lut[rows[sel]]
        new = gid < 0
        self._map_xyz[gid[~new]] = points[~new]  # re-adjusted carried points move
        start = len(self._map_xyz)
        gid[new] = start + np.arange(int(new.sum()))
        self._map_xyz = np.vstack([self._map_xyz, points[new]])
        for j, f in enumerate(track_frames):
            n_kp = len(feats[f].keypoints)
            lut = self._kp_pid.get(f)
            if lut is None or len(lut) != n_kp:
                lut = np.full(n_kp, -1)
            rows = kp_rows[:, j]
            ok = rows >= 0
            lut[rows[ok]] = gid[ok]
            self._kp_pid[f] = lut
        for f, p in poses.items():
            self._posed[f] = p
        # Bounded memory: keep the newest frames' tie-points and features only.
        recent = sorted(self._posed)[-keep_frames:]
        for f in list(self._posed):
            if f not in recent:
                self._posed.pop(f, None)
                self._kp_pid.pop(f, None)
        newest = max(window)
        self.store.keep_only(set(self._kp_pid) | {i for i in self.store.cached() if i > newest})
        used = np.unique(np.concatenate([lut[lut >= 0] for lut in self._kp_pid.values()]))
        remap = np.full(len(self._map_xyz), -1)
        remap[used] = np.arange(len(used))
        self._map_xyz = self._map_xyz[used]
        for lut in self._kp_pid.values():
            ok = lut >= 0
            lut[ok] = remap[lut[ok]]

    # ------------------------------------------------------------------
    def _initialise(
        self,
        cluster: Cluster,
        frames: dict[int, Frame],
        track_frames: list[int],
        rays: np.ndarray,
        has: np.ndarray,
        pairs: dict[tuple[int, int], Any],
        poses: dict[int, Pose],
        carried: np.ndarray,
        mode: str,
    ) -> tuple[dict[int, Pose] | None, np.ndarray]:
        """Incremental initialisation: seed (anchors or best pair), then PnP + triangulation."""
        F = has.shape[1]
        col = {f: j for j, f in enumerate(track_frames)}
        points = carried.copy()
        local = False
        if mode == "two-view":
            best, best_n = None, 0
            for (a, b), pm in pairs.items():
                n = len(pm.inliers) if getattr(pm, "ok", True) else 0
                if n > best_n and a in col and b in col:
                    best, best_n = (a, b), n
            if best is None or best_n < self.params.min_inliers // 2:
                return None, points
            a, b = best
            pm = pairs[best]
            poses = {a: Pose(R=np.eye(3), C=np.zeros(3))}
            Rab, tab = np.asarray(pm.R, float), np.asarray(pm.t, float).ravel()
            tab = tab / max(np.linalg.norm(tab), 1e-12)
            poses[b] = Pose(R=Rab, C=-Rab.T @ tab)
            local = True
        # PnP loop.
        for _ in range(F):
            pose_list = [poses.get(f) for f in track_frames]
            known = np.array([p is not None for p in pose_list])
            tri = triangulate_tracks(rays, has & known[None, :], pose_list)
            new = ~np.isfinite(points[:, 0]) & np.isfinite(tri[:, 0])
            points[new] = tri[new]
            todo = [f for f in track_frames if f not in poses]
            if not todo:
                break
            best_f, best_m = None, 0
            for f in todo:
                m = has[:, col[f]] & np.isfinite(points[:, 0])
                if m.sum() > best_m:
                    best_f, best_m = f, int(m.sum())
            if best_f is None or best_m < 12:
                break
            j = col[best_f]
            m = has[:, j] & np.isfinite(points[:, 0])
            obj = points[m].astype(np.float64)
            img = rays[m, j].astype(np.float64)
            ok, rvec, tvec, inl = cv2.solvePnPRansac(
                obj, img, np.eye(3), None, reprojectionError=2.0 / frames[best_f].camera.fx
                if frames[best_f].camera else 1e-3,
                iterationsCount=200, confidence=0.999, flags=cv2.SOLVEPNP_EPNP,
            )
            if not ok or inl is None or len(inl) < 8:
                break
            inl = inl.ravel()
            ok, rvec, tvec = cv2.solvePnP(obj[inl], img[inl], np.eye(3), None, rvec, tvec,
                                          useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
            R, _ = cv2.Rodrigues(rvec)
            poses[best_f] = Pose(R=R, C=(-R.T @ tvec).ravel())
        if len(poses) < 2:
            return None, points
        if local:
            poses, points = self._align_local(cluster, frames, poses, points)
            if poses is None:
                return None, points
        # Frames PnP could not place: metadata pose (GNSS mapped into the model frame).
        for f in track_frames:
            if f not in poses:
                g = self._gnss_model(frames[f])
                if g is None:
                    continue
                poses[f] = metadata_pose(frames[f], self._heading(frames[f], frames), g)
        pose_list = [poses.get(f) for f in track_frames]
        known = np.array([p is not None for p in pose_list])
        tri = triangulate_tracks(rays, has & known[None, :], pose_list)
        fill = ~np.isfinite(carried[:, 0])
        points = np.where(fill[:, None], tri, carried)
        return poses, points

    def _align_local(
        self, cluster: Cluster, frames: dict[int, Frame], poses: dict[int, Pose], points: np.ndarray
    ) -> tuple[dict[int, Pose] | None, np.ndarray]:
        """Move a two-view reconstruction (unit baseline) into the model frame.

        With GNSS: the similarity that best maps the camera centres onto their
        GNSS positions (mapped into the model frame) while keeping the mean
        optical axis on the gravity prior. Without GNSS: the first camera's
        axis to nadir, its image top to north, scale from the flight height
        (or unit baseline when unknown).
        """
        ids = sorted(poses)
        obs = []
        for f in ids:
            g = self._gnss_model(frames[f])
            a, s_a = self._prior_axis(frames[f])
            obs.append(GeorefObservation(poses[f].C, g, poses[f].R[2], self.georef.R.T @ a, s_a))
        n_gnss = sum(o.gnss_world is not None for o in obs)
        if n_gnss >= 2:
            sim, stats = estimate_similarity(obs, self.params.gnss_sigma_xy, self.params.gnss_sigma_z)
            if stats.get("status") != "ok" or not np.isfinite(sim.s) or sim.s <= 0:
                return None, points
        else:
            # Gravity from the mean optical axis, heading from the first camera, scale from height.
            axis = np.mean([poses[f].R[2] for f in ids], axis=0)
            axis /= np.linalg.norm(axis)
            R0 = poses[ids[0]].R
            top = -R0[1]
            # Rotation taking axis -> nadir and the image top (projected) -> north.
            z_new = axis
            y_new = top - np.dot(top, z_new) * z_new
            y_new /= np.linalg.norm(y_new)
            x_new = np.cross(z_new, y_new)  # east = down x north
            B = np.vstack([x_new, y_new, z_new])  # rows: model directions of world east, north, down
            Rw = np.diag([1.0, 1.0, -1.0]) @ B  # model -> world (x east, y north, z up): a rotation
            finite = np.isfinite(points[:, 0])
            depth = np.median((points[finite] - poses[ids[0]].C) @ axis) if finite.any() else 1.0
            s = 1.0
            if self.flight_height and depth > 0:
                s = self.flight_height / depth
            h = self.flight_height if self.flight_height else depth
            t = np.array([0.0, 0.0, h]) - s * Rw @ poses[ids[0]].C
            sim = Similarity(s=s, R=Rw, t=t)
        # ``sim`` maps local -> model frame here (GNSS was expressed in the model frame).
        new_poses = {f: sim.apply_pose(p) for f, p in poses.items()}
        new_pts = points.copy()
        fin = np.isfinite(points[:, 0])
        new_pts[fin] = sim.apply(points[fin])
        return new_poses, new_pts

    # ------------------------------------------------------------------
    def _observe_georef(self, frame: Frame, pose: Pose) -> None:
        """Record a posed frame's link to the project frame (GNSS fix, gravity prior)."""
        a, s_a = self._prior_axis(frame)
        self.georef_obs[frame.index] = GeorefObservation(
            center_model=pose.C.copy(),
            gnss_world=frame.position.copy() if frame.position is not None else None,
            axis_model=pose.R[2].copy(),
            axis_prior=a,
            axis_sigma=s_a,
        )

    def _update_georef(self) -> None:
        obs = list(self.georef_obs.values())
        if sum(o.gnss_world is not None for o in obs) < 3:
            return
        sim, stats = estimate_similarity(obs, self.params.gnss_sigma_xy, self.params.gnss_sigma_z)
        if stats.get("status") == "ok":
            self.georef = sim
            self.georef_stats = stats

    def final_georef(
        self, control: list[ControlObservation] | None = None, control_k: float = 4.0
    ) -> tuple[Similarity, dict]:
        """Similarity model -> project frame from every adjusted frame's GNSS fix and attitude,
        and from ground ``control`` points when given (identity without GNSS, unless three or
        more control points are given; see :func:`~zedmap_gis.georef.estimate_similarity`)."""
        obs = list(self.georef_obs.values())
        if sum(o.gnss_world is not None for o in obs) < 2 and len(control or []) < 3:
            return Similarity(), {"status": "no GNSS: local frame"}
        return estimate_similarity(obs, self.params.gnss_sigma_xy, self.params.gnss_sigma_z,
                                   control=control, control_k=control_k)

    def _global_priors(
        self, frames: dict[int, Frame], log: list[WindowTracks]
    ) -> tuple[dict[int, tuple[np.ndarray, np.ndarray]], dict[int, tuple[np.ndarray, float]]]:
        """GNSS priors at full weight and attitude priors (model frame) of every frame in ``log``."""
        gs = self.georef.s
        sig = np.array([self.params.gnss_sigma_xy] * 2 + [self.params.gnss_sigma_z]) / gs
        priors, axes = {}, {}
        for f in {f for tr in log for f in tr.poses}:
            g = self._gnss_model(frames[f])
            if g is not None:
                priors[f] = (g, sig)
            a, s_a = self._prior_axis(frames[f])
            axes[f] = (self.georef.R.T @ a, s_a)
        return priors, axes

    def calibrate(self, frames: dict[int, Frame], refine: tuple[str, ...]) -> FinalAdjustment | None:
        """Self-calibration of the camera from every window's tie-points (``zedmap calibrate``).

        One adjustment of the whole flight with the intrinsics ``refine`` shared
        by it (see :data:`zedmap_gis.stages.INTRINSIC_NAMES`) and a
        free gauge: the GNSS priors (at least three) and attitude priors hold
        it, so no frame keeps the principal point the windows assumed. Its poses
        are not used (the gauge may wander along the block's weak directions,
        see :meth:`adjust_globally`); only its camera is, for a new run. The
        windows are left unchanged. Needs :attr:`track_log`.
        """
        self.localize_pending()
        log = self.track_log or []
        if not log or self._camera is None:
            return None
        priors, axes = self._global_priors(frames, log)
        fixed = set() if len(priors) >= 3 else set(log[0].poses)
        return adjust_globally(
            log, self.backend, self._camera, priors, axes, refine, self.params.huber_px,
            self.params.max_iterations, self.params.max_reprojection_px, fixed=fixed,
        )

    def adjust_globally(self, frames: dict[int, Frame], windows: list[WindowResult]) -> FinalAdjustment | None:
        """The final adjustment (:mod:`zedmap_gis.bundle.final`) of every window solved so far.

        The first window's frames stay fixed (they define the model frame, as in
        the chain); every other adjusted frame gets its GNSS prior at full weight
        and its attitude prior (model frame, through the current georeference);
        ``bundle_adjuster.final_intrinsics`` (``k1``, ``k2`` by default) are shared
        by the flight when the windows refine intrinsics at all. On success the
        windows' poses (``poses``, and the PnP ``localized`` members moved with
        their nearest adjusted frame) and cameras are replaced in place, and
        the georeference observations follow; otherwise nothing changes and
        ``None`` is returned (the reason is logged).
        """
        self.localize_pending()
        log = self.track_log or []
        n_frames = len({f for tr in log for f in tr.poses})
        if not log or self._camera is None:
            return None
        if n_frames > self.params.final_max_frames:
            self.log("final_adjustment", level="warning", status="skipped",
                     message=f"final adjustment skipped: {n_frames} frames (bundle_adjuster.final_max_frames = "
                     f"{self.params.final_max_frames})")
            return None
        priors, axes = self._global_priors(frames, log)
        # The first window's frames stay fixed, as they are for the chain: they define the
        # model frame. With a free gauge and GNSS of metres, LM wanders along the block's
        # weak directions (simulated demo: camera centres 1.3 -> 5.4 cm after a similarity).
        fixed = set(log[0].poses)
        refine = tuple(n for n in self.params.final_intrinsics.replace(" ", "").split(",") if n) \
            if self._refine_names(self._camera, anchored=True) else ()
        t = time.perf_counter()
        try:
            result = adjust_globally(
                log, self.backend, self._camera, priors, axes, refine, self.params.huber_px,
                self.params.max_iterations, self.params.max_reprojection_px, fixed=fixed,
            )
        except Exception as exc:  # the windows' poses stay: a failed refinement loses nothing
            self.log("final_adjustment", level="warning", status="failed",
                     message=f"final adjustment failed ({type(exc).__name__}: {exc}); the windows' poses are kept")
            return None
        finally:
            self.timer("final_adjustment", time.perf_counter() - t)
        if result is None:
            self.log("final_adjustment", level="warning", status="rejected",
                     message="final adjustment did not converge below the windows' error; their poses are kept")
            return None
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
                if f in self.georef_obs:
                    self._observe_georef(frames[f], p)
        self._camera = result.camera
        self.log("final_adjustment", status="ok", **result.stats)
        return result

    def _learn_heading(self, frames: dict[int, Frame], poses: dict[int, Pose]) -> None:
        """Camera yaw relative to the direction of travel, for frames without heading metadata."""
        from ..geometry import ypr_from_rotation

        ids = sorted(poses)
        if len(ids) < 2:
            return
        a, b = frames[ids[0]], frames[ids[-1]]
        if a.heading is not None or a.position is None or b.position is None:
            return
        d = b.position[:2] - a.position[:2]
        if np.hypot(*d) < 1.0:
            return
        track = np.degrees(np.arctan2(d[0], d[1]))
        yaw = ypr_from_rotation(self.georef.apply_pose(poses[ids[len(ids) // 2]]).R)[0]
        off = (yaw - track + 180.0) % 360.0 - 180.0
        self._heading_offset = float(round(off / 90.0) * 90.0)

    @property
    def heading_offset(self) -> float | None:
        return self._heading_offset

    # ------------------------------------------------------------------
    def _fallback(
        self,
        cluster: Cluster,
        frames: dict[int, Frame],
        window: list[int],
        anchors: list[int],
        previous: WindowResult | None,
        reason: str,
        t_start: float,
    ) -> WindowResult:
        """GNSS/metadata-only poses for a failed window (flagged, the run continues)."""
        poses = {}
        for f in window:
            g = self._gnss_model(frames[f])
            if g is not None:
                poses[f] = metadata_pose(frames[f], self._heading(frames[f], frames), g)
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
            camera=self._camera,
        )
