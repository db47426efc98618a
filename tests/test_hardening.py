"""Hostile and careless input, as the hardening issue tried it: every case ends in one
line ``twin: error: ...`` and a non-zero exit, nothing else on stderr (C libraries'
noise included), no traceback, and nothing outside the run folder touched."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from twin.cli import main

from .conftest import data_path

CALIB = "camera: {fx: 50.0, fy: 48.0, cx: 31.5, cy: 17.0, width: 64, height: 36}\nmounting: {height: 1.5, pitch: 0.05}\n"
RUN_FILES = ("--stages", "detect,lift,track")


def _images(folder: Path, n: int = 4, size=(36, 64)) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(1)
    for i in range(n):
        cv2.imwrite(str(folder / f"{i:06d}.png"), rng.integers(0, 255, (*size, 3), dtype=np.uint8))
    return folder


def _calib(path: Path, text: str = CALIB) -> Path:
    path.write_text(text)
    return path


def _one_line_error(capfd, argv: list, needle: str) -> str:
    code = main([str(a) for a in argv])
    err = capfd.readouterr().err
    lines = err.strip().splitlines()
    assert code != 0, err
    assert len(lines) == 1 and lines[0].startswith("twin: error:"), err
    assert needle.lower() in lines[0].lower(), lines[0]
    return lines[0]


def _kitti_calib(path: Path, p3: str) -> Path:
    p2 = "718.856 0 607.1928 45.38225 0 718.856 185.2157 -0.1130887 0 0 1 0.003779761"
    path.write_text(f"P0: {p2}\nP1: {p2}\nP2: {p2}\nP3: {p3}\n")
    return path


CALIB_CASES = {
    "nan fx": (CALIB.replace("fx: 50.0", "fx: .nan"), "finite"),
    "inf cx": (CALIB.replace("cx: 31.5", "cx: .inf"), "finite"),
    "negative focal": (CALIB.replace("fy: 48.0", "fy: -48.0"), "positive"),
    "nan mounting height": (CALIB.replace("height: 1.5", "height: .nan"), "non-finite"),
    "nan baseline": (CALIB + "stereo: {baseline: .nan}\n", "baseline"),
    "negative baseline": (CALIB + "stereo: {baseline: -0.5}\n", "baseline"),
    "nested yaml": ("camera: " + "[" * 3000 + "]" * 3000 + "\n", "malformed"),
}


@pytest.mark.parametrize("case", sorted(CALIB_CASES))
def test_bad_calibration(case, tmp_path, capfd):
    text, needle = CALIB_CASES[case]
    _one_line_error(capfd, ["run", _images(tmp_path / "imgs"), "--calib", _calib(tmp_path / "c.yaml", text),
                            "--out", tmp_path / "o", *RUN_FILES], needle)
    assert not (tmp_path / "o" / "frames").exists()


@pytest.mark.parametrize("p3,needle", [
    ("718.856 0 607.1928", "has 3 numbers"),
    ("nan 0 607.1928 -339.1 0 718.856 185.2157 0 0 0 1 0", "finite"),
])
def test_bad_kitti_calibration(p3, needle, tmp_path, capfd):
    _one_line_error(capfd, ["run", _images(tmp_path / "imgs"), "--calib", _kitti_calib(tmp_path / "calib.txt", p3),
                            "--out", tmp_path / "o"], needle)


def test_kitti_calibration_negative_focal_and_binary(tmp_path, capfd):
    imgs = _images(tmp_path / "imgs")
    neg = tmp_path / "neg.txt"
    neg.write_text("P2: -718.856 0 607.1928 0 0 718.856 185.2157 0 0 0 1 0\n")
    _one_line_error(capfd, ["run", imgs, "--calib", neg, "--out", tmp_path / "o"], "positive")
    binary = tmp_path / "bin.txt"
    binary.write_bytes(bytes(range(256)) * 4)
    _one_line_error(capfd, ["run", imgs, "--calib", binary, "--out", tmp_path / "o"], "not a text")


@pytest.mark.parametrize("argv,needle", [
    (["--limit", "-1"], "--limit"),
    (["--stages", ""], "names no stage"),
    (["--stages", " , "], "names no stage"),
    (["--kind", "synthetic"], "synthetic"),
])
def test_bad_run_options(argv, needle, tmp_path, capfd):
    _one_line_error(capfd, ["run", _images(tmp_path / "imgs"), "--calib", _calib(tmp_path / "c.yaml"),
                            "--out", tmp_path / "o", *argv], needle)


def test_out_places_that_cannot_be_written(tmp_path, capfd):
    imgs, cal = _images(tmp_path / "imgs"), _calib(tmp_path / "c.yaml")
    afile = tmp_path / "afile"
    afile.write_text("x")
    _one_line_error(capfd, ["run", imgs, "--calib", cal, "--out", afile, *RUN_FILES], "not a folder")
    _one_line_error(capfd, ["run", imgs, "--calib", cal, "--out", afile / "under", *RUN_FILES], "not a directory")
    _one_line_error(capfd, ["run", imgs, "--calib", cal, "--out", "/proc/twin-run", *RUN_FILES], "/proc/twin-run")
    _one_line_error(capfd, ["synth", "--out", afile, "--frames", "2", "--quiet"], "exists")
    assert afile.read_text() == "x"


def test_out_holding_the_source_is_refused_and_force_deletes_nothing(tmp_path, capfd):
    ds = tmp_path / "ds"
    imgs = _images(ds / "images")
    cal = _calib(tmp_path / "c.yaml")
    # a twin run of another configuration already in ds: --force would once delete ds/images
    (ds / "run.json").write_text(json.dumps({"config_hash": "old"}))
    for out in (ds, imgs):
        _one_line_error(capfd, ["run", imgs, "--calib", cal, "--out", out, "--force", *RUN_FILES], "holds the source")
    assert sorted(p.name for p in imgs.iterdir()) == [f"{i:06d}.png" for i in range(4)]


def _boxes(tmp_path: Path, n: int = 4) -> str:
    p = tmp_path / "boxes.jsonl"
    p.write_text("".join(json.dumps({"frame": i, "cls": "car", "score": 0.9, "box": [10, 10, 30, 30]}) + "\n"
                         for i in range(n)))
    return f"detect.boxes={p}"


def test_bad_frames_mid_sequence(tmp_path, capfd):
    cal = _calib(tmp_path / "c.yaml")
    imgs = _images(tmp_path / "imgs")
    data = (imgs / "000002.png").read_bytes()
    (imgs / "000002.png").write_bytes(data[: len(data) // 2])  # truncated in the middle of the sequence
    base = ["run", imgs, "--calib", cal, "--out", tmp_path / "o", "--stages", "lanes"]
    line = _one_line_error(capfd, [*base, "--quiet"], "000002.png")
    assert "libpng" in line or "decode" in line
    # a frame of another size mid-sequence would put boxes in the wrong pixel scale
    shutil.rmtree(tmp_path / "o")
    imgs2 = _images(tmp_path / "imgs2")
    cv2.imwrite(str(imgs2 / "000003.png"), np.zeros((72, 128, 3), np.uint8))
    base[1] = imgs2
    _one_line_error(capfd, [*base, "--quiet"], "frame 3 is 128x72")


def test_tiny_image(tmp_path, capfd):
    imgs = _images(tmp_path / "imgs", size=(1, 1))
    cal = _calib(tmp_path / "c.yaml", "camera: {fx: 1.0, fy: 1.0, cx: 0.5, cy: 0.5, width: 1, height: 1}\n"
                                      "mounting: {height: 1.5}\n")
    _one_line_error(capfd, ["run", imgs, "--calib", cal, "--out", tmp_path / "o"], "at least 32x32")


def test_flow_samples_more_points_than_remap_takes():
    from twin.flowfield import sample_flow

    flow = np.random.default_rng(0).random((40, 50, 2)).astype(np.float32)
    uv = np.random.default_rng(1).random((70001, 2)) * [99, 79]  # an 8000x6000 frame's worth
    got = sample_flow(flow, uv, 0.5)
    x = ((uv[:, 0] + 0.5) * 0.5 - 0.5).astype(np.float32)
    y = ((uv[:, 1] + 0.5) * 0.5 - 0.5).astype(np.float32)
    want = np.concatenate([cv2.remap(flow, x[i:i + 20000, None], y[i:i + 20000, None], cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE).reshape(-1, 2) for i in range(0, len(x), 20000)])
    assert got.shape == (70001, 2) and np.array_equal(got, want)


def _odometry(tmp_path: Path) -> Path:
    src = data_path("kitti-odometry", "sequences", "02")
    root = tmp_path / "odo"
    seq = root / "sequences" / "02"
    for d in ("image_2", "image_3"):
        (seq / d).mkdir(parents=True)
        for p in sorted((src / d).iterdir())[:3]:
            (seq / d / p.name).symlink_to(p)
    shutil.copy(src / "calib.txt", seq / "calib.txt")
    shutil.copy(src / "times.txt", seq / "times.txt")
    (root / "poses").mkdir()
    shutil.copy(src.parent.parent / "poses" / "02.txt", root / "poses" / "02.txt")
    return seq


def test_bad_odometry_layout(tmp_path, capfd):
    seq = _odometry(tmp_path)
    (seq / "times.txt").write_text("0.0\n0.1\n")
    _one_line_error(capfd, ["run", seq, "--out", tmp_path / "o"], "times.txt: 2 times")
    shutil.copy(data_path("kitti-odometry", "sequences", "02", "times.txt"), seq / "times.txt")
    poses = tmp_path / "odo" / "poses" / "02.txt"
    poses.write_text("1 0 0\n0 1 0\n0 0 1\n")
    _one_line_error(capfd, ["run", seq, "--out", tmp_path / "o"], "expected 12 numbers")


@pytest.mark.parametrize("what", ["synth.json", "truth"])
def test_bad_synthetic_folder(what, tmp_path, capfd):
    data = tmp_path / "s"
    assert main(["synth", "--out", str(data), "--frames", "2", "--quiet"]) == 0
    capfd.readouterr()
    if what == "synth.json":
        (data / "synth.json").write_text("{not json")
    else:
        next((data / "truth").glob("*.json")).write_text("[1, 2")
    _one_line_error(capfd, ["run", data, "--out", tmp_path / "o"], "does not read as a 'synthetic' source")


def test_validate_frame_file_is_a_folder_and_bad_values(tmp_path, capfd):
    run = tmp_path / "run"
    (run / "frames" / "000000.json").mkdir(parents=True)
    code = main(["validate", str(run)])
    err = capfd.readouterr().err
    assert code == 1 and "cannot be read" in err and "Traceback" not in err
    good = {"index": 0, "timestamp": 0.0, "camera": {"intrinsics": {"fx": 1, "fy": 1, "cx": 0, "cy": 0, "width": 2,
                                                                    "height": 2},
                                                     "T_ego_cam": np.eye(4).tolist()}}
    bad = {"nan": '{"fx": NaN', "negative focal": '{"fx": -1', "../ image": None}
    for name, broken in bad.items():
        shutil.rmtree(run / "frames")
        (run / "frames").mkdir()
        text = json.dumps(good | ({"image": "../../secret.png"} if broken is None else {}))
        if broken:
            text = text.replace('{"fx": 1', broken)
        (run / "frames" / "000000.json").write_text(text)
        assert main(["validate", str(run)]) == 1, name
        assert "schema error" in capfd.readouterr().err, name


def test_eval_lights_does_not_ignore_its_folder(capfd):
    _one_line_error(capfd, ["eval", "lights", "/nonexistent"], "takes no DATA_DIR")


def test_second_run_on_the_same_folder_is_refused(tmp_path, capfd):
    from twin.runner import RunLock

    out = tmp_path / "o"
    out.mkdir()
    held = RunLock(out)  # as a first run holds it
    try:
        _one_line_error(capfd, ["run", _images(tmp_path / "imgs"), "--calib", _calib(tmp_path / "c.yaml"),
                                "--out", out, "--stages", "lanes", "--quiet"], "in use by another twin run (pid")
    finally:
        held.release()
    assert main(["run", str(tmp_path / "imgs"), "--calib", str(tmp_path / "c.yaml"), "--out", str(out),
                 "--stages", "lanes", "--quiet"]) == 0  # free again once the holder is gone


def test_changed_source_image_and_lost_side_file_are_made_again(tmp_path, capfd):
    cal = _calib(tmp_path / "c.yaml")
    imgs = _images(tmp_path / "imgs")
    out = tmp_path / "o"
    argv = ["run", imgs, "--calib", cal, "--out", out, "--stages", "lanes", "--quiet"]
    assert main([str(a) for a in argv]) == 0
    before = (out / "frames" / "000002.json").read_bytes()
    cv2.imwrite(str(imgs / "000002.png"), np.full((36, 64, 3), 200, np.uint8))  # edited in place
    assert main([str(a) for a in argv]) == 0
    assert "input of frame 2 differs" in capfd.readouterr().err
    st = (imgs / "000002.png").stat()
    assert json.loads((out / "inputs" / "000002.json").read_text()) == [["000002.png", st.st_size, st.st_mtime_ns]]
    assert (out / "frames" / "000002.json").read_bytes() == before  # nothing to see in either image: same scene


def test_lost_point_cloud_is_made_again(tmp_path):
    seq = _odometry(tmp_path)
    out = tmp_path / "o"
    argv = ["run", str(seq), "--out", str(out), "--stages", "stereo", "--quiet"]
    assert main(argv) == 0
    ply = out / "files" / "stereo" / "points" / "000001.ply"
    data = ply.read_bytes()
    ply.unlink()
    assert main(argv) == 0
    assert ply.read_bytes() == data


def test_run_files_follow_the_umask(tmp_path):
    import os

    cal = _calib(tmp_path / "c.yaml")
    res = subprocess.run([sys.executable, "-m", "twin", "run", str(_images(tmp_path / "imgs")), "--calib", str(cal),
                          "--out", str(tmp_path / "o"), "--stages", "lanes", "--quiet"],
                         capture_output=True, text=True, timeout=120, preexec_fn=lambda: os.umask(0o027))
    assert res.returncode == 0, res.stderr
    for f in ("frames/000000.json", "run.json", "stages/lanes/000000.json"):
        assert (tmp_path / "o" / f).stat().st_mode & 0o777 == 0o640, f


def test_broken_video_is_one_line_with_ffmpegs_words(tmp_path, capfd):
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(np.random.default_rng(0).integers(0, 255, 5000, dtype=np.uint8).tobytes())
    line = _one_line_error(capfd, ["run", bad, "--calib", _calib(tmp_path / "c.yaml"), "--out", tmp_path / "o"],
                           "cannot read video")
    assert "moov atom" in line or line.endswith("bad.mp4")


@pytest.mark.parametrize("text", ["{not json", "[1, 2]"])
def test_malformed_provenance_names_its_file(text, tmp_path):
    from twin.stages.detectors.nanodet import DEFAULT_MODEL, open_checked

    model = tmp_path / "m.onnx"
    model.write_bytes(Path(DEFAULT_MODEL).read_bytes()[:100])
    (tmp_path / "m.json").write_text(text)
    with pytest.raises(ValueError, match=r"m\.json"):
        open_checked(model)


def test_full_disk_is_one_line(tmp_path):
    """A run on a 300 KB file system: one line, exit 1, and what was written stays whole."""
    if shutil.which("unshare") is None:
        pytest.skip("unshare (util-linux) is not installed")
    imgs, cal = _images(tmp_path / "imgs", n=6, size=(360, 640)), _calib(tmp_path / "c.yaml", CALIB.replace(
        "width: 64, height: 36", "width: 640, height: 360"))
    disk = tmp_path / "disk"
    disk.mkdir()
    script = (f"mount -t tmpfs -o size=300k tmpfs {disk} || exit 77; "
              f"{sys.executable} -m twin run {imgs} --calib {cal} --out {disk}/o --stages lanes --debug --quiet; "
              f"echo rc=$?; {sys.executable} -c 'import json; json.load(open(\"{disk}/o/run.json\"))' && echo run.json whole")
    res = subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True, text=True, timeout=300)
    if res.returncode == 77 or "Operation not permitted" in res.stderr:
        pytest.skip(f"cannot mount a small file system here: {res.stderr.strip()[:200]}")
    lines = res.stderr.strip().splitlines()
    assert "rc=1" in res.stdout and len(lines) == 1 and "No space left on device" in lines[0], res.stderr
    assert "Traceback" not in res.stderr and "run.json whole" in res.stdout, res.stdout


def test_calibration_at_another_resolution_is_scaled_or_refused(tmp_path, capfd):
    cal = _calib(tmp_path / "c.yaml", CALIB.replace("width: 64, height: 36", "width: 128, height: 72")
                 .replace("fx: 50.0, fy: 48.0, cx: 31.5, cy: 17.0", "fx: 100.0, fy: 96.0, cx: 63.5, cy: 35.5"))
    out = tmp_path / "o"
    assert main(["run", str(_images(tmp_path / "imgs")), "--calib", str(cal), "--out", str(out), "--stages", "lanes",
                 "--quiet"]) == 0
    assert "scaled by 0.5" in capfd.readouterr().err
    k = json.loads((out / "frames" / "000000.json").read_text())["camera"]["intrinsics"]
    assert (k["width"], k["height"], k["fx"], k["fy"]) == (64, 36, 50.0, 48.0) and abs(k["cx"] - 31.5) < 1e-9
    _one_line_error(capfd, ["run", _images(tmp_path / "wide", size=(40, 64)), "--calib", cal, "--out",
                            tmp_path / "o2", "--stages", "lanes"], "another aspect ratio")


@pytest.mark.parametrize("fps", ["0", "-5", "nan"])
def test_bad_fps(fps, tmp_path, capfd):
    _one_line_error(capfd, ["run", _images(tmp_path / "imgs"), "--calib", _calib(tmp_path / "c.yaml"),
                            "--out", tmp_path / "o", "--fps", fps], "--fps")


def test_folder_without_times_says_so_and_records_the_rate(tmp_path, capfd):
    out = tmp_path / "o"
    argv = ["run", str(_images(tmp_path / "imgs")), "--calib", str(_calib(tmp_path / "c.yaml")), "--out", str(out),
            "--stages", "lanes", "--quiet"]
    assert main(argv) == 0
    assert "has no frame times: the run assumed 10 fps" in capfd.readouterr().err
    source = json.loads((out / "run.json").read_text())["config"]["source"]
    assert (source["timing"], source["fps"]) == ("assumed", 10.0)
    assert main(argv[:-1] + ["--fps", "36", "--force", "--quiet"]) == 0
    assert "assuming" not in capfd.readouterr().err
    frame = json.loads((out / "frames" / "000001.json").read_text())
    assert abs(frame["timestamp"] - 1 / 36) < 1e-12


def test_times_going_backwards(tmp_path, capfd):
    seq = _odometry(tmp_path)
    (seq / "times.txt").write_text("0.0\n0.2\n0.1\n")
    _one_line_error(capfd, ["run", seq, "--out", tmp_path / "o"], "do not increase at frame 2")
