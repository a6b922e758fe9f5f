"""The provider's algorithms, one module each."""

from __future__ import annotations


def all_algorithms() -> list:
    from .calibrate import CalibrateAlgorithm
    from .dsm_quality import DsmQualityAlgorithm
    from .live import LiveMappingAlgorithm
    from .marker_errors import MarkerErrorsAlgorithm
    from .reconstruct import ReconstructAlgorithm
    from .simulate import SimulateAlgorithm

    return [ReconstructAlgorithm(), LiveMappingAlgorithm(), CalibrateAlgorithm(), DsmQualityAlgorithm(),
            MarkerErrorsAlgorithm(), SimulateAlgorithm()]
