"""The core's configuration sections: what the pipeline itself reads (not a plugin).

Each section is a dataclass; :func:`~zedmap_gis.config.schema.build_dataclass`
fills it from a config table, and :meth:`check` raises :class:`ConfigError`
naming the key. The reasons behind the defaults: ``docs/tuning.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ..errors import ConfigError

#: Camera parameters a bundle adjustment may estimate (``BAProblem.refine_intrinsics``): the focal
#: length (one scale for fx and fy), the principal point and the Brown distortion coefficients.
INTRINSIC_NAMES = ("f", "k1", "k2", "cx", "cy", "p1", "p2", "k3")

DEPTH_FRAMES = ("cover", "middle", "window", "all")


@dataclass
class InputConfig:
    """Where the frames and their side files are. Paths are relative to the
    current directory (CLI) or to the config file (paths inside a file).

    ``crs`` the project CRS (``"auto"``: the UTM zone of the first GNSS fix);
    ``flight_height`` metres above ground when neither XMP nor BA knows it yet;
    ``use_gnss`` false ignores GNSS (fixed triples, local frame).
    """

    images: str = ""
    gnss: str | None = None
    camera: str | None = None
    markers: str | None = None
    crs: str = "auto"
    flight_height: float | None = None
    use_gnss: bool = True

    def check(self) -> None:
        pass


@dataclass
class ClusteringConfig:
    """Overlap-aware clustering (paper 3.2).

    ``min_overlap`` the footprint overlap with the cluster's first frame below
    which a cluster closes; ``mode`` ``"auto"`` (overlap with GNSS, fixed
    triples without), ``"overlap"`` or ``"triples"``; ``max_frames`` a cap on
    a cluster's length. ``live``: live windows (``--live``): after a first pair,
    every frame is a cluster of its own, bundle-adjusted against the frames
    before it (its pose anchors, also its stereo partners) and mapped at once.
    ``hold_for_tail``: a cluster closed on overlap waits until the next one has
    three frames, so that a strip's short tail joins it (never with live
    windows or ``max_frames`` below 3). See ``docs/tuning.md#clustering``.
    """

    min_overlap: float = 0.10
    mode: str = "auto"
    max_frames: int = 15
    hold_for_tail: bool = True
    live: bool = False

    def check(self) -> None:
        if self.mode not in ("auto", "overlap", "triples"):
            raise ConfigError(f"clustering.mode must be auto, overlap or triples, not {self.mode!r}")
        if not 0.0 < self.min_overlap < 1.0:
            raise ConfigError("clustering.min_overlap must be between 0 and 1")
        if self.max_frames < 1:
            raise ConfigError(f"clustering.max_frames must be at least 1, not {self.max_frames}")


@dataclass
class MatchingConfig:
    """The image copy features are extracted on (the core makes it; any matcher uses it).

    ``downsample`` its scale (0.5 = half size, the paper's); ``max_width`` a cap
    on its width in pixels (0 = none); ``min_width`` a floor (never more than the
    frame's own width; 0 = none). See ``docs/tuning.md#matching``.
    """

    downsample: float = 0.5
    max_width: int = 1024
    min_width: int = 0

    def check(self) -> None:
        if not 0.0 < self.downsample <= 1.0:
            raise ConfigError(f"matching.downsample must be in (0, 1], not {self.downsample}")
        if self.max_width < 0 or self.min_width < 0:
            raise ConfigError("matching.max_width and matching.min_width must be 0 or positive pixels")


@dataclass
class BundleConfig:
    """Window bundle adjustment with pose anchors (the core's solver; the backend is a plugin).

    ``huber_px`` the Huber threshold (pixels at the matching resolution);
    ``gnss_sigma_xy`` / ``gnss_sigma_z`` camera-centre prior sigmas (metres);
    ``anchor_frames`` adjusted frames of earlier windows held fixed (the newest,
    then the nearest); ``held_anchor_frames`` their cap while an EXIF-guessed
    focal length is refined; ``max_iterations`` the solver's limit;
    ``refine_intrinsics`` ``auto`` (focal and radial distortion for intrinsics
    guessed from EXIF), ``none``, ``radial`` or ``focal+radial``;
    ``max_reprojection_px`` the outlier limit (pixels at the matching
    resolution); ``min_triangulation_deg`` the smallest ray angle of a reliable
    tie-point; ``min_inliers`` the fewest tracks and points of a window;
    ``anchored_prior_factor`` multiplies the GNSS sigmas in anchored windows (0
    drops those priors); ``localize_members`` poses the cluster's other frames by
    PnP, matched at most ``member_width`` pixels wide (0 = the window's width);
    ``gimbal_sigma_deg`` the trust in the gimbal attitude and ``nadir_sigma_deg``
    the spread around straight down without one; ``final_adjustment`` adjusts
    every window together at the end (up to ``final_max_frames`` frames),
    refining ``final_intrinsics`` (comma-separated subset of k1, k2, k3, cx, cy,
    p1, p2) when the windows refine intrinsics. Geometry gates of a solved
    window (0 = off): ``gnss_gate_k`` the GNSS sigmas by which its baselines may
    contradict GNSS (its centres: twice that); ``max_gimbal_error_deg`` how far a frame may
    look from its gimbal's axis; ``max_tilt_deg`` how far from straight down a
    frame without a gimbal may look. A window failing one is solved again from
    two views, else its frames fall back to GNSS poses and get no depth map.
    See ``docs/tuning.md#bundle``.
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
    gnss_gate_k: float = 5.0
    max_gimbal_error_deg: float = 15.0
    max_tilt_deg: float = 60.0

    def check(self) -> None:
        if min(self.gnss_gate_k, self.max_gimbal_error_deg, self.max_tilt_deg) < 0:
            raise ConfigError("bundle: gnss_gate_k, max_gimbal_error_deg and max_tilt_deg must be 0 (off) or more")
        if not 0 <= self.anchor_frames <= 5:
            raise ConfigError(f"bundle.anchor_frames must be 0 to 5, not {self.anchor_frames}")
        if not 0 <= self.held_anchor_frames <= 5:
            raise ConfigError(f"bundle.held_anchor_frames must be 0 to 5, not {self.held_anchor_frames}")
        if self.refine_intrinsics not in ("auto", "none", "radial", "focal+radial"):
            raise ConfigError("bundle.refine_intrinsics must be auto, none, radial or focal+radial, "
                              f"not {self.refine_intrinsics!r}")
        bad = [n for n in self.final_intrinsics_names() if n not in INTRINSIC_NAMES]
        if bad:
            raise ConfigError(f"bundle.final_intrinsics: unknown intrinsics {bad}; "
                              "choose from k1, k2, k3, cx, cy, p1, p2")
        if self.final_max_frames < 3:
            raise ConfigError(f"bundle.final_max_frames must be at least 3, not {self.final_max_frames}")
        if self.member_width < 0:
            raise ConfigError(f"bundle.member_width must be 0 or positive pixels, not {self.member_width}")
        if min(self.huber_px, self.gnss_sigma_xy, self.gnss_sigma_z, self.gimbal_sigma_deg,
               self.nadir_sigma_deg, self.max_reprojection_px) <= 0:
            raise ConfigError("bundle: huber_px, GNSS/attitude sigmas and max_reprojection_px must be positive")

    def final_intrinsics_names(self) -> tuple[str, ...]:
        """``final_intrinsics`` as a tuple of names."""
        return tuple(n for n in self.final_intrinsics.replace(" ", "").split(",") if n)


@dataclass
class DepthConfig:
    """Which frames get a depth map, at what size, against which partners.

    ``width`` the processing width (pixels); ``device`` ``auto``, ``cpu`` or
    ``cuda`` (``auto`` asks torch only for a model that can use a GPU);
    ``seed`` for stochastic models; ``frames`` ``cover`` (the middle frame plus
    the cluster's posed frames that each add at least ``cover_gain`` of their
    footprint of ground two or more frames see and no map covers yet,
    :class:`zedmap_gis.depth.DepthCover`), ``middle`` (the paper's: one map per
    cluster), ``window`` (also its two bundle-adjusted neighbours) or ``all``
    (also the cluster's PnP-posed members); ``partners`` the middle frame's stereo
    partners (its window neighbours, then members, then pose anchors);
    ``max_waiting`` load shedding behind a live stream (0 = off; ``zedmap
    watch --live`` sets 1): when more maps than this wait for the depth
    worker, the oldest waiting ones are skipped, but only maps of frames that
    arrived before the newest frame. Checks (0 = off): a frame tilted more
    than ``max_tilt_deg`` from straight down gets no map (an oblique frame in a
    turn); a map is not fused when it lies more than ``max_map_offset_m``
    metres above or below the maps fused so far, or disagrees with its anchors
    by more than ``max_anchor_error`` of their depth (median). See
    ``docs/tuning.md#depth``.
    """

    width: int = 1024
    device: str = "auto"
    seed: int = 0
    frames: str = "cover"
    partners: int = 2
    max_waiting: int = 0
    cover_gain: float = 0.10
    max_tilt_deg: float = 30.0
    max_map_offset_m: float = 5.0
    max_anchor_error: float = 0.10

    def check(self) -> None:
        if min(self.max_tilt_deg, self.max_map_offset_m, self.max_anchor_error) < 0:
            raise ConfigError("depth: max_tilt_deg, max_map_offset_m and max_anchor_error must be 0 (off) or more")
        if self.frames not in DEPTH_FRAMES:
            raise ConfigError(f"depth.frames must be one of {', '.join(DEPTH_FRAMES)}, not {self.frames!r}")
        if self.partners < 1:
            raise ConfigError(f"depth.partners must be at least 1, not {self.partners}")
        if self.max_waiting < 0:
            raise ConfigError(f"depth.max_waiting must be 0 (off) or more, not {self.max_waiting}")
        if self.device not in ("auto", "cpu", "cuda") and not self.device.startswith("cuda:"):
            raise ConfigError(f"depth.device must be auto, cpu or cuda, not {self.device!r}")
        if not 0.0 < self.cover_gain < 1.0:
            raise ConfigError(f"depth.cover_gain must be a fraction of a footprint between 0 and 1, "
                              f"not {self.cover_gain}")


@dataclass
class ControlConfig:
    """Ground control points: surveyed markers that fix the final georeference.

    ``gcp`` a GCP list (OpenDroneMap's ``gcp_list.txt``) whose markers are
    triangulated with the adjusted poses and join the final similarity;
    ``check_points`` markers of that list kept out of the fit (checked
    instead); ``sigma_xy`` / ``sigma_z`` one-sigma trust in a control point
    (metres); a point more than ``reject_k`` sigmas off the others' fit is
    rejected while three remain. A flight without GNSS is georeferenced by
    three or more control points alone. See ``docs/tuning.md#control``.
    """

    gcp: str | None = None
    check_points: list[str] = field(default_factory=list)
    sigma_xy: float = 0.03
    sigma_z: float = 0.05
    reject_k: float = 4.0

    def check(self) -> None:
        if min(self.sigma_xy, self.sigma_z) <= 0 or self.reject_k <= 0:
            raise ConfigError("control.sigma_xy, control.sigma_z and control.reject_k must be positive")


@dataclass
class ProductsConfig:
    """Which writers run, the DSM grid and live previews.

    ``dsm_cell`` metres (0 = about twice the working GSD); ``dsm_fill_m`` gaps
    in the DSM that a disc of this radius (metres) closes are interpolated
    (0 = none; ``dsm_count`` stays 0 there); ``preview_every``
    rewrite the live DSM/ortho previews of ``zedmap watch`` every N fused depth
    maps (0 = never).
    """

    writers: list[str] = field(default_factory=lambda: ["cog", "laz", "geojson", "poses", "report"])
    dsm_cell: float = 0.0
    dsm_fill_m: float = 0.0
    preview_every: int = 3

    def check(self) -> None:
        if self.dsm_cell < 0:
            raise ConfigError(f"products.dsm_cell must be 0 (auto) or positive metres, not {self.dsm_cell}")
        if self.dsm_fill_m < 0:
            raise ConfigError(f"products.dsm_fill_m must be 0 (no gap filling) or positive metres, "
                              f"not {self.dsm_fill_m}")


#: Core sections in file order, and their dataclasses.
CORE_SECTIONS: dict[str, type] = {
    "input": InputConfig,
    "control": ControlConfig,
    "clustering": ClusteringConfig,
    "matching": MatchingConfig,
    "bundle": BundleConfig,
    "depth": DepthConfig,
    "products": ProductsConfig,
}
