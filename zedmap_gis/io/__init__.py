"""File formats: atomic writes, Cloud-Optimized GeoTIFF, LAZ, GeoJSON."""

from .atomic import atomic_path, json_ready, write_bytes_atomic, write_json_atomic, write_text_atomic
from .cog import read_raster, write_cog
from .laz import read_laz, write_laz, write_laz_chunks

__all__ = [
    "atomic_path",
    "json_ready",
    "read_laz",
    "read_raster",
    "write_bytes_atomic",
    "write_cog",
    "write_json_atomic",
    "write_laz",
    "write_laz_chunks",
    "write_text_atomic",
]
