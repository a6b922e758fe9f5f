"""``laz``: the dense cloud as ``points.laz`` (LAS 1.4, point format 7, RGB, 1 mm scale).

Coordinates are CRS metres (local project frame + origin) with the CRS as
WKT; runs that are not georeferenced write local coordinates, no CRS, and a
``zedmap_gis`` text VLR saying so.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from zedmap_gis.hookspecs import hookimpl
from zedmap_gis.io import write_laz_chunks
from zedmap_gis.model import CloudChunks, Products, cloud_chunks
from zedmap_gis.stages import Implementation, WriterParams


class LazWriter:
    """Writes ``products.cloud`` (local frame) to ``points.laz`` in CRS coordinates."""

    def __init__(self, params: WriterParams, context: Any = None) -> None:
        self.params = params

    def write(self, products: Products, out_dir: Path) -> list[Path]:
        """Write ``points.laz`` (CRS metres = local + origin), streaming the cloud chunk by chunk;
        nothing for previews or an empty cloud."""
        cloud = products.cloud
        if cloud is None or products.preview or len(cloud) == 0:
            return []
        frame = products.frame
        if frame.georeferenced and frame.crs:
            crs, note = frame.crs, f"zedmap_gis: project CRS {frame.crs}"
        else:
            crs = None
            note = "zedmap_gis: local frame, not georeferenced" + ("" if frame.metric else ", arbitrary scale")
        lo = cloud.bounds[0] if isinstance(cloud, CloudChunks) else cloud.points.min(axis=0)
        mins = frame.to_crs(lo[None])[0]
        chunks = ((frame.to_crs(c.points), c.colors) for c in cloud_chunks(cloud))
        return [write_laz_chunks(Path(out_dir) / "points.laz", chunks, mins, crs=crs, note=note)]


@hookimpl
def zedmap_gis_writers() -> list[Implementation]:
    return [
        Implementation(
            name="laz",
            stage="writer",
            factory=LazWriter,
            summary="points.laz: the fused cloud (LAS 1.4 + lazrs, RGB, CRS as WKT, 1 mm scale).",
        )
    ]
