"""The QGIS Processing provider (qgis_provider/zedmap_qgis).

Two kinds of tests:

* the plugin's standard-library helpers (command lines, JSON progress,
  executable lookup, process-group cancel, the stage list, HTML reports) and
  the ``zedmap qgis-plugin`` packaging command, with no QGIS at all;
* ``@pytest.mark.qgis``: Debian's real QGIS, headless (``QT_QPA_PLATFORM=offscreen``,
  HOME in a temporary folder): the plugin zip is installed into a fresh profile
  with ``zedmap qgis-plugin install``, enabled and run with
  ``/usr/bin/qgis_process.bin``; layers are opened with ``/usr/bin/python3``'s
  ``qgis.core``. The algorithms run this virtualenv's ``zedmap`` (through
  ``ZEDMAP_EXECUTABLE``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "qgis_provider"))

from zedmap_qgis import backends, commands, process, report_html  # noqa: E402

ZEDMAP = str(Path(sys.executable).with_name("zedmap"))
QGIS_PROCESS = "/usr/bin/qgis_process.bin"
SYSTEM_PYTHON = "/usr/bin/python3"
ALGORITHMS = ("zedmap:reconstruct", "zedmap:live", "zedmap:calibrate", "zedmap:dsmquality", "zedmap:markererrors",
              "zedmap:simulate")
# ETRS89 / UTM 33N: not the simulator's EPSG:32633, so the CRS the DSM ends up in shows that the
# algorithm's CRS parameter reached zedmap run.
OUTPUT_CRS = "EPSG:25833"


# --------------------------------------------------------------------------
# command lines
def test_run_command_flags() -> None:
    cmd = commands.run_command(
        "/x/zedmap", "/data/images", "/data/out", gnss="/data/g.csv", camera="/data/c.json",
        markers="/data/gcp_list.txt", matcher="orb", ba="scipy", depth="stereo", fuser="tsdf",
        width=512, dsm_cell=0.25, crs="EPSG:32633", depth_frames="window",
        gcp="/data/control.txt", check_points=" G1, G2 ,",
    )
    assert cmd[:6] == ["/x/zedmap", "run", "/data/images", "-o", "/data/out", "--progress"]
    assert cmd[6] == "json"
    pairs = dict(zip(cmd[7::2], cmd[8::2]))
    assert pairs == {
        "--gnss": "/data/g.csv", "--camera": "/data/c.json", "--markers": "/data/gcp_list.txt",
        "--matcher": "orb", "--ba": "scipy", "--depth": "stereo", "--fuser": "tsdf",
        "--width": "512", "--dsm-cell": "0.25", "--crs": "EPSG:32633", "--depth-frames": "window",
        "--gcp": "/data/control.txt", "--check-points": "G1,G2",
    }
    # check points without a control file mean nothing: left out
    assert "--check-points" not in commands.run_command("zedmap", "i", "o", check_points="G1")
    # optional files left out, automatic CRS: no flags
    for crs in (None, "", "auto", "  "):
        short = commands.run_command("zedmap", "i", "o", width=1024, dsm_cell=0.0, crs=crs, depth_frames="middle")
        assert short == ["zedmap", "run", "i", "-o", "o", "--progress", "json", "--width", "1024",
                         "--dsm-cell", "0"]


def test_run_command_matches_the_cli_parser() -> None:
    """Every flag the plugin writes is one ``zedmap run`` accepts, with the value it means."""
    from zedmap_gis.cli import build_parser

    cmd = commands.run_command(
        ZEDMAP, "imgs", "out", gnss="g.csv", camera="c.json", markers="m.txt", config="c.toml",
        matcher="sift", ba="scipy", depth="stereo", fuser="tsdf", width=640, dsm_cell=0.5, crs="EPSG:25833",
        depth_frames="all", gcp="gcp.txt", check_points="A,B",
    )
    args = build_parser().parse_args(cmd[1:])
    assert (args.gcp, args.check_points) == ("gcp.txt", ["A", "B"])
    assert (args.command, str(args.images), str(args.output), args.progress) == ("run", "imgs", "out", "json")
    assert (args.gnss, args.camera, args.markers, str(args.config)) == ("g.csv", "c.json", "m.txt", "c.toml")
    assert (args.matcher, args.ba, args.depth, args.fuser) == ("sift", "scipy", "stereo", "tsdf")
    assert (args.width, args.dsm_cell, args.crs, args.depth_frames) == (640, 0.5, "EPSG:25833", "all")

    ev = commands.evaluate_command(ZEDMAP, "d.tif", reference="r.tif", align="xyz", window=5, area="extent",
                                   output_json="q.json")
    a = build_parser().parse_args(ev[1:])
    assert (a.dsm, a.reference, a.align, a.window, a.area, a.json, a.output) == (
        "d.tif", "r.tif", "xyz", 5, "extent", True, "q.json")
    mk = commands.evaluate_command(ZEDMAP, "run/dsm.tif", markers="gcp.txt", run="run", min_separation=2.5)
    a = build_parser().parse_args(mk[1:])
    assert (a.markers, a.run, a.min_separation, a.json, a.reference) == ("gcp.txt", "run", 2.5, True, None)
    with pytest.raises(ValueError):
        commands.evaluate_command(ZEDMAP, "d.tif", markers="gcp.txt")

    sim = commands.simulate_command(ZEDMAP, "sim", frames=8, strips=2, altitude=55.5, width=640, height=480,
                                    gnss_sigma=(2.0, 3.0), seed=1)
    a = build_parser().parse_args(sim[1:])
    assert (a.out, a.frames, a.strips, a.altitude, a.width, a.height, a.gnss_sigma, a.seed, a.json) == (
        "sim", "8", "2", "55.5", "640", "480", "2,3", "1", True)


def test_watch_command_matches_the_cli_parser() -> None:
    """The live algorithm's command line is one ``zedmap watch`` accepts, with the run's options."""
    from zedmap_gis.cli import build_parser

    cmd = commands.watch_command(
        ZEDMAP, "incoming", "live", gnss="g.csv", camera="c.json", matcher="sift", depth="stereo",
        width=512, dsm_cell=0.0, crs="EPSG:25833", idle_timeout=90, pause_intervals=2.5,
    )
    assert cmd[:7] == [ZEDMAP, "watch", "incoming", "-o", "live", "--progress", "json"]
    args = build_parser().parse_args(cmd[1:])
    assert (args.command, str(args.images), str(args.output)) == ("watch", "incoming", "live")
    assert (args.gnss, args.camera, args.matcher, args.depth, args.width, args.crs) == (
        "g.csv", "c.json", "sift", "stereo", 512, "EPSG:25833")
    assert (args.idle_timeout, args.pause_intervals, args.live) == (90.0, 2.5, False)
    bare = commands.watch_command("zedmap", "i", "o")
    assert bare == ["zedmap", "watch", "i", "-o", "o", "--progress", "json"]
    live = build_parser().parse_args(commands.watch_command(ZEDMAP, "i", "o", live_windows=True)[1:])
    assert live.live is True


def test_calibrate_command_matches_the_cli_parser() -> None:
    """The calibration algorithm's command line is one ``zedmap calibrate`` accepts."""
    from zedmap_gis.cli import build_parser

    cmd = commands.calibrate_command(ZEDMAP, "imgs", "calib", gnss="g.csv", camera="c.json", intrinsics="cx,cy,k1")
    assert cmd[:7] == [ZEDMAP, "calibrate", "imgs", "-o", "calib", "--progress", "json"]
    args = build_parser().parse_args(cmd[1:])
    assert (args.command, str(args.images), str(args.output)) == ("calibrate", "imgs", "calib")
    assert (args.gnss, args.camera, args.intrinsics) == ("g.csv", "c.json", "cx,cy,k1")
    assert commands.calibrate_command("zedmap", "i", "o") == ["zedmap", "calibrate", "i", "-o", "o", "--progress",
                                                              "json"]


