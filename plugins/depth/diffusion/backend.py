"""What the three diffusion backends share: loading, devices, checks, timing, output.

A backend is created as ``Backend(params, context)`` by the runner. Weights
are loaded on the first :meth:`predict` (so that creating a backend is cheap
and a missing model is reported when it is needed), then kept on the
instance. Tests and benchmarks may hand in ready ``components`` instead.
``predict`` holds a lock: the components (and the scheduler's state) are
shared, so concurrent calls from an executor's threads run one at a time.
"""

from __future__ import annotations

import abc
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from zedmap_gis.errors import ConfigError, ZedmapError
from zedmap_gis.model import DepthMap, DepthRequest

from .anchors import AnchorSet, usable_anchors
from .components import DiffusionComponents
from .device import choose_device, resolve_dtype
from .latent import synchronize
from .output import make_depth_map
from .params import DiffusionDepthParams
from .weights import load_components


@dataclass
class RawPrediction:
    """A backend's result on the reference grid, before the DepthMap is assembled.

    ``depth`` (H, W) z-depth in metres (NaN allowed), ``spread`` (H, W)
    ensemble spread in metres or None, ``info`` backend-specific statistics.
    """

    depth: np.ndarray
    spread: np.ndarray | None
    info: dict[str, Any] = field(default_factory=dict)


