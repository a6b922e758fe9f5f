"""Feature matching for the bundle-adjustment windows (backend-independent core).

Matcher plugins (``orb``, ``sift``, ...) extract features and propose putative
matches; this package caches features per frame (:class:`FeatureStore`),
verifies pairs with essential-matrix RANSAC (:func:`verify_pair`), links the
verified matches into multi-view tracks (:func:`build_tracks`) and does all
of it for one window (:func:`match_window`).

Pixel frames: keypoints are distorted pixels of the *full-resolution* frame;
RANSAC thresholds are pixels at the *matching resolution* (the full frame
scaled by ``matching.downsample``, :class:`~zedmap_gis.config.MatchingConfig`).
"""

from .cache import FeatureStore, decode_scales, sample_colors
from .tracks import Tracks, build_tracks
from .verify import (
    PairMatches,
    choose_pose,
    sampson_distance,
    triangulation_depths,
    verify_pair,
)
from .window import match_window

__all__ = [
    "FeatureStore",
    "PairMatches",
    "Tracks",
    "build_tracks",
    "choose_pose",
    "decode_scales",
    "match_window",
    "sample_colors",
    "sampson_distance",
    "triangulation_depths",
    "verify_pair",
]
