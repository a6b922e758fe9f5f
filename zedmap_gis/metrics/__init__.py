"""Quality metrics of the products (paper Eq. 4 to 7 and comparisons with references).

* :mod:`.quality` coverage, global std, NMAD, mean local std of one DSM
  (Eq. 5 to 7), on the cells of :mod:`.masks` (surveyed area, local std).
* :mod:`.comparison` height differences against a reference DSM, with the
  reference brought onto the estimate's grid by :mod:`.reference` and the
  vertical, 3D, rigid or similarity alignment of :mod:`.alignment`;
  :mod:`.heights` reads and samples a DSM's heights, :mod:`.statistics`
  holds NMAD and the error summaries.
* :mod:`.markers` GCP-list parsing, marker triangulation with the final
  poses, horizontal/vertical separation errors between marker pairs.
* :mod:`.cloud` cloud-to-cloud distances against a reference point cloud.
* :mod:`.coverage` the ground two or more frames see (footprints cast from the
  solved poses) and the fraction of it a DSM covers.

Every length is in metres, every relative error in percent, and every
function returns JSON-ready dicts (NaN where a value is undefined).
"""

from .cloud import cloud_to_cloud, distance_stats
from .comparison import compare_dsm
from .coverage import GroundPlane, frame_footprint, multi_view_area, run_coverage, seen_ground_coverage
from .heights import heights_of
from .markers import evaluate_markers, parse_gcp_list, read_poses, separation_errors, triangulate
from .masks import hull_mask, local_std
from .quality import dsm_quality
from .reference import aggregate_max, perfect_dsm, reference_surface
from .statistics import NMAD_FACTOR, nmad

__all__ = [
    "NMAD_FACTOR",
    "GroundPlane",
    "aggregate_max",
    "cloud_to_cloud",
    "compare_dsm",
    "distance_stats",
    "dsm_quality",
    "evaluate_markers",
    "frame_footprint",
    "heights_of",
    "hull_mask",
    "local_std",
    "multi_view_area",
    "nmad",
    "parse_gcp_list",
    "perfect_dsm",
    "read_poses",
    "reference_surface",
    "run_coverage",
    "seen_ground_coverage",
    "separation_errors",
    "triangulate",
]
