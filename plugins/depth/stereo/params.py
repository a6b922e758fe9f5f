"""Parameters of the ``stereo`` depth backend (a plain dataclass, validated by the config).

Units: pixels are pixels of the reference image at the processing ``width``
(or of the rectified grid for disparities, which has the same focal length),
except the radii ``edge_guard``, ``check_radius``, ``confirm_radius``, ``fill_radius`` and ``fill_sigma_s``,
which are pixels *at a 1024-pixel processing width* and scale with the width
(the same ground distance at every width); depths are z-depths in metres;
fractions are plain ratios (0.01 = 1 %).
"""

from __future__ import annotations

from dataclasses import dataclass

from zedmap_gis.stages import DepthParams


@dataclass
class StereoParams(DepthParams):
    """Rectified semi-global matching against the BA neighbours, guided by the anchors.

    Why the defaults: ``docs/tuning.md#depth_model-stereo``.

    The processing width, device and seed are the core's ``[depth]`` section:
    the request's frames come at that width; OpenCV runs on the CPU and the
    backend is deterministic.

    Matching (OpenCV ``StereoSGBM``): ``block_size`` odd
    window (pixels); ``p1`` / ``p2`` smoothness penalties per window pixel
    (OpenCV's ``P1 = p1 * block_size**2``); ``uniqueness`` percent margin of
    the best cost; ``speckle_window`` (pixels, 0 = off) and
    ``speckle_range`` (disparity pixels) remove small islands;
    ``lr_max_diff`` the left-right check tolerance (pixels, negative = off);
    ``sgm_mode`` ``"sgbm"`` (5 paths), ``"3way"`` (faster), ``"hh"`` (8 paths,
    slower) or ``"hh4"``; ``border_margin`` (pixels) drops matches whose partner
    lies that close to the neighbour's image border; ``threads`` OpenCV
    threads (0 = all cores); ``parallel_pairs`` matches the pairs in parallel
    threads (OpenCV's 5- and 8-path SGBM use one core each);
    ``subpixel_window`` (pixels, 0 = off) refines SGM's sub-pixel disparity by
    Gauss-Newton steps over that window (see :func:`.sgm.refine_subpixel`).

    Search range from the anchors: every anchor's disparity within
    ``range_sigma`` sigmas, widened by ``range_margin_near`` (fraction, closer
    unanchored structure), ``range_margin_far`` (fraction) and
    ``range_margin_px`` (pixels). ``min_anchors``: with fewer screened anchors
    the range comes from a coarse full-range search at quarter resolution.
    ``min_base_ratio`` / ``max_base_ratio``: pairs whose baseline over the
    median anchor depth lies outside are skipped (too imprecise / too
    different views).

    Anchor screening: an anchor is kept when ``screen_agree`` of its
    ``screen_k`` nearest anchors agree within ``screen_tol`` (fraction).

    Merging: ``sigma_disp`` the expected disparity error (pixels) that sets
    each pair's depth precision; two pairs agree within ``merge_tol``
    (fraction) or three sigmas. ``pair_rescale``: apply a pair's robust
    anchor scale when it is significant (see :func:`.merge.pair_scale`).
    ``edge_guard`` (pixels at 1024 px width, 0 = off): depths seen by one
    pair only are dropped within that distance of a depth edge (a step of
    more than ``edge_step``, fraction, between neighbouring pixels), where
    SGM's foreground fattening passes the left-right check.
    ``texture_min``: stereo depths where the reference image's grey-level
    standard deviation over ``texture_window`` x ``texture_window`` pixels is
    below this (8-bit levels; 0 = off) are dropped (with
    ``texture_single_only`` only those seen by one pair: two agreeing pairs
    are kept): SGM invents smooth disparities on uniform surfaces (water,
    flat roofs); they are filled from their surroundings where anchors
    support it.

    Anchor check: an anchor disagrees with the stereo depth beyond
    ``check_tol`` (fraction) or ``check_sigma`` anchor sigmas; where at least
    two anchors within ``check_radius`` pixels disagree and they outnumber
    those that agree, stereo pixels that agree with none of the nearby
    anchors are rejected (then filled if supported).

    Confirmation (requests with ``min_views`` 2, the core's live windows,
    whose neighbours all lie behind the frame): a depth seen by one pair only
    is kept when one of the 8 anchors nearest to it within ``confirm_radius``
    pixels agrees with it (``check_tol`` / ``check_sigma``), else dropped and
    not filled (later frames see it again): one-sided stereo's gross errors
    go, most of its coverage stays.

    Filling: a hole pixel is filled only when ``fill_min_anchors`` anchors
    lie within ``fill_radius`` pixels; the edge-aware interpolation is a
    domain transform with ``fill_sigma_s`` (pixels) and ``fill_sigma_r``
    (colour, 0..1), computed at ``fill_scale`` of the resolution (1 = full);
    filled pixels get at most ``fill_confidence``. Holes next to depth edges
    stay open: where the depths the interpolation draws on spread by more
    than ``fill_max_std`` (relative standard deviation of the inverse depth;
    0 = off) it would mix a tree or roof with the ground.
    ``single_pair_confidence``: confidence of a depth seen by one pair only
    (two agreeing pairs get up to 1).
    """

    block_size: int = 5
    p1: float = 8.0
    p2: float = 64.0
    uniqueness: int = 10
    speckle_window: int = 100
    speckle_range: int = 2
    lr_max_diff: int = 1
    sgm_mode: str = "sgbm"
    border_margin: int = 8
    threads: int = 0
    parallel_pairs: bool = True
    subpixel_window: int = 0
    range_sigma: float = 3.0
    range_margin_near: float = 0.06
    range_margin_far: float = 0.03
    range_margin_px: float = 3.0
    min_anchors: int = 8
    min_base_ratio: float = 0.01
    max_base_ratio: float = 1.0
    screen_k: int = 8
    screen_agree: int = 2
    screen_tol: float = 0.03
    sigma_disp: float = 0.3
    merge_tol: float = 0.01
    pair_rescale: bool = True
    edge_guard: float = 2.0
    edge_step: float = 0.03
    texture_min: float = 1.0
    texture_window: int = 5
    texture_single_only: bool = True
    check_tol: float = 0.02
    check_sigma: float = 3.0
    check_radius: float = 24.0
    confirm_radius: float = 48.0
    fill_radius: float = 80.0
    fill_min_anchors: int = 3
    fill_sigma_s: float = 24.0
    fill_sigma_r: float = 0.08
    fill_scale: float = 0.5
    fill_max_std: float = 0.015
    fill_confidence: float = 0.35
    single_pair_confidence: float = 0.7
