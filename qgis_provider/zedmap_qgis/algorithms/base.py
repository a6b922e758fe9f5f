"""What the ZeD-MAP algorithms share."""

from __future__ import annotations

import os
from typing import Any

from qgis.core import (
    QgsProcessingAlgorithm,
    QgsProcessingContext,
    QgsProcessingException,
    QgsProcessingUtils,
    QgsProviderRegistry,
)
from qgis.PyQt.QtCore import QCoreApplication

from .. import backends, settings
from ..cli import executable_or_none


def stage_backends() -> backends.Backends:
    """The installed zedmap's stage implementations (cached; asked when the provider loaded)."""
    return backends.cached(executable_or_none(), timeout=settings.plugins_timeout())


class ZedmapAlgorithm(QgsProcessingAlgorithm):
    """Base class: translation, instance creation, small helpers."""

    GROUP = ""
    GROUP_ID = ""

    def tr(self, text: str) -> str:
        return QCoreApplication.translate("ZedmapProcessing", text)

    def createInstance(self) -> ZedmapAlgorithm:
        return type(self)()

    def group(self) -> str:
        return self.tr(self.GROUP)

    def groupId(self) -> str:
        return self.GROUP_ID

    def helpUrl(self) -> str:
        return ""

    # helpers
    @staticmethod
    def absolute(path: str | None) -> str:
        """An absolute path ('' stays ''), so that the logged command line works from anywhere."""
        return os.path.abspath(os.path.expanduser(path)) if path else ""

    @staticmethod
    def raster_path(layer: Any, what: str) -> str:
        """The local file behind a raster layer (the CLI reads files, not QGIS layers)."""
        if layer is None:
            raise QgsProcessingException(f"no {what} layer")
        source = layer.source()
        path = source
        if layer.providerType() == "gdal":
            parts = QgsProviderRegistry.instance().decodeUri("gdal", source)
            path = parts.get("path") or source
        if not os.path.isfile(path):
            raise QgsProcessingException(
                f"the {what} must be a raster file on disk (GeoTIFF), not {source!r}"
            )
        return path

    @staticmethod
    def load_on_completion(context: QgsProcessingContext, path: str, name: str, output: str,
                           vector: bool = False) -> None:
        """Add the raster (or, with ``vector``, the vector layer) to the project when the algorithm
        ends (GUI); harmless under qgis_process."""
        hint = QgsProcessingUtils.LayerHint.Vector if vector else QgsProcessingUtils.LayerHint.Raster
        details = QgsProcessingContext.LayerDetails(name, context.project(), output, hint)
        context.addLayerToLoadOnCompletion(path, details)

    @staticmethod
    def write_text(path: str, text: str) -> None:
        folder = os.path.dirname(os.path.abspath(path))
        os.makedirs(folder, exist_ok=True)
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(text)