def test_numbers_round_trip() -> None:
    assert commands.number(3) == "3"
    assert commands.number(2.0) == "2"
    assert commands.number(0.1) == "0.1"
    assert float(commands.number(1 / 3)) == 1 / 3
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ValueError):
            commands.number(bad)


# --------------------------------------------------------------------------
# progress lines
def test_parse_progress_line() -> None:
    ev = process.parse_progress_line('{"progress": 42.5, "stage": "frames", "message": "DJI_0031.JPG", "done": 3}')
    assert ev == {"progress": 42.5, "stage": "frames", "message": "DJI_0031.JPG", "done": 3}
    assert process.progress_text(ev) == "frames: DJI_0031.JPG"
    status = process.parse_progress_line('{"progress": null, "message": "fusing cluster 2"}')
    assert status["progress"] is None and process.progress_text(status) == "fusing cluster 2"
    assert process.parse_progress_line('{"progress": 250}')["progress"] == 100.0
    assert process.parse_progress_line('{"progress": "x"}')["progress"] is None
    for other in ("zedmap: error: empty: image folder is empty", "", "{not json}", '{"stage": "x"}',
                  "[1, 2]", "/usr/lib/python3/warnings.py:1: RuntimeWarning: All-NaN slice encountered"):
        assert process.parse_progress_line(other) is None
    assert process.is_error_line("zedmap: error: empty: image folder is empty")
    assert process.is_error_line("zedmap: internal error: ValueError: x (run with --verbose for details)")
    assert not process.is_error_line("zedmap: 10 frames used")


def test_progress_lines_of_the_real_cli() -> None:
    """What the CLI's ``--progress json`` reporter writes is what the parser reads."""
    import io

    from zedmap_gis.progress import Progress

    stream = io.StringIO()
    p = Progress("json", stream=stream)
    p.start("frames", total=4, desc="frames")
    for i in range(4):
        time.sleep(0.21)  # the reporter throttles updates to 5 per second
        p.update("frames", message=f"IMG_{i}.JPG")
    p.message("fusing")
    p.start("clusters")
    p.finish("clusters")
    p.finish("frames")
    events = [process.parse_progress_line(line) for line in stream.getvalue().splitlines()]
    assert all(e is not None for e in events)
    assert [e["progress"] for e in events] == [0.0, 25.0, 50.0, 75.0, 100.0, None, 0.0, 100.0, 100.0]
    assert process.progress_text(events[2]) == "frames: IMG_1.JPG"
    assert process.progress_text(events[5]) == "fusing"


# --------------------------------------------------------------------------
# the executable
def _exe(path: Path) -> Path:
    path.write_text("#!/bin/sh\nexit 0\n")
    path.chmod(0o755)
    return path


def test_find_executable_order(tmp_path: Path) -> None:
    setting = _exe(tmp_path / "zedmap-setting")
    env_exe = _exe(tmp_path / "zedmap-env")
    on_path = str(_exe(tmp_path / "zedmap-path"))

    def which(name: str) -> str:
        return on_path

    env = {"ZEDMAP_EXECUTABLE": str(env_exe)}
    assert process.find_executable(str(setting), env, which) == (str(setting), "provider setting")
    assert process.find_executable("", env, which) == (str(env_exe), "environment variable ZEDMAP_EXECUTABLE")
    assert process.find_executable(None, {}, which) == (on_path, "PATH")
    # a folder holding zedmap (e.g. the virtualenv's bin/)
    folder = tmp_path / "bin"
    folder.mkdir()
    inside = _exe(folder / "zedmap")
    assert process.find_executable(str(folder), {}, which)[0] == str(inside)
    # given but wrong: an error, not silently another zedmap
    with pytest.raises(process.ExecutableNotFoundError, match="provider settings"):
        process.find_executable(str(tmp_path / "missing"), env, which)
    with pytest.raises(process.ExecutableNotFoundError, match="ZEDMAP_EXECUTABLE"):
        process.find_executable(None, {"ZEDMAP_EXECUTABLE": str(tmp_path / "missing")}, which)
    with pytest.raises(process.ExecutableNotFoundError, match="not found"):
        process.find_executable(None, {}, lambda name: None)


def test_child_environment_drops_qgis_python() -> None:
    env = process.child_environment({"PYTHONPATH": "/usr/share/qgis/python", "PYTHONHOME": "/usr",
                                     "PATH": "/bin", "GDAL_DATA": "/g"})
    assert "PYTHONPATH" not in env and "PYTHONHOME" not in env
    assert env["PATH"] == "/bin" and env["GDAL_DATA"] == "/g" and env["PYTHONUNBUFFERED"] == "1"


