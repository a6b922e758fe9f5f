"""Plugin discovery: built-ins and a throwaway third-party distribution, no core change."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from zedmap_gis.errors import PluginError
from zedmap_gis.geometry import rotation_from_ypr
from zedmap_gis.model import Anchors, CameraModel, DepthRequest, Pose, View
from zedmap_gis.plugins import load_registry
from zedmap_gis.stages import STAGES

PLUGIN_SOURCE = '''
"""A third-party depth backend: a robust plane through the anchors (flat sites)."""
from dataclasses import dataclass

import numpy as np

from zedmap_gis import hookimpl
from zedmap_gis.model import DepthMap
from zedmap_gis.stages import DepthParams, Implementation


@dataclass
class PlaneParams(DepthParams):
    iterations: int = 3


class PlaneDepth:
    def __init__(self, params, context):
        self.params = params

    def predict(self, request):
        ref = request.reference
        cam, pose = ref.camera, ref.pose
        a = request.anchors
        rays = cam.pixel_rays(a.uv)
        pts = rays * a.depth[:, None]                     # camera frame
        w = np.ones(len(pts))
        for _ in range(self.params.iterations):           # IRLS plane fit n.x = d
            c = (pts * w[:, None]).sum(0) / w.sum()
            _, _, vt = np.linalg.svd((pts - c) * np.sqrt(w)[:, None])
            n = vt[-1]
            r = np.abs((pts - c) @ n)
            w = 1.0 / np.maximum(r, 1e-3)
        h, wd = cam.height, cam.width
        u, v = np.meshgrid(np.arange(wd), np.arange(h))
        ray = cam.pixel_rays(np.column_stack([u.ravel(), v.ravel()]))
        denom = ray @ n
        depth = np.where(np.abs(denom) > 1e-9, (c @ n) / denom, np.nan).reshape(h, wd)
        depth[depth <= 0] = np.nan
        conf = np.full((h, wd), 0.5, np.float32)
        return DepthMap(frame=ref.frame, depth=depth.astype(np.float32), confidence=conf,
                        camera=cam, pose=pose, image=ref.image, backend="plane")


@hookimpl
def zedmap_gis_depth_models():
    return [Implementation("plane", "depth_model", PlaneDepth, params=PlaneParams,
                           summary="robust plane through the anchors")]
'''


@pytest.fixture
def thirdparty(tmp_path: Path) -> Path:
    """A throwaway distribution 'zedmap-plane-depth' on a temporary sys.path entry."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "zedmap_plane_depth.py").write_text(textwrap.dedent(PLUGIN_SOURCE))
    dist = site / "zedmap_plane_depth-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: zedmap-plane-depth\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[zedmap_gis]\nplane = zedmap_plane_depth\n")
    sys.path.insert(0, str(site))
    yield site
    sys.path.remove(str(site))
    sys.modules.pop("zedmap_plane_depth", None)


def test_builtin_stages_are_registered_through_entry_points() -> None:
    reg = load_registry()
    info = reg.describe()
    assert set(info) == set(STAGES)
    assert "folder" in reg.names("frame_source") and "watch" in reg.names("frame_source")
    assert {"serial", "thread"} <= set(reg.names("executor"))
    assert "scipy" in reg.names("bundle_adjuster")
    for stage_items in info.values():
        for item in stage_items:
            assert item["package"] == "zedmap-gis", item  # built-ins come through the same door


def test_unknown_implementation_names_the_installed_choices() -> None:
    reg = load_registry()
    with pytest.raises(PluginError) as exc:
        reg.get("executor", "no-such-executor")
    msg = str(exc.value)
    assert "no-such-executor" in msg and "serial" in msg and "thread" in msg and "\n" not in msg


def _request() -> DepthRequest:
    cam = CameraModel(64, 48, 50.0, 50.0, 31.5, 23.5)
    pose = Pose(R=rotation_from_ypr(0.0, -90.0, 0.0), C=np.array([0.0, 0.0, 40.0]))
    rng = np.random.default_rng(0)
    uv = rng.uniform([0, 0], [63, 47], (60, 2))
    rays = cam.pixel_rays(uv)
    # Ground plane z = 0 seen from 40 m straight down: depth 40 along the axis.
    depth = np.full(len(uv), 40.0)
    pts = rays * depth[:, None] @ pose.R + pose.C
    anchors = Anchors(0, uv, depth, np.full(len(uv), 0.1), pts)
    view = View(0, np.zeros((48, 64, 3), np.uint8), cam, pose)
    return DepthRequest(cluster=0, reference=view, neighbours=[], anchors=anchors)


def test_thirdparty_depth_backend_is_found_and_runs(thirdparty: Path) -> None:
    reg = load_registry()
    assert "plane" in reg.names("depth_model")
    item = next(i for i in reg.describe()["depth_model"] if i["name"] == "plane")
    assert item["package"] == "zedmap-plane-depth" and item["version"] == "0.1"
    assert item["params"] == {"iterations": 3}  # only what the plugin reads (width is the core's [depth])
    backend = reg.create("depth_model", "plane", reg.get("depth_model", "plane").impl.params_type(), None)
    out = backend.predict(_request())
    assert out.depth.shape == (48, 64)
    assert np.nanmax(np.abs(out.depth - 40.0)) < 1e-6


def test_plugins_cli_json_lists_the_thirdparty_backend(thirdparty: Path) -> None:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(thirdparty), os.environ.get("PYTHONPATH", "")]))
    exe = Path(sys.executable).with_name("zedmap")
    proc = subprocess.run([str(exe), "plugins", "--json"], capture_output=True, text=True, env=env, check=True)
    data = json.loads(proc.stdout)
    assert data["stages"] == list(STAGES)
    names = {(i["name"], i["package"]) for i in data["depth_model"]}
    assert ("plane", "zedmap-plane-depth") in names
    for stage in STAGES:
        for item in data[stage]:
            assert {"name", "package", "available", "missing", "params", "summary"} <= set(item)
