from pathlib import Path

import cv2
import numpy as np
import pytest

from twin.errors import InputError
from twin.sources import detect_kind, open_source

from .conftest import data_path


def test_image_folder(image_folder, calib_file):
    src = open_source(image_folder, calib_file)
    assert src.kind == "images" and len(src) == 5
    f = src.frame(2)
    assert f.image.shape == (36, 64, 3)
    assert f.right is None
    assert f.timestamp == pytest.approx(0.2)


def test_video(tmp_path, calib_file):
    path = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 36))
    for i in range(6):
        w.write(np.full((36, 64, 3), i * 40, np.uint8))
    w.release()
    src = open_source(path, calib_file)
    assert src.kind == "video" and len(src) == 6
    assert abs(int(src.frame(3).image.mean()) - 120) < 8
    assert abs(int(src.frame(1).image.mean()) - 40) < 8  # seeks back
    assert src.timing == "container" and src.frame(3).timestamp == pytest.approx(0.3)  # the container's times


def test_video_times_from_the_container_per_frame(tmp_path, calib_file, monkeypatch):
    """Each frame's time is the container's (a variable rate shows); times that go
    backwards are one clear error."""
    import twin.sources as sources

    path = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 36))
    for i in range(4):
        w.write(np.full((36, 64, 3), i * 40, np.uint8))
    w.release()
    assert sources.frame_times(path) == pytest.approx([0.0, 0.1, 0.2, 0.3])
    monkeypatch.setattr(sources, "frame_times", lambda p: [0.0, 0.1, 0.25, 0.3])
    assert open_source(path, calib_file).frame(2).timestamp == pytest.approx(0.25)
    monkeypatch.setattr(sources, "frame_times", lambda p: [0.0, 0.1, 0.05, 0.3])
    with pytest.raises(InputError, match="do not increase at frame 2"):
        open_source(path, calib_file)


def test_stereo_folders(tmp_path, calib_file):
    for side in ("left", "right"):
        (tmp_path / "s" / side).mkdir(parents=True)
        for i in range(3):
            cv2.imwrite(str(tmp_path / "s" / side / f"{i:06d}.png"), np.zeros((36, 64, 3), np.uint8))
    src = open_source(tmp_path / "s", calib_file)
    assert src.kind == "stereo" and src.frame(1).right.shape == (36, 64, 3)


@pytest.mark.parametrize("case,needle", [
    ("missing", "no such file"),
    ("empty", "empty"),
    ("not_images", "none is an image"),
    ("not_video", "not a video"),
    ("bad_image", "cannot decode"),
    ("truncated_video", "cannot read video"),
    ("no_calib", "pass --calib"),
    ("size_mismatch", "right images"),
    ("calib_size", "calibration is for"),
])
def test_bad_inputs(tmp_path, calib_file, case, needle):
    calib = calib_file
    path = tmp_path / case
    if case == "empty":
        path.mkdir()
    elif case == "not_images":
        path.mkdir()
        (path / "notes.txt").write_text("hello")
    elif case == "not_video":
        path = tmp_path / "notes.txt"
        path.write_text("hello")
    elif case == "bad_image":
        path.mkdir()
        (path / "000000.png").write_bytes(b"\x89PNG not really")
    elif case == "truncated_video":
        path = tmp_path / "cut.mp4"
        path.write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"\x00" * 100)
    elif case == "no_calib":
        path.mkdir()
        cv2.imwrite(str(path / "a.png"), np.zeros((36, 64, 3), np.uint8))
        calib = None
    elif case == "size_mismatch":
        for side, w in (("left", 64), ("right", 60)):
            (path / side).mkdir(parents=True)
            cv2.imwrite(str(path / side / "000000.png"), np.zeros((36, w, 3), np.uint8))
    elif case == "calib_size":
        path.mkdir()
        cv2.imwrite(str(path / "a.png"), np.zeros((40, 80, 3), np.uint8))
    with pytest.raises(InputError, match=needle):
        open_source(path, calib)


def test_kitti_odometry_layout():
    seq = data_path("kitti-odometry", "sequences", "02")
    src = open_source(seq)
    assert src.kind == "kitti-odometry" and len(src) == 10
    assert src.calib.baseline == pytest.approx(0.532, abs=0.002)
    assert src.frame(0).right is not None
    speeds = [e["speed"] for e in src.ego]
    assert 12 < np.median(speeds) < 18  # the README says about 15 m/s


def test_kitti_tracking_layout():
    seq = data_path("kitti-tracking", "training", "image_02", "0001")
    src = open_source(seq)
    assert src.kind == "kitti-tracking" and len(src) == 3
    assert src.frame(1).timestamp == pytest.approx(15 * 0.10361)  # frame 15 at the KITTI frame rate
    assert src.frame(0).ego["source"] == "gps"


def test_kitti_raw_and_object_layouts():
    raw = open_source(data_path("kitti-raw", "2011_09_26", "drive_sfnd_sync"))
    assert raw.kind == "kitti-raw" and len(raw) == 30
    obj = open_source(data_path("kitti-object", "training"))
    assert obj.kind == "kitti-object"
    assert obj.frame(0).calib.camera.intrinsics.fx > 700


def test_detect_kind(tmp_path):
    (tmp_path / "x" / "left").mkdir(parents=True)
    (tmp_path / "x" / "right").mkdir()
    assert detect_kind(tmp_path / "x") == "stereo"
    (tmp_path / "y").mkdir()
    (tmp_path / "y" / "synth.json").write_text("{}")
    assert detect_kind(tmp_path / "y") == "synthetic"
    with pytest.raises(InputError):
        detect_kind(Path(tmp_path / "zz"))
    # a KITTI tracking root holds sequences: the error names one to run
    (tmp_path / "t" / "image_02" / "0003").mkdir(parents=True)
    (tmp_path / "t" / "calib").mkdir()
    with pytest.raises(InputError, match=r"tracking sequences \(1\): run one of them, e.g. .*image_02/0003"):
        detect_kind(tmp_path / "t")
    assert detect_kind(tmp_path / "t" / "image_02" / "0003") == "kitti-tracking"