# --------------------------------------------------------------------------
# running and cancelling
FAKE_CLI = textwrap.dedent(
    """
    import json, subprocess, sys, time
    mode = sys.argv[1]
    if mode == "fail":
        print('{"progress": 10.0, "stage": "frames", "message": "a"}', file=sys.stderr, flush=True)
        print("some warning: text", file=sys.stderr, flush=True)
        print("zedmap: error: empty: image folder is empty", file=sys.stderr, flush=True)
        sys.exit(2)
    if mode == "ok":
        for i in range(1, 5):
            print(json.dumps({"progress": 25.0 * i, "stage": "frames", "message": f"f{i}"}), file=sys.stderr,
                  flush=True)
        print(json.dumps({"answer": 42}))
        sys.exit(0)
    # "tree": a grandchild that ignores nothing, then wait forever
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    print(child.pid, flush=True)
    print('{"progress": 5.0, "stage": "frames", "message": "started"}', file=sys.stderr, flush=True)
    time.sleep(600)
    """
)


@pytest.fixture
def fake_cli(tmp_path: Path) -> list[str]:
    script = tmp_path / "fake_zedmap.py"
    script.write_text(FAKE_CLI)
    return [sys.executable, str(script)]


def test_run_process_progress_and_stdout(fake_cli: list[str]) -> None:
    events: list[dict] = []
    res = process.run_process([*fake_cli, "ok"], on_progress=events.append)
    assert res.ok and res.returncode == 0
    assert [e["progress"] for e in events] == [25.0, 50.0, 75.0, 100.0]
    assert json.loads("\n".join(res.stdout)) == {"answer": 42}


def test_run_process_failure_message(fake_cli: list[str]) -> None:
    text: list[str] = []
    res = process.run_process([*fake_cli, "fail"], on_stderr=text.append)
    assert res.returncode == 2 and not res.ok
    assert res.error == "zedmap: error: empty: image folder is empty"
    assert res.failure_message() == res.error
    assert "some warning: text" in text  # forwarded; progress lines are not
    assert not any(line.startswith("{") for line in text)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(") ")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(sys.platform.startswith("win"), reason="POSIX process groups")
def test_cancel_kills_the_process_tree(fake_cli: list[str]) -> None:
    state: dict = {}

    def on_start(pid: int) -> None:
        state["pid"] = pid
        state["t0"] = time.monotonic()

    def is_canceled() -> bool:
        return "grandchild" in state and time.monotonic() - state["t0"] > 0.3

    res = process.run_process([*fake_cli, "tree"], on_start=on_start, is_canceled=is_canceled,
                              on_stdout=lambda line: state.setdefault("grandchild", int(line)), grace=2.0)
    assert res.canceled and not res.ok and res.failure_message() == "zedmap was canceled"
    assert res.seconds < 10
    assert os.getpgid(os.getpid()) != res.pid  # the child had its own group
    for pid in (state["pid"], state["grandchild"]):
        assert not _alive(pid), pid
    with pytest.raises(ProcessLookupError):
        os.killpg(res.pid, 0)


@pytest.mark.skipif(sys.platform.startswith("win"), reason="POSIX process groups")
def test_a_stopped_watch_writes_its_outputs_within_the_grace(tmp_path: Path) -> None:
    """What the live algorithm's cancel relies on: ``zedmap watch`` stopped with SIGTERM (the
    cancel's first signal) finishes its run and exits with 0 when given the time."""
    from synthetic_images import write_jpeg

    live = tmp_path / "incoming"
    live.mkdir()
    for i in range(4):
        write_jpeg(live / f"IMG_{i:03d}.jpg", size=(320, 240), lat=47.07 + i * 15 / 111_200, seed=i)
    out = tmp_path / "out"
    log = out / "run_log.jsonl"
    deadline = time.monotonic() + 120

    def is_canceled() -> bool:  # stop once every frame is in (or give up)
        return time.monotonic() > deadline or (log.exists() and log.read_text().count('"frame_ingested"') == 4)

    res = process.run_process(
        [ZEDMAP, "watch", str(live), "-o", str(out), "--progress", "json", "--stop-after", "clusters",
         "--flight-height", "60", "--idle-timeout", "0", "--poll", "0.2"],
        is_canceled=is_canceled, grace=60.0,
    )
    assert time.monotonic() < deadline
    assert res.canceled and res.returncode == 0, res.stderr_tail
    summary = json.loads((out / "run_summary.json").read_text())
    assert summary["frames_used"] == 4 and summary["clusters"]


# --------------------------------------------------------------------------
# stage implementations
def test_backends_from_the_installed_zedmap() -> None:
    out = subprocess.run([ZEDMAP, "plugins", "--json"], capture_output=True, text=True, check=True, timeout=120)
    data = json.loads(out.stdout)
    b = backends.parse_plugins_json(out.stdout)
    assert not b.from_fallback
    for stage in backends.STAGES:
        want = [it["name"] for it in data[stage] if it["available"]]
        assert b.options(stage) == want
        assert b.default(stage) in want
    assert b.default("depth_model") == "stereo" and b.default("fuser") == "tsdf"
    q = backends.query(ZEDMAP, timeout=120)
    assert q.names == b.names and q.error is None


def test_backends_fallback(tmp_path: Path) -> None:
    b = backends.query(str(tmp_path / "no-such-zedmap"))
    assert b.from_fallback and "cannot start" in b.error
    assert b.options("matcher") == ["orb", "sift"] and b.default("matcher") == "sift"
    assert (b.default("bundle_adjuster"), b.default("depth_model"), b.default("fuser")) == ("scipy", "stereo", "tsdf")
    slow = _exe(tmp_path / "slow")
    slow.write_text("#!/bin/sh\nsleep 30\n")
    t0 = time.monotonic()
    b = backends.query(str(slow), timeout=0.5)
    assert b.from_fallback and "did not answer" in b.error and time.monotonic() - t0 < 10
    bad = _exe(tmp_path / "bad")
    bad.write_text("#!/bin/sh\necho 'zedmap: error: boom' >&2\nexit 2\n")
    assert "status 2" in backends.query(str(bad)).error
    # an available list without one stage: that stage falls back, the others are kept
    partial = json.dumps({"matcher": [{"name": "orb", "available": True}, {"name": "x", "available": False}],
                          "bundle_adjuster": [{"name": "gtsam", "available": True}],
                          "depth_model": [{"name": "murre", "available": False}], "fuser": []})
    b = backends.parse_plugins_json(partial)
    assert b.options("matcher") == ["orb"] and b.default("matcher") == "orb"
    assert b.options("bundle_adjuster") == ["gtsam"]
    assert b.options("depth_model") == ["stereo"] and "depth_model" in b.error and "fuser" in b.error
    with pytest.raises(ValueError):
        backends.parse_plugins_json("[]")


