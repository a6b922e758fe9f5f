"""Live mapping from a folder the drone's images arrive in: ``zedmap watch``."""

from __future__ import annotations

import os
from typing import Any

from qgis.core import QgsProcessingParameterBoolean, QgsProcessingParameterNumber

from .. import cli, commands
from .reconstruct import ReconstructAlgorithm

#: Seconds a stopped (canceled) watch is given to write its products before it is killed.
FINISH_SECONDS = 600.0


class LiveMappingAlgorithm(ReconstructAlgorithm):
    """The parameters of "Reconstruct from UAV images", for a folder that is still filling."""

    IDLE_TIMEOUT = "IDLE_TIMEOUT"
    PAUSE_INTERVALS = "PAUSE_INTERVALS"
    LIVE_WINDOWS = "LIVE_WINDOWS"

    def name(self) -> str:
        return "live"

    def displayName(self) -> str:
        return self.tr("Live mapping (watch a folder)")

    def tags(self) -> list[str]:
        return [*super().tags(), "live", "watch", "real time", "stream"]

    def shortHelpString(self) -> str:
        return (
            "<p>Maps the images of a folder as they are written into it, for instance by the drone's "
            "ground station or a card reader during the flight (<i>zedmap watch</i>). Each image is "
            "read once its write has finished; clusters are mapped as soon as they close.</p>"
            "<p>While it runs, <i>preview_dsm.tif</i> and <i>preview_ortho.tif</i> in the output folder "
            "are rewritten every few clusters: add them to the map and refresh it to watch the map grow. "
            "When no image has come for the given number of frame intervals (at least 5 s), the frames "
            "so far are mapped at once and the previews rewritten (a landing, a hover, a battery "
            "change); images that come later go on in new clusters.</p>"
            "<p><b>Map every image as it arrives</b> (<i>--live</i>): instead of waiting for a cluster "
            "to close (a whole flight strip can be one cluster), each image is adjusted against the "
            "images before it and mapped at once, within about one frame interval. It makes a depth map "
            "per image, about twice the processing time of the paper's clusters: on 2 CPU cores it keeps "
            "up with an image every 2 s, not with one every second (then the map falls further behind "
            "along the flight; leave it off).</p>"
            "<p>The run ends when no image has come for the idle timeout (0: only when canceled), and "
            "then writes the products: DSM, true ortho, point cloud and report, as <i>Reconstruct from "
            "UAV images</i> does. Cancel also ends it with the products of the images so far.</p>"
            + super().shortHelpString()
        )

    def initAlgorithm(self, config: Any = None) -> None:
        super().initAlgorithm(config)
        images = self.parameterDefinition(self.IMAGES)
        images.setDescription(self.tr("Folder to watch"))
        self.addParameter(QgsProcessingParameterNumber(
            self.IDLE_TIMEOUT, self.tr("Finish after this many seconds without a new image (0 = when canceled)"),
            type=QgsProcessingParameterNumber.Double, defaultValue=120.0, minValue=0.0))
        self.addParameter(QgsProcessingParameterNumber(
            self.PAUSE_INTERVALS,
            self.tr("Map the frames so far after this many frame intervals without an image (0 = never)"),
            type=QgsProcessingParameterNumber.Double, defaultValue=3.0, minValue=0.0))
        self.addParameter(QgsProcessingParameterBoolean(
            self.LIVE_WINDOWS, self.tr("Map every image as it arrives (lowest latency, more processing)"),
            defaultValue=False))

    def processAlgorithm(self, parameters: dict, context: Any, feedback: Any) -> dict:
        folder, out = self.folders(parameters, context)
        options = self.pipeline_options(parameters, context)
        cmd = commands.watch_command(
            cli.executable_for(feedback), folder, out,
            idle_timeout=self.parameterAsDouble(parameters, self.IDLE_TIMEOUT, context),
            pause_intervals=self.parameterAsDouble(parameters, self.PAUSE_INTERVALS, context),
            live_windows=self.parameterAsBoolean(parameters, self.LIVE_WINDOWS, context),
            **options,
        )
        feedback.pushInfo(f"output CRS: {options['crs'] or 'automatic'}")
        feedback.pushInfo("live previews (add them to the map and refresh it): "
                          f"{os.path.join(out, 'preview_dsm.tif')}, {os.path.join(out, 'preview_ortho.tif')}")
        cli.run(cmd, feedback, finish_on_cancel=FINISH_SECONDS)
        return self.products(out, context, feedback)
