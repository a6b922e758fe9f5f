"""DSM gap filling (``products.dsm_fill_m``, :func:`zedmap_gis.products.dsm.fill_gaps`)."""

from __future__ import annotations

import numpy as np
import pytest

from zedmap_gis.config import ProductsConfig
from zedmap_gis.errors import ConfigError
from zedmap_gis.products.dsm import fill_gaps


def _sloped(rows: int = 80, cols: int = 100, cell: float = 0.5) -> np.ndarray:
    """A plane rising 0.2 m per metre east and 0.1 m per metre north (metres)."""
    y, x = np.mgrid[0:rows, 0:cols] * cell
    return 100.0 + 0.2 * x + 0.1 * y


def test_an_enclosed_hole_is_interpolated_close_to_the_surface() -> None:
    truth = _sloped()
    H = truth.copy()
    H[30:40, 40:52] = np.nan  # a 5 m x 6 m hole (a low-texture roof)
    filled = fill_gaps(H, 0.5, 5.0)
    assert filled.sum() == 120 and filled[30:40, 40:52].all()
    assert np.isfinite(H).all()
    assert np.abs(H[30:40, 40:52] - truth[30:40, 40:52]).max() < 0.3


def test_the_mapped_area_does_not_grow_and_wide_gaps_stay_empty() -> None:
    H = _sloped()
    H[:, 70:] = np.nan  # unmapped east of x = 35 m: the border, not a gap
    H[10:70, 20:45] = np.nan  # a 12.5 m wide hole: wider than twice 5 m
    before = np.isfinite(H)
    filled = fill_gaps(H, 0.5, 5.0)
    assert not filled[:, 70:].any()
    assert np.isnan(H[40, 32])  # the middle of the wide hole stays nodata
    assert filled.sum() > 0 and (before | filled).sum() == np.isfinite(H).sum()


def test_no_fill_when_off_and_the_option_is_checked() -> None:
    H = _sloped()
    H[5:8, 5:8] = np.nan
    assert not fill_gaps(H, 0.5, 0.0).any() and np.isnan(H[6, 6])
    with pytest.raises(ConfigError, match="dsm_fill_m"):
        ProductsConfig(dsm_fill_m=-1.0).check()