# --------------------------------------------------------------------------
# reports
def test_html_report_from_evaluate_json() -> None:
    res = {
        "dsm": "out/dsm.tif", "crs": "EPSG:32633",
        "quality": {"coverage": 0.5, "n_valid": 10, "n_area": 20, "n_cells": 30, "area": "hull", "std": 1.25,
                    "nmad": 0.75, "mean": 1.0, "median": 1.0, "min": 0.0, "max": 2.0, "window": 3,
                    "mean_local_std": 0.125, "n_local": 9, "cell_size": 0.3},
        "reference": {"path": "ref.tif", "align": "vertical", "offset": {"dx": 0.0, "dy": 0.0, "dz": 0.5},
                      "raw": {"rmse": 1.5, "nmad": 0.25, "median": 0.5, "abs_p95": 2.0, "n": 7},
                      "aligned": {"rmse": 1.0, "nmad": 0.25, "median": 0.0, "abs_p95": 1.5, "n": 7},
                      "completeness": 0.9, "n_both_in_area": 9, "n_reference_in_area": 10},
        "markers": {"gcp_list": "g<1>.txt", "n_markers": 2, "n_measured": 2, "unmeasured": [],
                    "markers": {"A": {"status": "measured", "n_views": 3, "error": [0.1, 0.2, 0.3]}},
                    "separations": {"n_pairs": 1, "mean_err_xy": 0.4, "mean_err_z": 0.2, "mean_rel_xy": 1.0,
                                    "mean_rel_z": 2.0, "pairs": [{"a": "A", "b": "B", "err_xy": 0.4}]},
                    "absolute": {"rmse_xy": 1.1, "rmse_z": 0.6}, "warnings": []},
    }
    page = report_html.evaluation_report(res)
    assert page.startswith("<!DOCTYPE html>") and page.rstrip().endswith("</html>")
    for text in ("50.00 %", "1.250 m", "0.125 m", "90.00 %", "g&lt;1&gt;.txt", "<td>A</td>", "0.400"):
        assert text in page, text
    assert "n/a" in report_html.markers_report({"markers": res["markers"]})  # pair fields not given
    assert "ground control" not in page
    with_control = report_html.markers_report({"markers": {**res["markers"], "control": ["G1", "G<2>"]}})
    assert "left out as the run's ground control points: G1, G&lt;2&gt;" in with_control


