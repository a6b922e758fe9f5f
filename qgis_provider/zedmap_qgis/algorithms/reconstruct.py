"""Reconstruct from UAV images: ``zedmap run``."""

from __future__ import annotations

import os
from typing import Any

from qgis.core import (
    QgsCoordinateReferenceSystem,
    QgsProcessingException,
    QgsProcessingOutputFile,
    QgsProcessingOutputHtml,
    QgsProcessingOutputRasterLayer,
    QgsProcessingOutputVectorLayer,
    QgsProcessingParameterCrs,
    QgsProcessingParameterDefinition,
    QgsProcessingParameterEnum,
    QgsProcessingParameterFile,
    QgsProcessingParameterFolderDestination,
    QgsProcessingParameterNumber,
    QgsProcessingParameterString,
)

from .. import cli, commands
from .base import ZedmapAlgorithm, stage_backends

STAGE_PARAMS = (
    # parameter, stage, label
    ("MATCHER", "matcher", "Feature matcher"),
    ("BA", "bundle_adjuster", "Bundle-adjustment backend"),
    ("DEPTH", "depth_model", "Dense depth backend"),
    ("FUSER", "fuser", "Depth-map fuser"),
)


def crs_argument(crs: QgsCoordinateReferenceSystem | None) -> str | None:
    """``--crs`` value of a CRS parameter; None (automatic) when it is unset or invalid."""
    if crs is None or not crs.isValid():
        return None
    authid = crs.authid()
    if authid:
        return authid
    return crs.toWkt(QgsCoordinateReferenceSystem.WKT_PREFERRED)