class DiffusionDepthBackend(abc.ABC):
    """Base class: subclasses set ``name`` and ``flavour`` and implement :meth:`run`."""

    name = "diffusion"
    flavour = "marigold"
    #: seconds the last weights load took (0 for injected components)
    load_seconds: float = 0.0

    def __init__(
        self,
        params: DiffusionDepthParams,
        context: Any = None,
        components: DiffusionComponents | None = None,
    ) -> None:
        self.params = params
        self.context = context
        self._components = components
        self._placed: tuple[torch.device, torch.dtype] | None = None
        self._lock = threading.Lock()
        self._check_params()

    # ------------------------------------------------------------------
    def _check_params(self) -> None:
        p = self.params
        problems = []
        if p.steps < 1:
            problems.append(f"steps must be >= 1 (got {p.steps})")
        if p.ensemble < 1:
            problems.append(f"ensemble must be >= 1 (got {p.ensemble})")
        if p.processing_resolution < 0:
            problems.append(f"processing_resolution must be >= 0 (got {p.processing_resolution})")
        if p.cpu_threads < 0:
            problems.append(f"cpu_threads must be >= 0 (got {p.cpu_threads})")
        if p.batch_size < 1:
            problems.append(f"batch_size must be >= 1 (got {p.batch_size})")
        if p.min_anchors < 2:
            problems.append(f"min_anchors must be >= 2 (got {p.min_anchors})")
        if p.ransac_iterations < 1:
            problems.append(f"ransac_iterations must be >= 1 (got {p.ransac_iterations})")
        if not 0.0 <= p.min_confidence <= 1.0:
            problems.append(f"min_confidence must be in [0, 1] (got {p.min_confidence})")
        problems += self.extra_param_problems()
        if problems:
            raise ConfigError(f"depth_model ({self.name}): {problems[0]}")

    def extra_param_problems(self) -> list[str]:
        """Backend-specific parameter checks (messages without the key prefix)."""
        return []

    def log(self, event: str, **fields: Any) -> None:
        log = getattr(self.context, "log", None)
        if callable(log):
            log(event, **fields)

    # ------------------------------------------------------------------
    def load(self, dtype: torch.dtype = torch.float32) -> DiffusionComponents:
        """The components, loaded from ``depth_weights`` on first use (on the CPU, in ``dtype``)."""
        if self._components is None:
            p = self.params
            t0 = time.perf_counter()
            comps = load_components(
                p.depth_weights,
                backend=self.name,
                flavour=self.flavour,
                allow_download=p.allow_download,
                hf_cache=p.hf_cache,
                variant=p.variant,
                torch_dtype=dtype,
            )
            self._components = comps
            self.load_seconds = time.perf_counter() - t0
            self.log(
                "depth_weights_loaded", backend=self.name, source=comps.source, seconds=round(self.load_seconds, 3)
            )
        comps = self._components
        if comps.flavour != self.flavour:
            raise ZedmapError(f"{self.name} needs {self.flavour} components, got {comps.flavour}")
        return comps

    def place(self, device: torch.device) -> DiffusionComponents:
        """The components on ``device`` in the configured dtype (moved only when needed)."""
        dtype = resolve_dtype(self.params.dtype, device)
        threads = self.params.cpu_threads
        if device.type == "cpu" and threads > 0 and torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
        comps = self.load(dtype)
        if self._placed != (device, dtype):
            comps.to(device, dtype)
            self._placed = (device, dtype)
        comps.with_timestep_spacing(self.params.timestep_spacing)
        return comps

    def seed_for(self, request: DepthRequest) -> int:
        """Generator seed of a request: ``request.seed`` (the core fills it from ``depth.seed``)."""
        return int(request.seed) % (2**63)

    # ------------------------------------------------------------------
    def predict(self, request: DepthRequest) -> DepthMap:
        """Metric z-depth (metres) and confidence of ``request.reference`` at its own resolution."""
        t0 = time.perf_counter()
        ref = request.reference
        image = np.asarray(ref.image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ZedmapError(
                f"{self.name}: the reference image must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}"
            )
        h, w = image.shape[:2]
        if (ref.camera.width, ref.camera.height) != (w, h):
            raise ZedmapError(
                f"{self.name}: reference camera is {ref.camera.width}x{ref.camera.height} but its image is {w}x{h}"
            )
        anchors = usable_anchors(request.anchors, w, h)
        if len(anchors) < self.params.min_anchors:
            return self.empty(request, anchors, time.perf_counter() - t0)
        device = choose_device(request.device)
        with self._lock:
            loaded_before = self._components is not None
            t_load = time.perf_counter()
            comps = self.place(device)
            load_s = time.perf_counter() - t_load
            seed = self.seed_for(request)
            t_run = time.perf_counter()
            raw = self.run(request, anchors, comps, device, seed)
            synchronize(device)
            run_s = time.perf_counter() - t_run
        info = {
            "backend": self.name,
            "weights": comps.source,
            "device": str(device),
            "dtype": str(comps.dtype).replace("torch.", ""),
            "steps": self.params.steps,
            "ensemble": self.params.ensemble,
            "seed": seed,
            "anchors_used": len(anchors),
            "anchors_dropped": anchors.dropped,
            "seconds_load": load_s if not loaded_before else 0.0,
            "seconds_diffusion": run_s,
            **raw.info,
        }
        dm = make_depth_map(
            request,
            raw.depth,
            raw.spread,
            anchors,
            backend=self.name,
            fit_threshold=self.params.fit_threshold,
            min_confidence=self.params.min_confidence,
            info=info,
        )
        dm.info["seconds"] = time.perf_counter() - t0
        self.log(
            "depth_predicted",
            backend=self.name,
            cluster=request.cluster,
            frame=ref.frame,
            seconds=round(dm.info["seconds"], 3),
            residual_m=dm.info["anchor_residual_after_m"],
        )
        return dm

    def empty(self, request: DepthRequest, anchors: AnchorSet, seconds: float) -> DepthMap:
        """An all-NaN map (confidence 0) for a request without enough anchors for metric depth.

        Not an exception: in a stream one cluster without anchors (a failed
        bundle adjustment) must not stop the run; ``info["status"]`` says why.
        """
        ref = request.reference
        h, w = ref.image.shape[:2]
        message = (
            f"cluster {request.cluster}, frame {ref.frame}: {len(anchors)} usable anchors "
            f"({anchors.dropped} dropped), {self.name} needs at least {self.params.min_anchors}"
        )
        self.log("depth_skipped", level="warning", backend=self.name, message=message)
        return DepthMap(
            frame=ref.frame,
            depth=np.full((h, w), np.nan, dtype=np.float32),
            confidence=np.zeros((h, w), dtype=np.float32),
            camera=ref.camera,
            pose=ref.pose,
            image=ref.image,
            cluster=request.cluster,
            backend=self.name,
            info={
                "backend": self.name,
                "status": "too_few_anchors",
                "message": message,
                "anchors_used": len(anchors),
                "anchors_dropped": anchors.dropped,
                "seconds": seconds,
            },
        )

    @abc.abstractmethod
    def run(
        self,
        request: DepthRequest,
        anchors: AnchorSet,
        comps: DiffusionComponents,
        device: torch.device,
        seed: int,
    ) -> RawPrediction:
        """The backend's own work; returns depth in metres on the reference grid."""
