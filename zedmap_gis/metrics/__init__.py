"""Quality metrics of the products (paper Eq. 4 to 7 and comparisons with references).

* :mod:`.dsm` coverage, global std, NMAD, mean local std of one DSM; height
  differences against a reference DSM with vertical or 3D alignment.
* :mod:`.markers` GCP-list parsing, marker triangulation with the final
  poses, horizontal/vertical separation errors between marker pairs.
* :mod:`.cloud` cloud-to-cloud distances against a reference point cloud.

Every length is in metres, every relative error in percent, and every
function returns JSON-ready dicts (NaN where a value is undefined).
"""

from .cloud import cloud_to_cloud
from .dsm import compare_dsm, dsm_quality, nmad, perfect_dsm, reference_surface
from .markers import evaluate_markers, parse_gcp_list, read_poses, separation_errors, triangulate

__all__ = [
    "cloud_to_cloud",
    "compare_dsm",
    "dsm_quality",
    "evaluate_markers",
    "nmad",
    "parse_gcp_list",
    "perfect_dsm",
    "read_poses",
    "reference_surface",
    "separation_errors",
    "triangulate",
]