class ReconstructAlgorithm(ZedmapAlgorithm):
    IMAGES = "IMAGES"
    GNSS = "GNSS"
    CAMERA = "CAMERA"
    MARKERS = "MARKERS"
    GCP = "GCP"
    CHECK_POINTS = "CHECK_POINTS"
    WIDTH = "WIDTH"
    DSM_CELL = "DSM_CELL"
    DEPTH_FRAMES = "DEPTH_FRAMES"
    DEPTH_FRAME_OPTIONS = ("middle", "window", "all")
    CRS = "CRS"
    CONFIG = "CONFIG"
    OUTPUT_FOLDER = "OUTPUT_FOLDER"
    DSM = "DSM"
    ORTHO = "ORTHO"
    POINTS = "POINTS"
    REPORT = "REPORT"
    MARKERS_LAYER = "MARKERS_LAYER"

    GROUP = "Reconstruction"
    GROUP_ID = "reconstruction"

    def name(self) -> str:
        return "reconstruct"

    def displayName(self) -> str:
        return self.tr("Reconstruct from UAV images")

    def tags(self) -> list[str]:
        return ["zedmap", "drone", "uav", "dsm", "ortho", "orthomosaic", "point cloud", "photogrammetry", "laz"]

    def shortHelpString(self) -> str:
        b = stage_backends()
        parts = [
            "Maps a folder of overlapping drone images with the ZeD-MAP pipeline (<i>zedmap run</i>): "
            "overlap-aware clusters, three-view bundle adjustment with pose anchors, dense metric depth, "
            "TSDF fusion. Writes a DSM and a true orthomosaic (Cloud-Optimized GeoTIFFs), a point cloud "
            "(LAZ), camera and cluster layers and an HTML report into the output folder; the DSM and the "
            "ortho are added to the project.",
            "GNSS, camera and marker files are optional: by default positions come from the images' EXIF. "
            "Output CRS: leave it unset for the UTM zone of the first GNSS fix.",
            "Ground control points (optional, a gcp_list.txt with surveyed markers clicked in the images): "
            "they fix the map's final position, scale and tilt together with GNSS, which alone leaves "
            "metres of offset and a small tilt. Markers named under <i>Check points</i> (comma-separated) "
            "are kept out of the fit; give the same file as the marker file to have the report measure "
            "the check points (markers used as control are left out of the marker distances).",
            "Processing width: the width in pixels at which depth is computed. "
            "DSM cell size: metres, 0 for about twice the ground sampling distance.",
            "Depth maps per cluster (advanced): <i>middle</i> (the method's: one per cluster), <i>window</i> "
            "(also the middle frame's two neighbours) or <i>all</i> (every frame of the cluster). More depth "
            "maps fill ground hidden beside buildings and trees, at one depth map's time per extra frame.",
            "The stage choices below are what the installed zedmap reports as available (<i>zedmap plugins</i>); "
            "with qgis_process give them by name, e.g. --MATCHER=orb --DEPTH=stereo.",
        ]
        for _param, stage, label in STAGE_PARAMS:
            parts.append(f"<b>{label}</b>:<br>" + b.describe(stage).replace("\n", "<br>"))
        if b.from_fallback:
            parts.append(f"(The list above is the built-in default: {b.error}.)")
        return "<p>" + "</p><p>".join(parts) + "</p>"

    def initAlgorithm(self, config: Any = None) -> None:
        b = stage_backends()
        self.addParameter(QgsProcessingParameterFile(
            self.IMAGES, self.tr("Image folder"), behavior=QgsProcessingParameterFile.Folder))
        self.addParameter(QgsProcessingParameterFile(
            self.GNSS, self.tr("GNSS CSV (image, lat, lon, alt[, yaw]; overrides EXIF)"),
            fileFilter="CSV files (*.csv *.txt);;All files (*)", optional=True))
        self.addParameter(QgsProcessingParameterFile(
            self.CAMERA, self.tr("Camera file (JSON: fx, fy, cx, cy, k1, k2, p1, p2, k3)"),
            fileFilter="JSON files (*.json);;All files (*)", optional=True))
        self.addParameter(QgsProcessingParameterFile(
            self.MARKERS, self.tr("Marker / GCP file (gcp_list.txt) for accuracy metrics"),
            fileFilter="GCP lists (*.txt);;All files (*)", optional=True))
        self.addParameter(QgsProcessingParameterFile(
            self.GCP, self.tr("Ground control points (gcp_list.txt): fix the georeference"),
            fileFilter="GCP lists (*.txt);;All files (*)", optional=True))
        self.addParameter(QgsProcessingParameterString(
            self.CHECK_POINTS, self.tr("Check points: ground control markers kept out of the fit (comma-separated)"),
            defaultValue="", optional=True))
        for param, stage, label in STAGE_PARAMS:
            options = b.options(stage)
            self.addParameter(QgsProcessingParameterEnum(
                param, self.tr(label), options=options, defaultValue=b.default(stage), usesStaticStrings=True))
        self.addParameter(QgsProcessingParameterNumber(
            self.WIDTH, self.tr("Processing width (pixels)"), type=QgsProcessingParameterNumber.Integer,
            defaultValue=1024, minValue=64, maxValue=16384))
        self.addParameter(QgsProcessingParameterNumber(
            self.DSM_CELL, self.tr("DSM cell size (m, 0 = automatic)"), type=QgsProcessingParameterNumber.Double,
            defaultValue=0.0, minValue=0.0))
        self.addParameter(QgsProcessingParameterCrs(
            self.CRS, self.tr("Output CRS (unset: automatic UTM zone)"), optional=True))
        frames = QgsProcessingParameterEnum(
            self.DEPTH_FRAMES, self.tr("Depth maps per cluster"), options=list(self.DEPTH_FRAME_OPTIONS),
            defaultValue="middle", usesStaticStrings=True)
        frames.setFlags(frames.flags() | QgsProcessingParameterDefinition.FlagAdvanced)
        self.addParameter(frames)
        cfg = QgsProcessingParameterFile(
            self.CONFIG, self.tr("Configuration file (TOML, YAML or JSON)"),
            fileFilter="Configuration (*.toml *.yaml *.yml *.json);;All files (*)", optional=True)
        cfg.setFlags(cfg.flags() | QgsProcessingParameterDefinition.FlagAdvanced)
        self.addParameter(cfg)
        self.addParameter(QgsProcessingParameterFolderDestination(self.OUTPUT_FOLDER, self.tr("Output folder")))
        self.addOutput(QgsProcessingOutputRasterLayer(self.DSM, self.tr("DSM")))
        self.addOutput(QgsProcessingOutputRasterLayer(self.ORTHO, self.tr("True ortho")))
        self.addOutput(QgsProcessingOutputFile(self.POINTS, self.tr("Point cloud (LAZ)")))
        self.addOutput(QgsProcessingOutputHtml(self.REPORT, self.tr("Report (HTML)")))
        self.addOutput(QgsProcessingOutputVectorLayer(
            self.MARKERS_LAYER, self.tr("Control and check points (markers.geojson, when markers are given)")))

    def pipeline_options(self, parameters: dict, context: Any) -> dict[str, Any]:
        """The keyword arguments of :func:`commands.run_command` (and ``watch_command``) that the
        parameters give, the image folder and output folder excepted."""
        stages = {param: self.parameterAsEnumString(parameters, param, context) for param, _s, _l in STAGE_PARAMS}
        crs = crs_argument(self.parameterAsCrs(parameters, self.CRS, context)
                           if parameters.get(self.CRS) not in (None, "") else None)
        return dict(
            gnss=self.absolute(self.parameterAsFile(parameters, self.GNSS, context)) or None,
            camera=self.absolute(self.parameterAsFile(parameters, self.CAMERA, context)) or None,
            markers=self.absolute(self.parameterAsFile(parameters, self.MARKERS, context)) or None,
            gcp=self.absolute(self.parameterAsFile(parameters, self.GCP, context)) or None,
            check_points=self.parameterAsString(parameters, self.CHECK_POINTS, context) or None,
            config=self.absolute(self.parameterAsFile(parameters, self.CONFIG, context)) or None,
            matcher=stages["MATCHER"], ba=stages["BA"], depth=stages["DEPTH"], fuser=stages["FUSER"],
            width=self.parameterAsInt(parameters, self.WIDTH, context),
            dsm_cell=self.parameterAsDouble(parameters, self.DSM_CELL, context),
            crs=crs,
            depth_frames=self.parameterAsEnumString(parameters, self.DEPTH_FRAMES, context),
        )

    def folders(self, parameters: dict, context: Any) -> tuple[str, str]:
        """The image folder and the output folder (absolute)."""
        images = self.absolute(self.parameterAsFile(parameters, self.IMAGES, context))
        out = self.absolute(self.parameterAsFileOutput(parameters, self.OUTPUT_FOLDER, context))
        if not images:
            raise QgsProcessingException("no image folder given")
        return images, out

    def processAlgorithm(self, parameters: dict, context: Any, feedback: Any) -> dict:
        images, out = self.folders(parameters, context)
        options = self.pipeline_options(parameters, context)
        cmd = commands.run_command(cli.executable_for(feedback), images, out, **options)
        feedback.pushInfo(f"output CRS: {options['crs'] or 'automatic'}")
        cli.run(cmd, feedback)
        return self.products(out, context, feedback)

    def products(self, out: str, context: Any, feedback: Any) -> dict:
        """The results: the products in ``out`` (an error is reported for each one missing); the
        DSM and the ortho are loaded into the project when the algorithm ends."""
        results: dict[str, Any] = {self.OUTPUT_FOLDER: out}
        products = {
            self.DSM: "dsm.tif", self.ORTHO: "ortho.tif", self.POINTS: "points.laz", self.REPORT: "report.html",
        }
        for key, name in products.items():
            path = os.path.join(out, name)
            if os.path.isfile(path):
                results[key] = path
            else:
                results[key] = None
                feedback.reportError(f"zedmap finished but wrote no {name} in {out}", False)
        if results[self.DSM]:
            self.load_on_completion(context, results[self.DSM], "ZeD-MAP DSM", self.DSM)
        if results[self.ORTHO]:
            self.load_on_completion(context, results[self.ORTHO], "ZeD-MAP true ortho", self.ORTHO)
        markers = os.path.join(out, "markers.geojson")
        results[self.MARKERS_LAYER] = markers if os.path.isfile(markers) else None
        if results[self.MARKERS_LAYER]:
            self.load_on_completion(context, markers, "ZeD-MAP control and check points", self.MARKERS_LAYER,
                                    vector=True)
        return results
