"""The command line as a user meets it: one clear line on bad input, no tracebacks."""

import json
import subprocess
import sys

import pytest

from .conftest import data_path


def twin(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "twin", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, timeout=300)


def assert_one_line_error(res, needle):
    assert res.returncode != 0
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("twin: error:") and needle in lines[0], lines[0]
    assert "Traceback" not in res.stderr


@pytest.mark.parametrize("command", ["demo", "run", "synth", "calibrate", "validate", "view", "render", "eval",
                                     "schema", "export"])
def test_every_command_has_help(command):
    res = twin(command, "--help")
    assert res.returncode == 0 and "usage: twin" in res.stdout


def test_bad_inputs_one_line(tmp_path, image_folder, calib_file):
    assert_one_line_error(twin("run", tmp_path / "missing", "--out", tmp_path / "o"), "no such file")
    assert_one_line_error(twin("run", image_folder, "--out", tmp_path / "o"), "pass --calib")
    bad = tmp_path / "bad.yaml"
    bad.write_text("camera: {fx: [")
    assert_one_line_error(twin("run", image_folder, "--calib", bad, "--out", tmp_path / "o"), "malformed")
    assert_one_line_error(twin("run", image_folder, "--calib", calib_file, "--out", tmp_path / "o",
                               "--stages", "nope"), "unknown stage")
    assert_one_line_error(twin("validate", tmp_path), "no frames")
    assert_one_line_error(twin("calibrate", image_folder, "--out", tmp_path / "c.yaml"), "found the 9x6 board in 0")


def test_run_then_validate_and_rerun_keeps_frames(tmp_path, image_folder, calib_file):
    out = tmp_path / "run"
    res = twin("run", image_folder, "--calib", calib_file, "--out", out, "--quiet")
    assert res.returncode == 0, res.stderr
    assert twin("validate", out).returncode == 0
    before = (out / "frames" / "000002.json").read_bytes()
    res = twin("run", image_folder, "--calib", calib_file, "--out", out, "--quiet")
    assert "5 kept" in res.stdout
    assert (out / "frames" / "000002.json").read_bytes() == before
    (out / "frames" / "000002.json").write_text('{"index": 2}')
    res = twin("validate", out)
    assert res.returncode == 1 and "000002.json" in res.stderr


def test_kitti_odometry_run_finds_calibration(tmp_path):
    seq = data_path("kitti-odometry", "sequences", "02")
    out = tmp_path / "odo"
    res = twin("run", seq, "--out", out, "--quiet")
    assert res.returncode == 0, res.stderr
    assert twin("validate", out).stdout.startswith("10 frames valid")
    frame = json.loads((out / "frames" / "000005.json").read_text())
    assert frame["camera"]["baseline"] == pytest.approx(0.532, abs=0.002)
    assert frame["ego"]["source"] == "stereo"  # estimated from the images unless --ego says otherwise
    res = twin("run", seq, "--out", tmp_path / "odo-poses", "--quiet", "--ego", "poses", "--stages", "lift")
    assert res.returncode == 0, res.stderr
    assert json.loads((tmp_path / "odo-poses" / "frames" / "000005.json").read_text())["ego"]["source"] == "poses"
    assert_one_line_error(twin("run", seq, "--out", tmp_path / "odo-gps", "--quiet", "--ego", "gps"),
                          "has poses ego motion, not gps")


def test_calibrate_carnd_chessboards(tmp_path):
    folder = data_path("carnd", "camera_cal")
    res = twin("calibrate", folder, "--board", "9x6", "--out", tmp_path / "c.yaml")
    assert res.returncode == 0, res.stderr
    rms = float(res.stdout.split("RMS reprojection error")[1].split()[0])
    assert rms < 1.5
    assert "fx=" in res.stdout and (tmp_path / "c.yaml").is_file()


def test_calibrate_measures_the_mounting_on_road_frames(tmp_path):
    """``--road``: the camera's pitch to the road from a drive's frames (the road plane's
    homography between frames). The CarND highway video's horizon lies about 35 px below
    the principal point at fy 1154, a camera tilted up by about 0.03 rad."""
    from twin.calib import load

    res = twin("calibrate", data_path("carnd", "camera_cal"), "--board", "9x6", "--out", tmp_path / "c.yaml",
               "--road", data_path("carnd", "videos", "test_video.mp4"), "--height", "1.2")
    assert res.returncode == 0, res.stderr
    cam = load(tmp_path / "c.yaml", 1280, 720).camera
    assert -0.045 < cam.pitch < -0.015 and abs(cam.roll) < 0.01 and cam.height == pytest.approx(1.2)
    assert "median of" in res.stdout
    assert_one_line_error(twin("calibrate", data_path("carnd", "camera_cal"), "--out", tmp_path / "d.yaml",
                               "--road", data_path("carnd", "videos"), "--pitch", "0.1"), "not both")
    # chessboard pictures are no drive: one error line, and no calibration file left behind
    res = twin("calibrate", data_path("carnd", "camera_cal"), "--board", "9x6", "--out", tmp_path / "e.yaml",
               "--road", data_path("carnd", "camera_cal"))
    assert res.returncode != 0 and len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "e.yaml").exists()