# --------------------------------------------------------------------------
# packaging
def test_plugin_zip_and_install(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from zedmap_gis.cli import main

    assert main(["qgis-plugin", "build", "-o", str(tmp_path / "dist"), "-q"]) == 0
    (zpath,) = (tmp_path / "dist").glob("zedmap_qgis-*.zip")
    with zipfile.ZipFile(zpath) as zf:
        names = zf.namelist()
        meta = zf.read("zedmap_qgis/metadata.txt").decode()
    assert "hasProcessingProvider=yes" in meta and "qgisMinimumVersion=" in meta
    for module in ("__init__.py", "plugin.py", "provider.py", "cli.py", "settings.py", "process.py",
                   "algorithms/reconstruct.py", "algorithms/dsm_quality.py", "algorithms/marker_errors.py",
                   "algorithms/simulate.py"):
        assert f"zedmap_qgis/{module}" in names
    assert all(n.startswith("zedmap_qgis/") for n in names)
    assert not any("__pycache__" in n or n.endswith(".pyc") for n in names)
    profiles = tmp_path / "profiles"
    assert main(["qgis-plugin", "install", "--zip", str(zpath), "--profile", "p1",
                 "--profiles-dir", str(profiles), "-q"]) == 0
    target = profiles / "p1" / "python" / "plugins" / "zedmap_qgis"
    assert (target / "metadata.txt").read_text() == meta
    (target / "stale.py").write_text("")
    assert main(["qgis-plugin", "install", "--profile", "p1", "--profiles-dir", str(profiles), "-q"]) == 0
    assert not (target / "stale.py").exists() and (target / "provider.py").is_file()
    assert main(["qgis-plugin", "install", "--zip", str(tmp_path / "nope.zip"), "--profiles-dir",
                 str(profiles)]) == 2
    assert main(["qgis-plugin", "build", "--source", str(tmp_path), "-o", str(tmp_path)]) == 2
    if sys.platform.startswith("linux"):  # the default profiles folder is under HOME
        monkeypatch.setenv("HOME", str(tmp_path / "home"))
        assert main(["qgis-plugin", "install", "-q"]) == 0
        default = tmp_path / "home/.local/share/QGIS/QGIS3/profiles/default/python/plugins/zedmap_qgis"
        assert (default / "metadata.txt").is_file()


def test_plugin_code_imports_only_qgis_and_the_standard_library() -> None:
    import ast

    allowed_top = {"qgis", "processing"} | set(sys.stdlib_module_names)
    for path in (ROOT / "qgis_provider" / "zedmap_qgis").rglob("*.py"):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                mods = [node.module or ""]
            else:
                continue
            for m in mods:
                assert m.split(".")[0] in allowed_top, f"{path.name} imports {m}"
                if m.split(".")[0] == "processing":  # QGIS's own Processing plugin, only for its options page
                    assert path.name == "settings.py"


# --------------------------------------------------------------------------
# real QGIS
qgis = pytest.mark.qgis


def _need_qgis() -> None:
    if not os.path.exists(QGIS_PROCESS):
        pytest.skip(f"{QGIS_PROCESS} not found (Debian's qgis package; .ci/run installs it)")


@pytest.fixture(scope="module")
def qgis_env(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A fresh HOME with the plugin installed by ``zedmap qgis-plugin install`` and enabled."""
    _need_qgis()
    home = tmp_path_factory.mktemp("qgis_home")
    runtime = home / "xdg-runtime"
    runtime.mkdir(mode=0o700)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV", "QGIS"))}
    env.update(HOME=str(home), QT_QPA_PLATFORM="offscreen", XDG_RUNTIME_DIR=str(runtime),
               ZEDMAP_EXECUTABLE=ZEDMAP, LC_ALL="C.UTF-8")
    profiles = home / ".local" / "share" / "QGIS" / "QGIS3" / "profiles"
    subprocess.run([ZEDMAP, "qgis-plugin", "install", "--profiles-dir", str(profiles), "-q"],
                   check=True, env=env, timeout=120)
    proc = subprocess.run([QGIS_PROCESS, "plugins", "enable", "zedmap_qgis"], capture_output=True, text=True,
                          env=env, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return {"env": env, "home": home, "plugins": profiles / "default" / "python" / "plugins"}


def qgis_run(qgis_env: dict, alg: str, timeout: float = 600, **params: object) -> subprocess.CompletedProcess:
    cmd = [QGIS_PROCESS, "--json", "run", alg] + [f"--{k}={v}" for k, v in params.items()]
    return subprocess.run(cmd, capture_output=True, text=True, env=qgis_env["env"], timeout=timeout)


def qgis_json(proc: subprocess.CompletedProcess) -> dict:
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads(proc.stdout[proc.stdout.index("{"):])


def open_rasters(qgis_env: dict, *paths: str) -> list[dict]:
    """Open the files as QgsRasterLayer in the system Python's qgis.core."""
    script = textwrap.dedent(
        """
        import json, sys
        from qgis.core import QgsApplication, QgsRasterLayer
        app = QgsApplication([], False)
        app.initQgis()
        out = []
        for p in sys.argv[1:]:
            layer = QgsRasterLayer(p, "x")
            out.append({"path": p, "valid": layer.isValid(), "crs": layer.crs().authid(),
                        "bands": layer.bandCount(), "width": layer.width(), "height": layer.height()})
            del layer  # before exitQgis, or the interpreter's teardown crashes
        print(json.dumps(out), flush=True)
        app.exitQgis()
        """
    )
    proc = subprocess.run([SYSTEM_PYTHON, "-c", script, *paths], capture_output=True, text=True,
                          env=qgis_env["env"], timeout=120)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def sim(qgis_env: dict, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A small flight made by the "Simulate a flight" algorithm (8 frames, 2 strips, 640 x 480)."""
    out = tmp_path_factory.mktemp("qgis_sim") / "flight"
    res = qgis_json(qgis_run(qgis_env, "zedmap:simulate", OUTPUT=out, FRAMES=8, STRIPS=2, WIDTH=640,
                             HEIGHT=480, SEED=1))
    return res


@pytest.fixture(scope="module")
def recon(qgis_env: dict, sim: dict, tmp_path_factory: pytest.TempPathFactory) -> dict:
    r = sim["results"]
    out = tmp_path_factory.mktemp("qgis_run") / "map"
    t0 = time.monotonic()
    res = qgis_json(qgis_run(qgis_env, "zedmap:reconstruct", IMAGES=r["IMAGES"], GNSS=r["GNSS_CSV"],
                             CAMERA=r["CAMERA"], MARKERS=r["GCP_LIST"], WIDTH=512, CRS=OUTPUT_CRS,
                             OUTPUT_FOLDER=out))
    res["seconds"] = time.monotonic() - t0
    return res


@qgis
def test_qgis_lists_the_algorithms(qgis_env: dict) -> None:
    proc = subprocess.run([QGIS_PROCESS, "--json", "list"], capture_output=True, text=True,
                          env=qgis_env["env"], timeout=300)
    data = json.loads(proc.stdout[proc.stdout.index("{"):])
    provider = data["providers"]["zedmap"]
    assert provider["name"] == "ZeD-MAP" and provider["is_active"]
    assert set(ALGORITHMS) <= set(provider["algorithms"])
    names = {k: v["name"] for k, v in provider["algorithms"].items()}
    assert names["zedmap:reconstruct"] == "Reconstruct from UAV images"
    assert names["zedmap:live"] == "Live mapping (watch a folder)"
    assert names["zedmap:calibrate"] == "Calibrate the camera from a flight"
    assert names["zedmap:dsmquality"] == "DSM quality metrics"
    assert names["zedmap:markererrors"] == "Marker distance errors"
    assert names["zedmap:simulate"] == "Simulate a flight"


@qgis
def test_qgis_reconstruct_enums_come_from_zedmap_plugins(qgis_env: dict) -> None:
    proc = subprocess.run([QGIS_PROCESS, "help", "zedmap:reconstruct"], capture_output=True, text=True,
                          env=qgis_env["env"], timeout=300)
    assert proc.returncode == 0, proc.stderr
    available = backends.query(ZEDMAP, timeout=120)
    text = proc.stdout
    for param, stage in (("MATCHER", "matcher"), ("BA", "bundle_adjuster"), ("DEPTH", "depth_model"),
                         ("FUSER", "fuser")):
        block = text[text.index(f"\n{param}:"):].split("\n\n")[0]
        block = block.split("Acceptable values")[0]
        listed = [line.split(": ", 1)[1].strip() for line in block.splitlines() if line.strip().startswith("- ")]
        assert listed == available.options(stage), (param, block)
    block = text[text.index("\nDEPTH_FRAMES:"):].split("\n\n")[0].split("Acceptable values")[0]
    listed = [line.split(": ", 1)[1].strip() for line in block.splitlines() if line.strip().startswith("- ")]
    assert listed == ["middle", "window", "all"], block
    # ground control: an optional GCP list and its check points
    assert "\nGCP:" in text and "\nCHECK_POINTS:" in text
    assert "Ground control points" in text


@qgis
def test_qgis_simulate(qgis_env: dict, sim: dict) -> None:
    r = sim["results"]
    assert len(list(Path(r["IMAGES"]).glob("*.JPG"))) == 8
    for key in ("GNSS_CSV", "CAMERA", "GCP_LIST", "TRUTH_DSM", "TRUTH_ORTHO"):
        assert Path(r[key]).is_file(), key
    assert r["SCENE_CRS"] == "EPSG:32633"
    assert any("zedmap simulate" in line or " simulate " in line for line in sim["log"]["info"])
    layers = open_rasters(qgis_env, r["TRUTH_DSM"])
    assert layers[0]["valid"] and layers[0]["crs"] == "EPSG:32633"


@qgis
def test_qgis_calibrate_writes_a_camera_file(qgis_env: dict, sim: dict, tmp_path: Path) -> None:
    """The simulated camera's principal point is at the centre: the calibration, started from
    the EXIF guess, keeps it there and writes a camera file that ``--camera`` reads."""
    from zedmap_gis.frames.intrinsics import read_camera_file

    r = sim["results"]
    res = qgis_json(qgis_run(qgis_env, "zedmap:calibrate", IMAGES=r["IMAGES"], GNSS=r["GNSS_CSV"],
                             OUTPUT_FOLDER=tmp_path / "calib"))
    out = res["results"]
    cam = read_camera_file(out["CAMERA_FILE"])
    truth = read_camera_file(r["CAMERA"])
    assert abs(cam.cx - truth.cx) < 3.0 and abs(cam.cy - truth.cy) < 3.0, (cam, truth)
    assert Path(out["REPORT"]).is_file() and "principal point" in out["SUMMARY"]
    assert any("principal point" in line for line in res["log"]["info"])


@qgis
def test_qgis_reconstruct_produces_valid_rasters(qgis_env: dict, recon: dict) -> None:
    r = recon["results"]
    assert Path(r["OUTPUT_FOLDER"]).is_dir()
    assert Path(r["POINTS"]).is_file() and Path(r["POINTS"]).name == "points.laz"
    assert Path(r["REPORT"]).is_file() and Path(r["REPORT"]).name == "report.html"
    dsm, ortho = open_rasters(qgis_env, r["DSM"], r["ORTHO"])
    assert dsm["valid"] and ortho["valid"]
    assert dsm["crs"] == OUTPUT_CRS and ortho["crs"] == OUTPUT_CRS
    assert dsm["bands"] == 1 and ortho["bands"] >= 3 and dsm["width"] > 10 and dsm["height"] > 10
    # the markers given for accuracy metrics come back as a point layer (check points and errors)
    layer = json.loads(Path(r["MARKERS_LAYER"]).read_text())
    assert layer["features"] and {f["properties"]["role"] for f in layer["features"]} <= {"check", "unmeasured"}
    # the command line is echoed, with the CRS and the stage choices
    info = recon["log"]["info"]
    cmd = next(line for line in info if line.startswith(ZEDMAP + " run "))
    for part in ("-o", "--progress json", f"--crs {OUTPUT_CRS}", "--width 512", "--matcher", "--depth"):
        assert part in cmd
    assert any(line.startswith("zedmap finished") for line in info)


@qgis
def test_qgis_live_mapping_of_a_folder(qgis_env: dict, sim: dict, tmp_path: Path) -> None:
    """"Live mapping" watches the folder, maps every frame in it, ends after the idle timeout
    and writes the same kind of products as "Reconstruct". With "Map every image as it
    arrives" (live windows) each frame after the first pair is a window of its own."""
    r = sim["results"]
    out = tmp_path / "live"
    res = qgis_json(qgis_run(qgis_env, "zedmap:live", IMAGES=r["IMAGES"], GNSS=r["GNSS_CSV"], CAMERA=r["CAMERA"],
                             WIDTH=512, CRS=OUTPUT_CRS, IDLE_TIMEOUT=4, PAUSE_INTERVALS=3, LIVE_WINDOWS=True,
                             OUTPUT_FOLDER=out))
    results = res["results"]
    dsm, ortho = open_rasters(qgis_env, results["DSM"], results["ORTHO"])
    assert dsm["valid"] and ortho["valid"] and dsm["crs"] == OUTPUT_CRS
    assert Path(results["POINTS"]).is_file() and Path(results["REPORT"]).is_file()
    summary = json.loads((out / "run_summary.json").read_text())
    assert summary["frames_used"] == len(list(Path(r["IMAGES"]).glob("*.JPG"))) == 8
    assert [c["frames"] for c in summary["clusters"]] == [[0, 1]] + [[i] for i in range(2, 8)]
    assert len(summary["depth_maps"]) == 7
    info = res["log"]["info"]
    cmd = next(line for line in info if line.startswith(ZEDMAP + " watch "))
    for part in ("--idle-timeout 4", "--pause-intervals 3", f"--crs {OUTPUT_CRS}", "--width 512", "--live"):
        assert part in cmd
    assert any("preview_dsm.tif" in line for line in info)


@qgis
def test_qgis_dsm_quality_equals_zedmap_evaluate(qgis_env: dict, recon: dict, sim: dict,
                                                tmp_path: Path) -> None:
    dsm = recon["results"]["DSM"]
    truth = sim["results"]["TRUTH_DSM"]
    res = qgis_json(qgis_run(qgis_env, "zedmap:dsmquality", INPUT=dsm, REFERENCE=truth, ALIGN="vertical",
                             WINDOW=5, OUTPUT_HTML=tmp_path / "q.html", OUTPUT_JSON=tmp_path / "q.json"))["results"]
    cli = subprocess.run([ZEDMAP, "evaluate", dsm, "--reference", truth, "--align", "vertical", "--window", "5",
                          "--json"], capture_output=True, text=True, check=True, timeout=600)
    want = json.loads(cli.stdout)
    q, ref = want["quality"], want["reference"]
    assert q["window"] == 5
    expected = {"COVERAGE": q["coverage"], "STD": q["std"], "NMAD": q["nmad"],
                "MEAN_LOCAL_STD": q["mean_local_std"], "N_VALID": q["n_valid"], "MEDIAN": q["median"],
                "RMSE": ref["aligned"]["rmse"], "NMAD_REFERENCE": ref["aligned"]["nmad"],
                "RMSE_RAW": ref["raw"]["rmse"], "COMPLETENESS": ref["completeness"],
                "OFFSET_DZ": ref["offset"]["dz"]}
    for key, value in expected.items():
        assert res[key] == pytest.approx(value, rel=1e-12, abs=1e-12), key
    assert json.loads((tmp_path / "q.json").read_text())["quality"] == pytest.approx(q)
    page = (tmp_path / "q.html").read_text()
    assert f"{100 * q['coverage']:.2f} %" in page and f"{ref['aligned']['rmse']:.3f} m" in page

    # without a reference: the same Eq. 5-7 numbers, the reference outputs empty
    res = qgis_json(qgis_run(qgis_env, "zedmap:dsmquality", INPUT=dsm, WINDOW=5,
                             OUTPUT_HTML=tmp_path / "q5.html", OUTPUT_JSON=tmp_path / "q5.json"))["results"]
    for key in ("COVERAGE", "STD", "NMAD", "MEAN_LOCAL_STD", "N_VALID", "MEDIAN"):
        assert res[key] == pytest.approx(expected[key], rel=1e-12, abs=1e-12), key
    assert res["RMSE"] is None and res["COMPLETENESS"] is None and res["NMAD_REFERENCE"] is None


@qgis
def test_qgis_marker_errors_equal_zedmap_evaluate(qgis_env: dict, recon: dict, sim: dict, tmp_path: Path) -> None:
    run_dir = recon["results"]["OUTPUT_FOLDER"]
    gcp = sim["results"]["GCP_LIST"]
    res = qgis_json(qgis_run(qgis_env, "zedmap:markererrors", GCP_LIST=gcp, RUN=run_dir,
                             OUTPUT_HTML=tmp_path / "m.html", OUTPUT_JSON=tmp_path / "m.json"))["results"]
    cli = subprocess.run([ZEDMAP, "evaluate", str(Path(run_dir) / "dsm.tif"), "--markers", gcp, "--run", run_dir,
                          "--json"], capture_output=True, text=True, check=True, timeout=600)
    m = json.loads(cli.stdout)["markers"]
    s = m["separations"]
    for key, value in (("MEAN_ERR_XY", s["mean_err_xy"]), ("MEAN_ERR_Z", s["mean_err_z"]),
                       ("MEAN_REL_XY", s["mean_rel_xy"]), ("MEAN_REL_Z", s["mean_rel_z"]),
                       ("N_PAIRS", s["n_pairs"]), ("N_MEASURED", m["n_measured"])):
        assert res[key] == pytest.approx(value, rel=1e-12), key
    assert s["n_pairs"] >= 1
    page = (tmp_path / "m.html").read_text()
    assert page.count("<tr>") >= s["n_pairs"] + 1
    first = s["pairs"][0]
    assert f"<td>{first['a']}</td><td>{first['b']}</td>" in page


@qgis
def test_qgis_empty_folder_surfaces_the_cli_error(qgis_env: dict, tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    proc = qgis_run(qgis_env, "zedmap:reconstruct", IMAGES=empty, OUTPUT_FOLDER=tmp_path / "out", timeout=300)
    assert proc.returncode != 0
    text = proc.stdout + proc.stderr
    errors = [line for line in text.splitlines() if "zedmap: error:" in line]
    assert errors, text
    assert "image folder is empty" in errors[0]
    assert "Traceback" not in text


CANCEL_DRIVER = textwrap.dedent(
    """
    import json, os, sys, threading, time
    from qgis.core import (QgsApplication, QgsProcessingContext, QgsProcessingFeedback)

    plugins_dir, images, out = sys.argv[1:4]
    app = QgsApplication([], False)
    app.initQgis()
    sys.path.insert(0, plugins_dir)
    from zedmap_qgis.provider import ZedmapProvider

    provider = ZedmapProvider()
    QgsApplication.processingRegistry().addProvider(provider)
    alg = QgsApplication.processingRegistry().createAlgorithmById("zedmap:reconstruct")
    feedback = QgsProcessingFeedback()
    context = QgsProcessingContext()
    state = {}

    def processes():
        found = []
        for entry in os.listdir("/proc"):
            if not entry.isdigit():
                continue
            try:
                with open(f"/proc/{entry}/cmdline", "rb") as fh:
                    cmd = fh.read().decode(errors="replace").split("\\0")
                with open(f"/proc/{entry}/stat") as fh:
                    fields = fh.read().rsplit(") ", 1)[1].split()
            except OSError:
                continue
            if fields[0] != "Z" and out in cmd and int(entry) != os.getpid():
                found.append({"pid": int(entry), "pgid": int(fields[2]), "cmd": " ".join(cmd[:3])})
        return found

    def watch():
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            running = processes()
            if running:
                state["running"] = running
                time.sleep(3.0)  # well into the pipeline
                state["before_cancel"] = processes()
                state["t_cancel"] = time.monotonic()
                feedback.cancel()
                return
            time.sleep(0.05)

    threading.Thread(target=watch, daemon=True).start()
    t0 = time.monotonic()
    params = {"IMAGES": images, "OUTPUT_FOLDER": out, "WIDTH": 512}
    results, ok = alg.run(params, context, feedback)
    t_end = time.monotonic()
    time.sleep(0.5)
    groups = {p["pgid"] for p in state.get("running", [])}
    leftover = processes()
    in_groups = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as fh:
                    fields = fh.read().rsplit(") ", 1)[1].split()
            except OSError:
                continue
            if int(fields[2]) in groups and fields[0] != "Z":
                in_groups.append(int(entry))
    print(json.dumps({"ok": ok, "running": state.get("running"), "before_cancel": state.get("before_cancel"),
                      "seconds_after_cancel": t_end - state.get("t_cancel", t_end), "seconds": t_end - t0,
                      "leftover": leftover, "in_groups": in_groups, "canceled": feedback.isCanceled(),
                      "my_pgid": os.getpgid(0)}), flush=True)
    del alg
    QgsApplication.processingRegistry().removeProvider(provider)
    app.exitQgis()
    """
)


@qgis
def test_qgis_cancel_leaves_no_process(qgis_env: dict, sim: dict, tmp_path: Path) -> None:
    driver = tmp_path / "cancel_driver.py"
    driver.write_text(CANCEL_DRIVER)
    out = str(tmp_path / "canceled_run")
    proc = subprocess.run([SYSTEM_PYTHON, str(driver), str(qgis_env["plugins"]), sim["results"]["IMAGES"], out],
                          capture_output=True, text=True, env=qgis_env["env"], timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["running"], res  # zedmap was running when Cancel was pressed
    assert res["before_cancel"], res  # ... and still running 3 s later
    zedmap_groups = {p["pgid"] for p in res["running"]}
    assert res["my_pgid"] not in zedmap_groups  # its own process group
    assert {p["pid"] for p in res["running"]} & zedmap_groups  # led by the zedmap process
    assert res["canceled"] and res["ok"] is False
    assert res["seconds_after_cancel"] < 15, res
    assert res["leftover"] == [] and res["in_groups"] == [], res


GUI_DRIVER = """
import json, os, sys
sys.path.insert(0, "/usr/share/qgis/python/plugins")
from qgis.core import (QgsApplication, QgsProcessingContext, QgsProcessingException, QgsProcessingFeedback,
                       QgsProject)

FAKE = '''
import json, sys, time
if sys.argv[1] == "fail":
    print("zedmap: error: empty: image folder is empty", file=sys.stderr)
    sys.exit(2)
for pct, stage in ((10, "frames"), (20, "frames"), (0, "clusters"), (30, "frames"), (60, "frames")):
    print(json.dumps({"progress": pct, "stage": stage, "message": "m"}), file=sys.stderr, flush=True)
    time.sleep(0.02)
print("a warning: careful", file=sys.stderr, flush=True)
print(json.dumps({"progress": 100.0, "stage": "frames", "message": "done"}), file=sys.stderr, flush=True)
print("result line")
'''

plugins_dir, flight = sys.argv[1:3]
app = QgsApplication([], False)
app.initQgis()
from processing.core.Processing import Processing
Processing.initialize()
from processing.core.ProcessingConfig import ProcessingConfig
import qgis.utils

qgis.utils.plugin_paths.insert(0, plugins_dir)
sys.path.insert(0, plugins_dir)
out = {"loaded": qgis.utils.loadPlugin("zedmap_qgis"), "started": qgis.utils.startPlugin("zedmap_qgis")}
reg = QgsApplication.processingRegistry()
provider = reg.providerById("zedmap")
out["algorithms"] = sorted(a.id() for a in provider.algorithms()) if provider else []
out["setting_registered"] = "ZEDMAP_EXECUTABLE" in ProcessingConfig.settings
exe = os.environ.pop("ZEDMAP_EXECUTABLE")
ProcessingConfig.setSettingValue("ZEDMAP_EXECUTABLE", exe)
from zedmap_qgis import cli
out["executable"] = list(cli.executable())
context = QgsProcessingContext()
context.setProject(QgsProject.instance())
feedback = QgsProcessingFeedback()
bar = []
feedback.progressChanged.connect(bar.append)
alg = reg.createAlgorithmById("zedmap:simulate")
params = {"OUTPUT": flight, "FRAMES": 3, "STRIPS": 1, "WIDTH": 160, "HEIGHT": 120, "SEED": 2}
results, ok = alg.run(params, context, feedback)
out["ok"] = ok
out["progress"] = bar
out["to_load"] = sorted(context.layersToLoadOnCompletion().keys())
from processing.gui.Postprocessing import handleAlgorithmResults
out["handled"] = handleAlgorithmResults(alg, context, feedback, False, params)
out["layers"] = sorted((lay.name(), lay.isValid(), lay.crs().authid(), lay.source())
                       for lay in QgsProject.instance().mapLayers().values())
# the feedback bridge, with a scripted zedmap
fake = os.path.join(os.path.dirname(flight), "fake_zedmap.py")
with open(fake, "w") as fh:
    fh.write(FAKE)
fb = QgsProcessingFeedback()
bar2 = []
fb.progressChanged.connect(bar2.append)
cli.run([sys.executable, fake, "ok"], fb)
out["bridge_progress"] = bar2
out["bridge_log"] = fb.textLog()
try:
    cli.run([sys.executable, fake, "fail"], QgsProcessingFeedback())
    out["bridge_error"] = None
except QgsProcessingException as exc:
    out["bridge_error"] = str(exc)
ProcessingConfig.setSettingValue("ZEDMAP_EXECUTABLE", "")
os.environ["ZEDMAP_EXECUTABLE"] = exe
out["executable_after_reset"] = list(cli.executable())
del alg
qgis.utils.unloadPlugin("zedmap_qgis")
out["provider_after_unload"] = reg.providerById("zedmap") is not None
out["setting_after_unload"] = "ZEDMAP_EXECUTABLE" in ProcessingConfig.settings
print(json.dumps(out), flush=True)
QgsProject.instance().clear()
app.exitQgis()
"""


@qgis
def test_qgis_gui_path(qgis_env: dict, tmp_path: Path) -> None:
    """As in the desktop: qgis.utils starts the plugin (initGui), the executable comes from the provider's
    Processing setting, and Processing's result handler adds the output rasters to the project."""
    driver = tmp_path / "gui_driver.py"
    driver.write_text(GUI_DRIVER)
    proc = subprocess.run([SYSTEM_PYTHON, str(driver), str(qgis_env["plugins"]), str(tmp_path / "flight")],
                          capture_output=True, text=True, env=qgis_env["env"], timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["loaded"] and res["started"] and res["algorithms"] == sorted(ALGORITHMS)
    assert res["setting_registered"]
    assert res["executable"] == [ZEDMAP, "provider setting"]
    assert res["executable_after_reset"] == [ZEDMAP, "environment variable ZEDMAP_EXECUTABLE"]
    assert res["ok"]
    assert res["progress"] and res["progress"][-1] == 100.0 and res["progress"] == sorted(res["progress"])
    # the feedback bridge with a scripted CLI: progress lines move the bar (never back, also when a
    # sub-task starts at 0), the command line and the other lines reach the log, the error line is the
    # exception
    assert res["bridge_progress"] == [10.0, 20.0, 30.0, 60.0, 100.0]
    log = res["bridge_log"]
    assert "fake_zedmap.py ok" in log and "a warning: careful" in log and "zedmap: stage frames" in log
    assert res["bridge_error"] == "zedmap: error: empty: image folder is empty"
    truth = tmp_path / "flight" / "truth"
    assert res["to_load"] == [str(truth / "dsm.tif"), str(truth / "ortho.tif")]
    assert res["handled"]
    assert res["layers"] == [["ZeD-MAP truth DSM", True, "EPSG:32633", str(truth / "dsm.tif")],
                             ["ZeD-MAP truth ortho", True, "EPSG:32633", str(truth / "ortho.tif")]]
    assert not res["provider_after_unload"] and not res["setting_after_unload"]
