"""The stages of the pipeline: what an implementation is and what it must do.

Each stage is a small protocol below. An implementation is registered under a
name with an :class:`Implementation` record returned from the stage's hook
(see :mod:`zedmap_gis.hookspecs`). Its parameters are a dataclass deriving from
the stage's base parameters; the config validates keys and types against it.

Implementations are created by the runner with ``factory(params, context)``
and must keep their state on the instance (no globals).
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from .model import (
    Anchors,
    CameraModel,
    CloudChunks,
    DepthMap,
    DepthRequest,
    Features,
    LocalFrame,
    PointCloud,
    Pose,
    Products,
)

STAGES = (
    "frame_source",
    "matcher",
    "bundle_adjuster",
    "depth_model",
    "fuser",
    "writer",
    "executor",
)


# --------------------------------------------------------------------------
# Base parameters of each stage (implementations subclass these)
# --------------------------------------------------------------------------
@dataclass
class FrameSourceParams:
    """Parameters of a frame source."""


@dataclass
class MatcherParams:
    """Feature extraction and matching.

    ``max_features`` per frame; ``downsample`` the scale of the copy features
    are extracted on (0.5 = half size, as in the paper), ``max_width`` a cap on
    that copy's width in pixels (0 = none; default 1024: large frames match on a
    smaller copy), ``min_width`` a floor on it (never more than the frame's own
    width; 0 = none, the paper's plain half. The paper halves ~2000 px frames;
    for frames of about 1000 px, 1024 keeps the tie-point precision the pose
    chain lives on: on the 1024 px simulator it makes camera centres about 3x
    more accurate, for about 2x the matching time); ``ratio`` Lowe's ratio-test threshold; ``grid`` cells per
    image side for spreading features.
    """

    max_features: int = 4000
    downsample: float = 0.5
    max_width: int = 1024
    min_width: int = 0
    ratio: float = 0.8
    grid: int = 8


# Camera parameters a bundle adjustment may estimate (BAProblem.refine_intrinsics): the focal
# length (one scale for fx and fy), the principal point and the Brown distortion coefficients.
INTRINSIC_NAMES = ("f", "k1", "k2", "cx", "cy", "p1", "p2", "k3")


@dataclass
class BundleParams:
    """Window bundle adjustment.

    ``huber_px`` the Huber threshold on reprojection residuals (pixels at the
    matching resolution); ``gnss_sigma_xy`` / ``gnss_sigma_z`` the camera-centre
    prior sigmas (metres); ``anchor_frames`` how many already adjusted frames
    stay fixed (the newest, then the nearest: side neighbours on the previous
    strip). The carried tie-points are then re-adjusted, and 4 anchors keep
    80-frame 8-strip simulated flights from drifting (last cluster 1.9 / 2.4 cm
    against 4.7 / 4.1 cm with 2). ``held_anchor_frames`` caps that number while the focal
    length is refined (EXIF-guessed intrinsics), where the carried tie-points
    stay fixed: there 2 (one, the paper's, lost two windows over Brighton's
    canopy when matching at 600 px; 4 raised Toledo's reprojection error and
    time); ``max_iterations`` the solver's limit;
    ``refine_intrinsics`` one of ``"auto"`` (refine focal and radial distortion
    when the intrinsics were guessed from EXIF), ``"none"``, ``"radial"`` or
    ``"focal+radial"``; ``anchored_prior_factor`` multiplies the GNSS sigmas in
    windows anchored to the previous one (the fixed frames and carried
    tie-points already fix scale and orientation there, GNSS then only limits
    drift; 0 drops the priors in anchored windows); ``localize_members`` gives
    the cluster's frames outside the window a pose by PnP on the window's
    tie-points (their GNSS fixes then also enter the georeference), their
    features matched at a width of at most ``member_width`` pixels (0 = the
    window frames' matching width): only a PnP pose needs them;
    ``gimbal_sigma_deg`` the trust in the reported gimbal attitude (the
    gravity direction that fixes the reconstruction's tilt) and
    ``nadir_sigma_deg`` the assumed spread around straight down for frames
    without attitude metadata. ``final_adjustment``: once the stream has
    ended, adjust every window's tie-points and frames together, with GNSS
    priors at full weight and radial distortion shared by the flight, then
    re-fuse the depth maps with the refined poses
    (:mod:`zedmap_gis.bundle.final`); skipped beyond ``final_max_frames``
    adjusted frames. ``final_intrinsics``: the intrinsics it refines, shared
    by the flight, when the windows refine theirs (``refine_intrinsics``, by
    default for intrinsics guessed from EXIF): a comma-separated subset of
    ``k1, k2, k3, cx, cy, p1, p2`` (the focal length is left out on purpose:
    over flat ground it trades against the height above ground). With the
    first window held fixed, the principal point cannot move far from the one
    the windows assumed; ``zedmap calibrate`` estimates it with a free gauge.
    """

    huber_px: float = 1.5
    gnss_sigma_xy: float = 2.0
    gnss_sigma_z: float = 3.0
    anchor_frames: int = 4
    held_anchor_frames: int = 2
    max_iterations: int = 100
    refine_intrinsics: str = "auto"
    max_reprojection_px: float = 2.0
    min_triangulation_deg: float = 2.0
    min_inliers: int = 50
    anchored_prior_factor: float = 10.0
    localize_members: bool = True
    member_width: int = 640
    gimbal_sigma_deg: float = 0.5
    nadir_sigma_deg: float = 3.0
    final_adjustment: bool = False
    final_max_frames: int = 500
    final_intrinsics: str = "k1,k2"

    def __post_init__(self) -> None:
        if not 0 <= self.anchor_frames <= 5:
            raise ValueError(f"anchor_frames must be 0 to 5, not {self.anchor_frames}")
        if not 0 <= self.held_anchor_frames <= 5:
            raise ValueError(f"held_anchor_frames must be 0 to 5, not {self.held_anchor_frames}")
        if self.refine_intrinsics not in ("auto", "none", "radial", "focal+radial"):
            raise ValueError("refine_intrinsics must be auto, none, radial or focal+radial")
        bad = [n for n in self.final_intrinsics.replace(" ", "").split(",")
               if n and n not in INTRINSIC_NAMES]
        if bad:
            raise ValueError(f"final_intrinsics: unknown intrinsics {bad}; choose from k1, k2, k3, cx, cy, p1, p2")
        if self.final_max_frames < 3:
            raise ValueError(f"final_max_frames must be at least 3, not {self.final_max_frames}")
        if self.member_width < 0:
            raise ValueError(f"member_width must be 0 or positive pixels, not {self.member_width}")
        if min(self.huber_px, self.gnss_sigma_xy, self.gnss_sigma_z, self.gimbal_sigma_deg,
               self.nadir_sigma_deg, self.max_reprojection_px) <= 0:
            raise ValueError("huber_px, GNSS/attitude sigmas and max_reprojection_px must be positive")


DEPTH_FRAMES = ("middle", "window", "all")


@dataclass
class DepthParams:
    """Dense depth. ``width`` the processing width (pixels); ``device`` one of
    ``"auto"``, ``"cpu"``, ``"cuda"``; ``seed`` for stochastic backends.

    ``frames``: which frames of a cluster get a depth map (each fused on its
    own): ``"middle"`` (the paper's: the middle frame only), ``"window"``
    (the middle and its two bundle-adjusted neighbours) or ``"all"`` (also
    the cluster's other members, posed by PnP on the window's tie-points).
    More views fill the ground that buildings and trees hide from the middle
    frame, at one depth map (and fusion) per extra frame.

    ``partners``: how many posed frames the middle frame's depth is made
    against (its stereo neighbours): its two bundle-adjusted neighbours, then
    the cluster's other members nearest in the stream (posed by PnP on the
    window's tie-points), then the pose anchors. More partners give each
    pixel more opinions, at one more stereo pair each.

    ``max_waiting``: load shedding for streams (0 = off, the default; ``zedmap
    watch --live`` sets 1). When a new depth map is handed to the executor and
    more than this many earlier ones still wait for it (not started), the
    oldest waiting ones are skipped (logged ``depth_skipped``, counted in the
    run summary): the map stays current with the drone on a machine that is
    too slow for every frame. Only maps of frames that arrived before the new
    frame are skipped (the run is behind a live stream): a batch run, or a
    watch of a folder that was full before it began, maps every frame. Meant
    for live windows, where consecutive depth maps overlap by most of a frame
    and the newer map covers the skipped one's ground; with the paper's
    clusters a skipped map leaves a gap.
    """

    width: int = 1024
    device: str = "auto"
    seed: int = 0
    frames: str = "middle"
    partners: int = 2
    max_waiting: int = 0

    def __post_init__(self) -> None:
        if self.frames not in DEPTH_FRAMES:
            raise ValueError(f"frames must be one of {', '.join(DEPTH_FRAMES)}, not {self.frames!r}")
        if self.partners < 1:
            raise ValueError(f"partners must be at least 1, not {self.partners}")
        if self.max_waiting < 0:
            raise ValueError(f"max_waiting must be 0 (off) or more, not {self.max_waiting}")


@dataclass
class FuserParams:
    """Fusion. ``voxel_size`` in metres (0 = derived from the ground sampling
    distance); ``dsm_cell`` the DSM cell size in metres (0 = about twice the
    working GSD)."""

    voxel_size: float = 0.0
    dsm_cell: float = 0.0


@dataclass
class WriterParams:
    """Product writer parameters."""


@dataclass
class ExecutorParams:
    """Executor of per-cluster depth and fusion tasks. ``workers`` threads or
    processes (0 = number of CPU cores)."""

    workers: int = 1


BASE_PARAMS: dict[str, type] = {
    "frame_source": FrameSourceParams,
    "matcher": MatcherParams,
    "bundle_adjuster": BundleParams,
    "depth_model": DepthParams,
    "fuser": FuserParams,
    "writer": WriterParams,
    "executor": ExecutorParams,
}


# --------------------------------------------------------------------------
# What a registered implementation is
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class Implementation:
    """A named implementation of one stage.

    ``factory`` is a callable ``factory(params, context) -> object`` or a
    ``"module:attribute"`` string imported only when the implementation is
    used (so that listing plugins never imports heavy optional packages).
    ``params`` is the dataclass of its parameters (deriving from the stage's
    base parameters; ``None`` means the base parameters themselves). ``requires`` names the importable modules it needs;
    ``extra`` the pip extra that installs them. ``devices`` the compute devices
    it can run on (a depth model with ``"cuda"`` here gets the GPU when
    ``device = "auto"`` finds one; a CPU-only one is never asked, and the
    runner does not import torch to find out).
    """

    name: str
    stage: str
    factory: Callable[..., Any] | str
    params: type | None = None
    summary: str = ""
    requires: tuple[str, ...] = ()
    extra: str | None = None
    devices: tuple[str, ...] = ("cpu",)

    def missing_requirements(self) -> list[str]:
        """Modules among ``requires`` that cannot be imported (not imported here)."""
        missing = []
        for mod in self.requires:
            try:
                if importlib.util.find_spec(mod) is None:
                    missing.append(mod)
            except (ImportError, ValueError):
                missing.append(mod)
        return missing

    def available(self) -> bool:
        return not self.missing_requirements()

    def resolve_factory(self) -> Callable[..., Any]:
        if callable(self.factory):
            return self.factory
        module, _, attr = str(self.factory).partition(":")
        return getattr(importlib.import_module(module), attr)

    @property
    def params_type(self) -> type:
        """The parameters dataclass (the stage's base parameters by default)."""
        return self.params if self.params is not None else BASE_PARAMS[self.stage]

    def param_fields(self) -> list[dataclasses.Field[Any]]:
        return list(dataclasses.fields(self.params_type))


@dataclass
class StageContext:
    """What the runner hands an implementation when it creates it.

    ``frame`` the project's local frame (CRS and origin), ``out_dir`` the run's
    output folder (implementations may write inspection files under
    ``out_dir / "work"``), ``log`` a callable ``log(event: str, **fields)``
    writing to the run log, ``config`` the whole resolved config (read only).
    """

    out_dir: Path
    frame: LocalFrame | None = None
    log: Callable[..., None] = lambda event, **fields: None
    config: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------
# Stage protocols
# --------------------------------------------------------------------------
class StreamPause:
    """The marker a live frame source yields when its stream pauses: no new frame has come
    (and none is being written) for a while. The runner then maps the frames so far
    (:meth:`zedmap_gis.runner.Runner.pause`) instead of waiting for frames that may never
    come. Use the one instance :data:`PAUSE`."""

    def __repr__(self) -> str:
        return "PAUSE"


#: The one :class:`StreamPause` marker.
PAUSE = StreamPause()


@runtime_checkable
class FrameSource(Protocol):
    """Yields image paths in processing order, as they become available.

    A live source may also yield :data:`PAUSE` between paths when its stream
    pauses (once per pause); a source that reads a finished folder never does.
    """

    def paths(self, root: Path) -> Iterator[Path | StreamPause]: ...


@runtime_checkable
class Matcher(Protocol):
    """Local features and putative matches.

    ``extract`` receives the grey image already resized to
    ``params.downsample`` of the full frame, and the scale used; it returns
    keypoints in *full-resolution* pixels. ``match`` returns (K, 2) index pairs
    into ``a`` and ``b`` after the ratio test and mutual check; geometric
    verification is done by the core.
    """

    def extract(self, frame: int, gray: np.ndarray, scale: float) -> Features: ...

    def match(self, a: Features, b: Features) -> np.ndarray: ...


@dataclass
class BAProblem:
    """A bundle-adjustment problem over one window.

    Cameras: ``poses`` (initial, world frame), ``fixed`` (frame indices held
    constant), ``priors`` camera-centre priors (frame -> (C, sigma_xyz) in
    metres). Points: ``points`` (N, 3) initial world points. Observations:
    ``obs_frame`` (M,) frame index, ``obs_point`` (M,) point index, ``obs_uv``
    (M, 2) observed pixels at the matching resolution, with ``camera`` the
    intrinsics at that resolution (distortion applied by the solver).
    ``refine_intrinsics`` lists camera parameters to estimate
    (a subset of :data:`INTRINSIC_NAMES`) shared by all frames.
    ``fixed_points`` (N,) bool marks points held constant (structure anchors
    carried over from the previous window). ``axis_priors`` maps a frame to
    (expected optical axis in the world frame (3,), sigma in radians): a
    gravity/gimbal prior on the camera's tilt.
    """

    camera: CameraModel
    poses: dict[int, Pose]
    fixed: set[int]
    priors: dict[int, tuple[np.ndarray, np.ndarray]]
    points: np.ndarray
    obs_frame: np.ndarray
    obs_point: np.ndarray
    obs_uv: np.ndarray
    huber_px: float = 1.5
    max_iterations: int = 100
    refine_intrinsics: tuple[str, ...] = ()
    fixed_points: np.ndarray | None = None
    axis_priors: dict[int, tuple[np.ndarray, float]] = field(default_factory=dict)


@dataclass
class BASolution:
    """Result of :meth:`BundleAdjuster.solve` (same frames as the problem)."""

    poses: dict[int, Pose]
    points: np.ndarray
    camera: CameraModel
    residuals: np.ndarray  # (M, 2) final reprojection residuals, pixels
    iterations: int
    rmse_initial: float
    rmse_final: float
    converged: bool
    seconds: float
    message: str = ""


@runtime_checkable
class BundleAdjuster(Protocol):
    """Minimises Huber-robust reprojection error plus camera-centre priors."""

    def solve(self, problem: BAProblem) -> BASolution: ...


@runtime_checkable
class DepthModel(Protocol):
    """Image + sparse metric anchors (+ neighbours) to a dense metric depth map."""

    def predict(self, request: DepthRequest) -> DepthMap: ...


@runtime_checkable
class Fuser(Protocol):
    """Incremental fusion of depth maps into one reconstruction.

    ``integrate`` is called once per depth map, in cluster order, from one
    thread at a time. ``snapshot`` returns the current cloud (for live
    previews) and ``finalize`` the final one, model frame: a
    :class:`~zedmap_gis.model.PointCloud`, or for clouds too large for
    memory a :class:`~zedmap_gis.model.CloudChunks` (the products stage reads
    it one chunk at a time).
    """

    def integrate(self, depth: DepthMap) -> None: ...

    def snapshot(self) -> PointCloud | CloudChunks: ...

    def finalize(self) -> PointCloud | CloudChunks: ...


@runtime_checkable
class Writer(Protocol):
    """Turns :class:`Products` into files under ``out_dir``; returns the paths written."""

    def write(self, products: Products, out_dir: Path) -> list[Path]: ...


@runtime_checkable
class Executor(Protocol):
    """Runs per-cluster tasks; ``submit`` returns a future-like object with ``result()``."""

    def submit(self, fn: Callable[..., Any], *args: Any) -> Any: ...

    def shutdown(self) -> None: ...


def anchors_in(anchors: Anchors, camera: CameraModel, full_width: int) -> Anchors:
    """Anchors of a full-resolution frame expressed at ``camera``'s resolution."""
    return anchors.scaled(camera.width / full_width)


__all__ = [
    "BASE_PARAMS",
    "PAUSE",
    "STAGES",
    "BAProblem",
    "BASolution",
    "BundleAdjuster",
    "BundleParams",
    "DepthModel",
    "DepthParams",
    "Executor",
    "ExecutorParams",
    "FrameSource",
    "FrameSourceParams",
    "Fuser",
    "FuserParams",
    "Implementation",
    "Matcher",
    "MatcherParams",
    "StageContext",
    "StreamPause",
    "Writer",
    "WriterParams",
]
