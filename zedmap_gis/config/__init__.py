"""One validated run configuration: file (TOML, YAML or JSON) + CLI overrides.

Layout (every key optional). Core sections hold what the pipeline itself
reads; stage tables take ``name`` plus that implementation's own parameters::

    [input]                      # images, gnss, camera, markers, crs, flight_height, use_gnss
    images = "flight/images"
    crs = "auto"                 # or "EPSG:32633"

    [control]                    # ground control: gcp, check_points, sigma_xy, sigma_z, reject_k
    [clustering]                 # min_overlap, mode, max_frames, hold_for_tail, live
    [matching]                   # downsample, max_width, min_width (the image features come from)
    [bundle]                     # the window solver: anchor_frames, gnss_sigma_xy, huber_px, ...
    [depth]                      # width, device, seed, frames, partners, max_waiting
    [products]                   # writers, dsm_cell, preview_every

    [matcher]                    # name = "sift" | "orb", max_features, ratio, grid, ...
    [bundle_adjuster]            # name = "scipy" | "gtsam" | "colmap", backend options
    [depth_model]                # name = "stereo" | "marigold-dc" | ..., backend options
    [fuser]                      # name = "tsdf", voxel_size, ...
    [executor]                   # name = "thread" | "serial" | "dask", workers, ...
    [frame_source]               # name = "folder" | "watch", ...

Unknown keys and wrong types are errors naming the key and the choices; keys
that moved to a core section are still accepted with a warning
(:mod:`.deprecated`). The fully resolved config is what each run saves to
``OUT/used_config.json``.
"""

from .files import merge, parse_overrides, read_config_file
from .run import (
    DEFAULT_IMPLEMENTATIONS,
    SECTIONS,
    STAGES_BY_STOP,
    RunConfig,
    StageConfig,
    load_config,
    resolve_config,
)
from .schema import build_dataclass
from .sections import (
    CORE_SECTIONS,
    DEPTH_FRAMES,
    INTRINSIC_NAMES,
    BundleConfig,
    ClusteringConfig,
    ControlConfig,
    DepthConfig,
    InputConfig,
    MatchingConfig,
    ProductsConfig,
)

__all__ = [
    "CORE_SECTIONS",
    "DEFAULT_IMPLEMENTATIONS",
    "DEPTH_FRAMES",
    "INTRINSIC_NAMES",
    "SECTIONS",
    "STAGES_BY_STOP",
    "BundleConfig",
    "ClusteringConfig",
    "ControlConfig",
    "DepthConfig",
    "InputConfig",
    "MatchingConfig",
    "ProductsConfig",
    "RunConfig",
    "StageConfig",
    "build_dataclass",
    "load_config",
    "merge",
    "parse_overrides",
    "read_config_file",
    "resolve_config",
]
