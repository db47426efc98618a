import numpy as np
import pytest

from twin import calib
from twin.errors import InputError

from .conftest import data_path

KITTI_OBJECT = """P0: 7.070493e+02 0 6.040814e+02 0 0 7.070493e+02 1.805066e+02 0 0 0 1 0
P1: 7.070493e+02 0 6.040814e+02 -3.797842e+02 0 7.070493e+02 1.805066e+02 0 0 0 1 0
P2: 7.070493e+02 0 6.040814e+02 4.575831e+01 0 7.070493e+02 1.805066e+02 -3.454157e-01 0 0 1 4.981016e-03
P3: 7.070493e+02 0 6.040814e+02 -3.341081e+02 0 7.070493e+02 1.805066e+02 2.330660e+00 0 0 1 3.201153e-03
R0_rect: 1 0 0 0 1 0 0 0 1
Tr_velo_to_cam: 0 -1 0 0 0 0 -1 0 1 0 0 0
"""


def test_kitti_object_calib(tmp_path):
    p = tmp_path / "000000.txt"
    p.write_text(KITTI_OBJECT)
    c = calib.load(p, 1242, 375)
    k = c.camera.intrinsics
    assert (k.fx, k.cx, k.cy, k.width) == (707.0493, 604.0814, 180.5066, 1242)
    assert c.baseline == pytest.approx((45.75831 + 334.1081) / 707.0493)
    assert c.camera.height == calib.KITTI_CAMERA_HEIGHT


def test_a_kitti_file_made_for_other_frames_is_one_clear_error(tmp_path):
    """A KITTI file (1242x375, which it does not record) given for 1280x960 video: its
    principal point lies far off these frames' centre."""
    p = tmp_path / "000000.txt"
    p.write_text(KITTI_OBJECT)
    with pytest.raises(InputError, match=r"1280x960 frames: it was made for frames of another size"):
        calib.load(p, 1280, 960)


def test_kitti_tracking_and_raw_formats(tmp_path):
    tracking = tmp_path / "0001.txt"
    tracking.write_text(KITTI_OBJECT.replace("P2:", "P2").replace("R0_rect:", "R_rect"))
    assert calib.load(tracking, 1242, 375).baseline > 0.5
    raw = tmp_path / "calib_cam_to_cam.txt"
    raw.write_text("calib_time: 09-Jan-2012 13:57:47\nS_rect_02: 1.242e+03 3.75e+02\n"
                   "P_rect_02: 721.5 0 609.5 44.8 0 721.5 172.8 0.2 0 0 1 0.003\n"
                   "P_rect_03: 721.5 0 609.5 -339.5 0 721.5 172.8 2.2 0 0 1 0.002\n")
    c = calib.load(raw, 1242, 375)
    assert c.camera.intrinsics.fx == 721.5
    assert c.baseline == pytest.approx((44.8 + 339.5) / 721.5)


def test_own_yaml_round_trip(tmp_path, asym_intrinsics):
    from twin.geometry import Camera

    cal = calib.Calibration(Camera.mounted(asym_intrinsics, 1.4, pitch=0.03), baseline=0.3)
    calib.save(cal, tmp_path / "c.yaml")
    calib.save(cal, tmp_path / "c.json")
    for name in ("c.yaml", "c.json"):
        back = calib.load(tmp_path / name)
        np.testing.assert_allclose(back.camera.T_ego_cam, cal.camera.T_ego_cam, atol=1e-12)
        assert back.camera.intrinsics == asym_intrinsics
        assert back.baseline == 0.3


def test_mounting_section(calib_file):
    c = calib.load(calib_file)
    assert c.camera.height == pytest.approx(1.5)
    assert c.camera.pitch == pytest.approx(0.05)
    assert c.baseline is None


@pytest.mark.parametrize("text,needle", [
    ("camera: [1, 2", "malformed"),
    ("nothing: 1", "camera"),
    ("camera: {fx: 1, fy: 1, cx: 0, cy: 0, width: 4, height: 4}", "mounting"),
    ("camera: {fx: -1, fy: 1, cx: 0, cy: 0, width: 4, height: 4}\nmounting: {height: 1}", "focal"),
])
def test_malformed_calibration(tmp_path, text, needle):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(InputError, match=needle):
        calib.load(p)


def test_missing_files(tmp_path):
    with pytest.raises(InputError, match="not found"):
        calib.load(tmp_path / "nope.yaml")
    p = tmp_path / "x.txt"
    p.write_text("P0: 1 2 3\n")
    with pytest.raises(InputError, match="P2"):
        calib.load(p, 10, 10)


def test_real_kitti_odometry_calib():
    p = data_path("kitti-odometry", "sequences", "02", "calib.txt")
    c = calib.load(p, 1241, 376)
    assert c.camera.intrinsics.fx == pytest.approx(718.856)
    assert c.baseline == pytest.approx(0.532, abs=0.002)
