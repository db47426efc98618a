"""Pose: MoveNet keypoints on person boxes, lifted onto the person's range; twin eval pose."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from twin.calib import Calibration
from twin.geometry import Camera, Intrinsics
from twin.stage import Context, FrameInput
from twin.stages.detectors.movenet import square_crops
from twin.stages.pose import Pose, PoseConfig, keypoint_rows, lift_keypoints
from twin.vocab import COCO_KEYPOINTS

from .conftest import data_path


def test_square_crops_centre_the_box_at_its_longer_side_times_pad():
    crops = square_crops(np.array([[10, 20, 30, 100.0]]), 1.25)
    assert crops.tolist() == [[-30.0, 10.0, 100.0]]


def test_lift_keypoints_puts_points_back_on_the_upright_plane_through_the_centre():
    cam = Camera.mounted(Intrinsics(fx=700, fy=700, cx=620, cy=190, width=1242, height=375), 1.65, 0.02)
    centre = np.array([12.0, -3.0, 0.9])
    side = np.array([3.0, 12.0, 0.0]) / np.hypot(3, 12)  # in the plane, across the line of sight
    truth = np.array([centre + a * side + [0, 0, z] for a, z in ((0, -0.9), (0.2, 0.7), (-0.25, 0.1))])
    uv, ok = cam.project_ego(truth)
    assert ok.all()
    assert np.allclose(lift_keypoints(cam, uv, centre), truth, atol=1e-6)
    above = lift_keypoints(cam, np.array([[620.0, -5000.0]]), np.array([0.0, 0.0, 0.9]))  # the camera's own spot
    assert np.isnan(above).all()


def test_keypoint_rows_leave_out_the_unsure_and_keep_coco_names():
    kp = np.column_stack((np.arange(17.0), np.arange(17.0) * 2, np.linspace(0, 1, 17)))
    xyz = np.zeros((17, 3))
    xyz[16] = np.nan
    out = keypoint_rows(kp, xyz, 0.5)
    assert [r["name"] for r in out] == list(COCO_KEYPOINTS[8:])
    assert "xyz" in out[0] and "xyz" not in out[-1]  # a point the ray could not place has no xyz


@pytest.fixture(scope="module")
def kitti_person():
    """The KITTI object frame whose labels hold the tallest pedestrian, and its source."""
    root = data_path("kitti-object", "training")
    from twin.sources import open_source

    def tallest(label) -> float:
        rows = [r.split() for r in label.read_text().splitlines()]
        return max((float(r[7]) - float(r[5]) for r in rows if r and r[0] == "Pedestrian"), default=0.0)

    src = open_source(root)
    stems = [p.stem for p in src.left]
    best = max(stems, key=lambda s: tallest(root / "label_2" / f"{s}.txt"))
    return src, stems.index(best)


def test_the_stage_poses_people_with_feet_near_the_road_and_heads_at_standing_height(kitti_person):
    src, i = kitti_person
    frame = src.frame(i)
    image = frame.image
    from twin.stages.detect import Detect
    from twin.stages.lift import Lift

    det = Detect()
    objs = det.process(Context(frame, None, {}))["objects"]
    ctx = Context(frame, None, {"objects": objs})
    for row in Lift().process(ctx)["objects"]:
        objs[row["key"]].update(row)
    ctx = Context(frame, None, {"objects": objs})
    out = Pose().process(ctx)["objects"]
    people = {r["key"]: r for r in out}
    tall = [o for o in ctx.scene["objects"] if o["cls"] == "person" and o["box"]["y2"] - o["box"]["y1"] > 100]
    assert tall and image is not None
    for o in tall:
        kp = {k["name"]: k for k in people[o["key"]]["keypoints"]}
        b = o["box"]
        m = 0.1 * (b["y2"] - b["y1"])  # the stage's margin: a joint further out is a neighbour's
        assert all(b["x1"] - m <= u <= b["x2"] + m and b["y1"] - m <= v <= b["y2"] + m for u, v in
                   (k["uv"] for k in kp.values()))
        ankles = [kp[n]["xyz"][2] for n in ("left_ankle", "right_ankle") if n in kp]
        heads = [kp[n]["xyz"][2] for n in ("nose", "left_eye", "right_eye") if n in kp]
        assert ankles and heads
        assert -0.2 < min(ankles) < 0.45 and 1.3 < max(heads) < 2.1  # the feet on the road, a head at 1.5-1.8 m


def test_the_stage_skips_small_people_and_frames_without_any():
    img = np.full((120, 160, 3), 90, np.uint8)
    frame = FrameInput(0, 0.0, Calibration(Camera.mounted(Intrinsics(100, 100, 80, 60, 160, 120), 1.5)),
                       load_image=lambda: img)
    small = {"key": 0, "cls": "person", "score": 0.9, "box": {"x1": 10, "y1": 10, "x2": 20, "y2": 40}}
    car = {"key": 1, "cls": "car", "score": 0.9, "box": {"x1": 30, "y1": 10, "x2": 150, "y2": 110}}
    stage = Pose(PoseConfig(min_height=48))
    assert stage.process(Context(frame, None, {"objects": [small, car]})) == {}
    assert stage._net is None  # no person to pose: the model is never opened


def test_eval_pose_on_the_labelled_people(tmp_path):
    data = data_path("pose-keypoints")
    res = subprocess.run([sys.executable, "-m", "twin", "eval", "pose", str(data), "--quiet"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    m = json.loads(res.stdout.strip().splitlines()[-1])
    assert m["people"] >= 10 and m["pck_0_5"] >= 0.8  # measured 0.877 over 16 people, 220 keypoints
    assert m["oks_ap"] > 0.5 and m["pck_crowdpose"] is not None


def test_eval_pose_maps_other_keypoint_sets_and_refuses_a_folder_without_labels(tmp_path):
    from twin.eval.pose import match_people, to_coco

    doc = {"images": [{"id": 1, "file_name": "a.jpg"}], "categories": [{"keypoints": ["head", "left_knee"]}],
           "annotations": [{"id": 5, "image_id": 1, "bbox": [0, 0, 10, 20], "keypoints": [1, 2, 2, 3, 4, 1]}]}
    coco = to_coco(doc, ["head", "left_knee"])
    kp = np.array(coco["annotations"][0]["keypoints"]).reshape(17, 3)
    assert kp[COCO_KEYPOINTS.index("left_knee")].tolist() == [3, 4, 1] and kp[:, 2].sum() == 1
    assert coco["annotations"][0]["num_keypoints"] == 1 and coco["annotations"][0]["area"] == 200
    gt = np.array([[0, 0, 10, 20], [50, 0, 60, 20.0]])
    assert match_people(gt, np.array([[51, 0, 61, 20], [0, 1, 10, 21.0], [0, 0, 9, 20.0]])).tolist() == [1, 0]
    (tmp_path / "x.json").write_text(json.dumps({"images": []}))
    res = subprocess.run([sys.executable, "-m", "twin", "eval", "pose", str(tmp_path)], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode != 0 and "no COCO keypoint JSON" in res.stderr and "Traceback" not in res.stderr
    (tmp_path / "y.json").write_text(json.dumps({"categories": [{"keypoints": ["nose"]}], "images": [{"id": 1}],
                                                 "annotations": []}))
    res = subprocess.run([sys.executable, "-m", "twin", "eval", "pose", str(tmp_path)], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode != 0 and "not COCO keypoint JSON" in res.stderr and "Traceback" not in res.stderr


def test_movenet_finds_the_joints_of_a_labelled_person():
    data = data_path("pose-keypoints", "coco")
    from twin.eval.pose import read_sets
    from twin.stages.detectors.movenet import MoveNet

    (path, coco), = [s for s in read_sets(data)]
    a = max(coco["annotations"], key=lambda a: a["num_keypoints"] * a["bbox"][3])
    img = next(i for i in coco["images"] if i["id"] == a["image_id"])
    image = cv2.imread(str(path.parent / img["file_name"]))
    x, y, w, h = a["bbox"]
    kp = MoveNet().poses(image, np.array([[x, y, x + w, y + h]]))[0]
    truth = np.array(a["keypoints"]).reshape(17, 3)
    seen = truth[:, 2] > 0
    err = np.hypot(*(kp[seen, :2] - truth[seen, :2]).T)
    assert np.median(err) < 0.05 * np.hypot(w, h)


def test_a_person_with_a_known_pose_is_drawn_as_its_skeleton_not_the_stock_mesh():
    from twin.schema import Object
    from twin.viewer.run_folder import posed

    joints = [{"name": n, "uv": [0, 0], "score": 0.9, "xyz": [10.0, 0.1 * k, 1.7 - 0.1 * k]}
              for k, n in enumerate(COCO_KEYPOINTS)]
    person = {"cls": "person", "score": 0.9, "center": [10.0, 0.0, 0.9]}
    assert posed(Object(**person, keypoints=joints))
    assert not posed(Object(**person, keypoints=joints[:4]))  # a head alone: the mesh stays
    unsure = [j | {"score": 0.2} for j in joints]
    assert not posed(Object(**person, keypoints=unsure)) and not posed(Object(**person))


def test_eval_pose_on_a_synthetic_sequence_in_2d_and_3d():
    res = subprocess.run([sys.executable, "-m", "twin", "eval", "pose", "--synth-seed", "0", "--frames", "40",
                          "--min-height", "48", "--boxes", "detector", "--quiet"],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    m = json.loads(res.stdout.strip().splitlines()[-1])
    assert m["data"] == "synthetic" and m["people"] >= 10
    assert m["pck_0_5"] >= 0.8  # measured 0.93
    assert m["xyz_err_rel_median"] < 0.06 and m["ankle_z_err_median"] < 0.15  # the feet on the road
    res = subprocess.run([sys.executable, "-m", "twin", "eval", "pose"], capture_output=True, text=True, timeout=60)
    assert res.returncode != 0 and "--synth-seed" in res.stderr and "Traceback" not in res.stderr


def test_the_stage_reuses_the_keypoints_the_detect_stage_made():
    img = np.full((120, 160, 3), 90, np.uint8)
    cam = Camera.mounted(Intrinsics(100, 100, 80, 60, 160, 120), 1.5)
    frame = FrameInput(0, 0.0, Calibration(cam), load_image=lambda: img)
    person = {"key": 0, "cls": "person", "score": 0.9, "box": {"x1": 60, "y1": 10, "x2": 100, "y2": 110},
              "center": [8.0, 0.0, 0.9]}
    made = np.column_stack((np.linspace(62, 98, 17), np.linspace(12, 108, 17), np.full(17, 0.8)))
    stage = Pose()
    out = stage.process(Context(frame, None, {"objects": [person]}, {"person_poses": {0: made}}))
    kps = out["objects"][0]["keypoints"]
    assert stage._net is None  # no second run of the network
    assert [k["uv"] for k in kps] == [[round(u, 1), round(v, 1)] for u, v in made[:, :2].tolist()]
    assert stage.process(Context(frame, None, {"objects": [person]}, {"person_poses": {}}))["objects"][0]["keypoints"] \
        is not None and stage._net is not None  # none made: the stage runs it
