"""Frames and cameras: reading images, EXIF/XMP metadata, GNSS CSVs, intrinsics and the
flight's reference camera and image size."""

from .exif import read_frame
from .gnss_csv import read_gnss_csv
from .images import load_gray, load_rgb
from .intrinsics import camera_at_size, camera_from_exif, default_camera, read_camera_file, resolve_camera
from .reference import FlightReference, choose_reference, intrinsics_report
from .sensors import lookup_sensor, sensor_key

__all__ = [
    "FlightReference",
    "camera_at_size",
    "camera_from_exif",
    "choose_reference",
    "default_camera",
    "intrinsics_report",
    "load_gray",
    "load_rgb",
    "lookup_sensor",
    "read_camera_file",
    "read_frame",
    "read_gnss_csv",
    "resolve_camera",
    "sensor_key",
]
