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

from .config.sections import INTRINSIC_NAMES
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
    """Feature extraction and matching (the matcher's own settings; the image copy it
    works on is the core's ``[matching]`` section).

    ``max_features`` per frame; ``ratio`` Lowe's ratio-test threshold; ``grid``
    cells per image side for spreading features.
    """

    max_features: int = 4000
    ratio: float = 0.8
    grid: int = 8


@dataclass
class BundleParams:
    """Parameters of a bundle-adjustment backend (its own solver options). The window
    settings (Huber threshold, priors, anchors) are the core's ``[bundle]`` section and
    reach the backend through :class:`BAProblem`."""


@dataclass
class DepthParams:
    """Parameters of a depth model (its own options). The processing width, device,
    seed and the frames that get a depth map are the core's ``[depth]`` section and
    reach the model through :class:`~zedmap_gis.model.DepthRequest`."""


@dataclass
class FuserParams:
    """Fusion. ``voxel_size`` in metres (0 = derived from the ground sampling distance)."""

    voxel_size: float = 0.0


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
    (:meth:`zedmap_gis.pipeline.Runner.pause`) instead of waiting for frames that may never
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
    """Runs per-cluster tasks; ``submit`` returns a future-like object with ``result()``.

    ``in_process``: true when tasks run in this process (threads, inline) and may
    use the run's own objects, so a task makes its depth map and fuses it; false
    for workers in other processes or machines, which get a self-contained task
    (:func:`zedmap_gis.tasks.predict_depth`) and return the depth map, fused by
    the runner.
    """

    in_process: bool

    def submit(self, fn: Callable[..., Any], *args: Any) -> Any: ...

    def shutdown(self) -> None: ...


def anchors_in(anchors: Anchors, camera: CameraModel, full_width: int) -> Anchors:
    """Anchors of a full-resolution frame expressed at ``camera``'s resolution."""
    return anchors.scaled(camera.width / full_width)


__all__ = [
    "BASE_PARAMS",
    "INTRINSIC_NAMES",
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
