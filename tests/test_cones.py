"""Traffic cones from their paint (stages.cone_proposals) and twin eval roadside."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np

from twin.geometry import Camera, Intrinsics
from twin.objects import Objects
from twin.stages.cone_proposals import find_cones, horizon_row, join_parts
from twin.stages.detect import with_cones

from .conftest import data_path

ORANGE = (30, 90, 235)  # BGR traffic orange


def scene() -> np.ndarray:
    """A grey road under a pale sky, 640x360."""
    img = np.full((360, 640, 3), 110, np.uint8)
    img[:170] = (200, 190, 180)
    rng = np.random.default_rng(0)
    return np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)


def draw_cone(img: np.ndarray, x: int, bottom: int, h: int, band: bool = True) -> None:
    """A cone ``h`` px tall standing at (x, bottom): orange, a white band across its middle."""
    w = h // 2
    pts = np.array([[x - w // 2, bottom], [x + w // 2, bottom], [x + 2, bottom - h], [x - 2, bottom - h]], np.int32)
    cv2.fillPoly(img, [pts], ORANGE)
    if band:
        inside = np.zeros(img.shape[:2], bool)
        inside[bottom - int(0.6 * h):bottom - int(0.45 * h)] = True
        cone = np.zeros(img.shape[:2], np.uint8)
        cv2.fillPoly(cone, [pts], 1)
        img[inside & (cone == 1)] = (245, 245, 245)


def camera() -> Camera:
    return Camera.mounted(Intrinsics(fx=500, fy=500, cx=320, cy=170, width=640, height=360), 1.5)


def test_a_banded_cone_on_the_road_is_found_whole():
    img = scene()
    draw_cone(img, 300, 300, 60)
    boxes, scores = find_cones(img, camera())
    assert len(boxes) == 1 and 0.5 <= scores[0] <= 1.0
    x1, y1, x2, y2 = boxes[0]
    assert abs(y2 - 300) <= 2 and abs((y2 - y1) - 60) <= 3  # both parts of the paint, joined across the band
    assert abs((x1 + x2) / 2 - 300) <= 3


def test_orange_that_is_not_a_cone_is_refused():
    img = scene()
    cv2.rectangle(img, (100, 240), (130, 300), ORANGE, -1)  # an orange plate: it does not narrow
    bricks = np.zeros_like(img)
    bricks[:] = (60, 110, 170)  # a brick-coloured pavement patch with a cone-shaped spot on it
    img[300:360, 380:640] = bricks[300:360, 380:640]
    draw_cone(img, 500, 350, 40, band=False)
    draw_cone(img, 8, 330, 50)  # cut by the image border
    assert len(find_cones(img, camera())[0]) == 0


def test_cones_need_a_cone_height_at_their_ground_range():
    img = scene()
    draw_cone(img, 300, 190, 60)  # 20 px below the horizon: 37 m away, 4.5 m tall
    assert len(find_cones(img, camera())[0]) == 0
    assert len(find_cones(img)[0]) == 1  # without a camera, the paint and shape alone


def test_parts_stacked_in_one_column_join():
    parts = np.array([[10, 10, 6, 8], [8, 22, 10, 12], [40, 22, 10, 12.0]])
    assert sorted(map(sorted, join_parts(parts))) == [[0, 1], [2]]


def test_the_horizon_of_a_camera_looking_back():
    cam = camera()
    assert abs(horizon_row(cam) - cam.horizon_v()) < 1e-6
    back = Camera.mounted(cam.intrinsics, 1.5, 0.05, yaw=np.pi)  # a rear camera pitched down
    assert abs(horizon_row(back) - (170 - 500 * np.tan(0.05))) < 0.5


def test_a_lamp_inside_a_vehicle_box_is_no_cone():
    img = scene()
    draw_cone(img, 300, 300, 60)
    car = Objects.create(np.array([[250, 220, 360, 310.0]]), [0.9], ["car"])
    assert list(with_cones(car, img, camera(), 12).cls) == ["car"]
    far = Objects.create(np.array([[20, 220, 120, 310.0]]), [0.9], ["car"])
    assert list(with_cones(far, img, camera(), 12).cls) == ["car", "cone"]


def test_eval_roadside_on_nuscenes_and_kitti():
    nus = data_path("nuscenes-cones")
    kitti = data_path("kitti-object", "training")
    out = {}
    for name, path in (("nus", nus), ("kitti", kitti)):
        res = subprocess.run([sys.executable, "-m", "twin", "eval", "roadside", str(path), "--quiet"],
                             capture_output=True, text=True, timeout=600)
        assert res.returncode == 0, res.stderr
        out[name] = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["nus"]["cone_gt"] == 3 and out["nus"]["cone_recall"] >= 0.6 and out["nus"]["cone_precision"] >= 0.9
    assert out["kitti"]["cone_fp_per_frame"] <= 0.05  # KITTI's frames hold no cones


def test_eval_roadside_refuses_other_folders(tmp_path):
    res = subprocess.run([sys.executable, "-m", "twin", "eval", "roadside", str(tmp_path)], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode != 0 and "neither a nuScenes" in res.stderr and "Traceback" not in res.stderr
    (tmp_path / "x_mono3d.json").write_text("{}")
    res = subprocess.run([sys.executable, "-m", "twin", "eval", "roadside", str(tmp_path)], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode != 0 and "not a nuScenes mono3d" in res.stderr and "Traceback" not in res.stderr


def test_synthetic_cones_are_drawn_and_listed_and_leave_the_rest_unchanged(tmp_path):
    from twin.synth import synthesize

    plain = synthesize(tmp_path / "plain", frames=2, seed=0, preset="small")
    coned = synthesize(tmp_path / "cones", frames=2, seed=0, preset="small", cones=True)
    truth = json.loads((coned / "truth" / "000000.json").read_text())
    cones = [o for o in truth["objects"] if o["cls"] == "cone"]
    assert len(cones) >= 2 and all(o["motion"] == "parked" and o["subclass"] == "traffic_cone" for o in cones)
    assert all(0.6 < o["size"][2] < 0.8 for o in cones)
    before = json.loads((plain / "truth" / "000000.json").read_text())
    assert [o for o in truth["objects"] if o["cls"] != "cone"] == before["objects"]
    img = cv2.imread(str(coned / "left" / "000000.png"))
    b = cones[0]["box"]
    crop = img[int(b["y1"]):int(b["y2"]) + 1, int(b["x1"]):int(b["x2"]) + 1]
    assert (crop[..., 2].astype(int) - crop[..., 0] > 100).mean() > 0.2  # orange paint where the truth says


def test_eval_roadside_on_a_synthetic_sequence():
    res = subprocess.run([sys.executable, "-m", "twin", "eval", "roadside", "--synth-seed", "0", "--frames", "30",
                          "--quiet"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    m = json.loads(res.stdout.strip().splitlines()[-1])
    assert m["layout"] == "synthetic" and m["cone_gt"] > 20
    assert m["cone_recall"] >= 0.4 and m["cone_precision"] >= 0.9 and m["cone_range_err_median"] < 0.05


def test_a_row_of_overlapping_cones_splits_at_its_tips_and_a_wall_does_not():
    from twin.stages.cone_proposals import split_row

    row = np.zeros((40, 60), bool)
    for cx in (12, 30, 48):  # three cones 40 px tall, bases touching
        for y in range(40):
            half = 2 + int(0.25 * y)
            row[y, max(cx - half, 0):cx + half + 1] = True
    boxes = split_row(row, 10)
    assert len(boxes) == 3 and sorted(round((a + c) / 2) for a, _, c, _ in boxes) == [12, 30, 48]
    wall = np.zeros((40, 60), bool)
    wall[3:, :] = True
    wall[:6, 20:24] = True  # a bump on its top edge
    assert split_row(wall, 10) == []
