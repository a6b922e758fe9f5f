"""Self-calibrate the camera from a flight: ``zedmap calibrate``."""

from __future__ import annotations

import json
import os
from typing import Any

from qgis.core import (
    QgsProcessingException,
    QgsProcessingOutputFile,
    QgsProcessingOutputString,
    QgsProcessingParameterDefinition,
    QgsProcessingParameterFile,
    QgsProcessingParameterFolderDestination,
    QgsProcessingParameterString,
)

from .. import cli, commands
from .base import ZedmapAlgorithm

DEFAULT_INTRINSICS = "cx,cy,k1,k2,k3,p1,p2"


class CalibrateAlgorithm(ZedmapAlgorithm):
    IMAGES = "IMAGES"
    GNSS = "GNSS"
    CAMERA = "CAMERA"
    INTRINSICS = "INTRINSICS"
    OUTPUT_FOLDER = "OUTPUT_FOLDER"
    CAMERA_FILE = "CAMERA_FILE"
    REPORT = "REPORT"
    SUMMARY = "SUMMARY"

    GROUP = "Reconstruction"
    GROUP_ID = "reconstruction"

    def name(self) -> str:
        return "calibrate"

    def displayName(self) -> str:
        return self.tr("Calibrate the camera from a flight")

    def tags(self) -> list[str]:
        return ["zedmap", "camera", "calibration", "self-calibration", "intrinsics", "principal point",
                "distortion", "drone", "uav"]

    def shortHelpString(self) -> str:
        return self.tr(
            "<p>Self-calibration (<i>zedmap calibrate</i>): maps the flight up to bundle adjustment, then "
            "adjusts every window's tie-points together with the camera's principal point and its radial and "
            "tangential distortion shared by the whole flight, the GNSS positions holding the block in "
            "place.</p><p>Writes OUTPUT_FOLDER/camera.json: give it as the <i>Camera file</i> of "
            "<i>Reconstruct from UAV images</i> or <i>Live mapping</i> for every later flight of the same "
            "drone and image size. Without one, the intrinsics come from EXIF with the principal point at the "
            "image centre (on the Brighton test flight the calibrated one lies 40 px lower, and the map "
            "comes 0.2 m closer to a reference model). Needs GNSS on at least three frames; a serpentine "
            "flight (strips flown both ways) determines the principal point best.</p>"
        )

    def initAlgorithm(self, config: Any = None) -> None:
        self.addParameter(QgsProcessingParameterFile(
            self.IMAGES, self.tr("Image folder"), behavior=QgsProcessingParameterFile.Folder))
        self.addParameter(QgsProcessingParameterFile(
            self.GNSS, self.tr("GNSS CSV (image, lat, lon, alt[, yaw]; overrides EXIF)"),
            fileFilter="CSV files (*.csv *.txt);;All files (*)", optional=True))
        self.addParameter(QgsProcessingParameterFile(
            self.CAMERA, self.tr("Starting camera file (unset: from EXIF)"),
            fileFilter="JSON files (*.json);;All files (*)", optional=True))
        p = QgsProcessingParameterString(
            self.INTRINSICS, self.tr("Intrinsics to estimate (from f, cx, cy, k1, k2, k3, p1, p2)"),
            defaultValue=DEFAULT_INTRINSICS)
        p.setFlags(p.flags() | QgsProcessingParameterDefinition.FlagAdvanced)
        self.addParameter(p)
        self.addParameter(QgsProcessingParameterFolderDestination(self.OUTPUT_FOLDER, self.tr("Output folder")))
        self.addOutput(QgsProcessingOutputFile(self.CAMERA_FILE, self.tr("Calibrated camera file")))
        self.addOutput(QgsProcessingOutputFile(self.REPORT, self.tr("Calibration report (JSON)")))
        self.addOutput(QgsProcessingOutputString(self.SUMMARY, self.tr("Summary")))

    def processAlgorithm(self, parameters: dict, context: Any, feedback: Any) -> dict:
        out = self.absolute(self.parameterAsFileOutput(parameters, self.OUTPUT_FOLDER, context))
        images = self.absolute(self.parameterAsFile(parameters, self.IMAGES, context))
        if not images or not os.path.isdir(images):
            raise QgsProcessingException(f"{images or '(no folder)'}: image folder not found")
        cmd = commands.calibrate_command(
            cli.executable_for(feedback), images, out,
            gnss=self.absolute(self.parameterAsFile(parameters, self.GNSS, context)) or None,
            camera=self.absolute(self.parameterAsFile(parameters, self.CAMERA, context)) or None,
            intrinsics=(self.parameterAsString(parameters, self.INTRINSICS, context) or "").strip() or None,
        )
        cli.run(cmd, feedback)
        report = os.path.join(out, "calibration.json")
        camera = os.path.join(out, "camera.json")
        if not os.path.isfile(camera) or not os.path.isfile(report):
            raise QgsProcessingException(f"{out}: zedmap calibrate wrote no camera.json")
        with open(report, encoding="utf-8") as fh:
            doc = json.load(fh)
        cam, before = doc["camera"], doc["camera_before"]
        summary = (
            f"principal point ({before['cx']:.1f}, {before['cy']:.1f}) -> ({cam['cx']:.1f}, {cam['cy']:.1f}) px, "
            f"k1 {cam['k1']:+.4f}, k2 {cam['k2']:+.4f}; reprojection {doc['adjustment']['rmse_initial_px']:.3f} "
            f"-> {doc['adjustment']['rmse_final_px']:.3f} px over {doc['frames']} frames"
        )
        feedback.pushInfo(summary)
        return {self.OUTPUT_FOLDER: out, self.CAMERA_FILE: camera, self.REPORT: report, self.SUMMARY: summary}
