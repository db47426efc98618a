import json

import cv2
import numpy as np
import pytest

from twin.errors import InputError
from twin.objects import Objects, box_iou
from twin.stages.detect import (BoxFiles, Detect, DetectConfig, confirm_unsure, crop_around, drop_vehicle_parts,
                                frame_key, to_scene)
from twin.stages.detectors.yolo import decode, letterbox, parse_names

from .conftest import data_path


def test_to_scene_routes_classes_and_flags_truncation():
    det = Objects.create(np.array([[0, 10, 50, 60], [100, 10, 120, 60], [200, 5, 220, 40], [300, 20, 340, 50.0]]),
                     np.array([0.9, 0.8, 0.7, 0.6]), ["car", "traffic_light", "stop_sign", "person"])
    s = to_scene(det, 640, 360)
    assert [o["cls"] for o in s["objects"]] == ["car", "person"]
    assert s["objects"][0]["truncated"] and not s["objects"][1]["truncated"]
    assert s["traffic_lights"][0]["box"]["x1"] == 100
    assert "signs" not in s  # stop signs go to the signs stage (product coco_signs)
    # each collection's rows are keyed by their index in it
    assert [[x["key"] for x in s[k]] for k in ("objects", "traffic_lights")] == [[0, 1], [0]]


@pytest.mark.parametrize("path,expected", [("/a/b/000123.png", 123), ("/x/frame_7.jpg", 7), (None, 5), ("/a/b/c.png", 5)])
def test_frame_key(path, expected):
    assert frame_key(path, 5) == expected


def test_jsonl_and_kitti_box_files(tmp_path):
    jl = tmp_path / "boxes.jsonl"
    jl.write_text(json.dumps({"frame": 3, "cls": "car", "score": 0.7, "box": [1, 2, 30, 40]}) + "\n\n")
    files = BoxFiles(jl)
    assert files.get(3).cls.tolist() == ["car"] and len(files.get(4)) == 0
    (tmp_path / "label_2").mkdir()
    (tmp_path / "label_2" / "000001.txt").write_text(
        "Car 0.00 0 -1.5 10 20 110 90 1.5 1.6 3.9 1.0 1.6 12.0 -1.5\n"
        "DontCare -1 -1 -10 1 1 5 5 -1 -1 -1 -1000 -1000 -1000 -10\n"
        "Pedestrian 0.00 1 0.2 300 40 330 120 1.8 0.6 0.8 -3 1.6 15 0.1\n")
    kit = BoxFiles(tmp_path / "label_2").get(1)
    assert kit.cls.tolist() == ["car", "person"]
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"frame": 1}\n')
    with pytest.raises(InputError, match="bad.jsonl:1"):
        BoxFiles(bad).get(1)
    with pytest.raises(InputError, match="not found"):
        BoxFiles(tmp_path / "missing.jsonl")


def test_yolo_decode_and_letterbox():
    out = np.zeros((1, 6, 3), np.float32)
    out[0, :4, 0] = [50, 40, 20, 10]  # cx cy w h
    out[0, 4:, 0] = [0.1, 0.9]
    out[0, 4:, 1] = [0.2, 0.1]  # below threshold
    boxes, scores, ids = decode(out, 0.5)
    np.testing.assert_allclose(boxes, [[40, 35, 60, 45]])
    assert ids.tolist() == [1] and scores[0] == pytest.approx(0.9)
    x, s, (px, py) = letterbox(np.zeros((50, 100, 3), np.uint8), 64, 64)
    assert x.shape == (1, 3, 64, 64) and s == pytest.approx(0.64) and (px, py) == (0, 16)
    assert parse_names({"names": "{0: 'person', 1: 'car'}"}) == ["person", "car"]


def tiny_yolo(path, boxes_cxcywh, scores):
    """An ONNX model whose head always outputs the given candidates (for wiring tests)."""
    onnx = pytest.importorskip("onnx", reason="onnx (test extra) builds the tiny model")
    from onnx import TensorProto, helper

    head = np.concatenate([np.array(boxes_cxcywh, np.float32).T, np.array(scores, np.float32).T])[None]
    const = helper.make_tensor("head", TensorProto.FLOAT, head.shape, head.ravel().tolist())
    nodes = [helper.make_node("ReduceMean", ["images"], ["m"], keepdims=0),
             helper.make_node("Mul", ["m", "zero"], ["z"]),
             helper.make_node("Add", ["head", "z"], ["output0"])]
    graph = helper.make_graph(
        nodes, "tiny", [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 64, 64])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(head.shape))],
        initializer=[const, helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    helper.set_model_props(model, {"names": "{0: 'person', 1: 'car'}"})
    onnx.save(model, path)


def test_user_yolo_model_through_the_stage(tmp_path):
    from twin.stage import Context, FrameInput

    model = tmp_path / "yolo.onnx"
    tiny_yolo(model, [[32, 32, 16, 32], [10, 10, 4, 4]], [[0.1, 0.95], [0.8, 0.1]])
    # the made-up boxes are no real objects on a road: the geometry check is off here
    stage = Detect(DetectConfig(backend="yolo", model=str(model), min_height=0.0, height_ratio_min=0.0,
                                height_ratio_max=0.0))
    img = np.zeros((128, 128, 3), np.uint8)  # square: one letterboxed pass, scale 2
    from twin.calib import Calibration
    from twin.geometry import Camera, Intrinsics

    cal = Calibration(Camera.mounted(Intrinsics(100, 100, 64, 64, 128, 128), 1.5))
    frag = stage.process(Context(FrameInput(0, 0.0, cal, load_image=lambda: img), None, {}, debug=lambda n, i: None))
    car = frag["objects"][0]
    assert car["cls"] == "car" and car["box"] == {"x1": 48.0, "y1": 32.0, "x2": 80.0, "y2": 96.0}
    assert frag["objects"][1]["cls"] == "person"
    assert [o["key"] for o in frag["objects"]] == [0, 1]  # detection creates the rows, keyed 0..N-1


def test_missing_model_is_one_clear_error(tmp_path):
    with pytest.raises(InputError, match="needs --set detect.model"):
        Detect(DetectConfig(backend="yolo"))
    stage = Detect(DetectConfig(backend="yolo", model=str(tmp_path / "none.onnx")))
    with pytest.raises(InputError, match="not found"):
        stage.detect(np.zeros((64, 64, 3), np.uint8))


def test_bundled_nanodet_finds_kitti_cars():
    img_path = data_path("kitti-object", "training", "image_2", "000003.png")
    stage = Detect()
    det = stage.detect(cv2.imread(str(img_path)))
    cars = det.xyxy[det.of_class(("car", "truck", "bus"))]
    # the labelled car of this frame: 614 182 727 285
    assert box_iou(cars, np.array([[614.2, 181.8, 727.3, 284.8]])).max() > 0.7


@pytest.mark.parametrize("person, score, dropped", [
    ((170, 130, 190, 180), 0.4, True),  # a tail light read as a person, inside the car's box
    ((170, 80, 190, 180), 0.4, False),  # a person behind the car shows above its roof
    ((150, 110, 260, 230), 0.4, False),  # a person in front of it, nearer and larger
    ((170, 130, 190, 180), 0.9, False),  # the part outscores the car: not decided here
    ((240, 130, 270, 180), 0.4, False),  # only half inside
    ((238, 130, 254, 203), 0.4, True),  # a tail light at the car's corner, its box 3-4 px beyond the car's
    ((238, 130, 270, 205), 0.4, False),  # beside the car: more than a few pixels out
])
def test_drop_vehicle_parts(person, score, dropped):
    det = Objects.create(np.array([[100, 100, 250, 200], person], np.float64), np.array([0.8, score]),
                         ["car", "person"])
    out = drop_vehicle_parts(det)
    assert out.cls.tolist() == (["car"] if dropped else ["car", "person"])
    assert len(out.xyxy) == len(out.score) == len(out.key) == len(out)


def test_drop_vehicle_parts_without_vehicles_keeps_everything():
    det = Objects.create(np.array([[0, 0, 10, 30], [2, 2, 8, 20]], np.float64), np.array([0.5, 0.4]),
                         ["person", "bicycle"])
    assert drop_vehicle_parts(det) is det


class FakeSecond:
    """A second detector that sees a person at fixed image boxes: it answers in the pixels
    of each crop it is given, as the real one does (found by matching the crop's pixels)."""

    def __init__(self, image, people):
        self.image, self.people, self.calls = image, np.asarray(people, np.float64).reshape(-1, 4), 0

    def __call__(self, crops):
        return [self.one(c) for c in crops]

    def one(self, crop):
        self.calls += 1
        # the crop's top-left in the image: where the crop's marker pixel sits
        ys, xs = np.nonzero(np.all(crop == self.image[0, 0], axis=2))
        x0, y0 = (-xs[0], -ys[0]) if len(xs) else (0, 0)
        return self.people - [x0, y0, x0, y0], np.full(len(self.people), 0.7), ["person"] * len(self.people)


def _scene():
    img = np.full((200, 400, 3), 50, np.uint8)
    img[0, 0] = (1, 2, 3)  # a marker that FakeSecond finds in every crop holding the corner
    return img


@pytest.mark.parametrize("people, box, score, kept, checked", [
    ([[20, 10, 40, 60]], [21, 11, 41, 61], 0.4, True, 1),  # unsure and confirmed
    ([], [21, 11, 41, 61], 0.4, False, 1),  # unsure, nobody there: a part or a prop
    ([[100, 10, 120, 60]], [21, 11, 41, 61], 0.4, False, 1),  # a person elsewhere confirms nothing
    ([], [21, 11, 41, 61], 0.8, True, 0),  # sure: not checked
])
def test_confirm_unsure_people(people, box, score, kept, checked):
    img = _scene()
    second = FakeSecond(img, people)
    det = Objects.create(np.array([box, [200, 50, 300, 150]], np.float64), np.array([score, 0.5]), ["person", "car"])
    out = confirm_unsure(det, img, second, below=0.6)
    assert out.cls.tolist() == (["person", "car"] if kept else ["car"])  # cars are never checked
    assert second.calls == checked


def test_confirm_vehicles_and_skip_the_known():
    from twin.vocab import VEHICLES

    img = _scene()
    second = FakeSecond(img, [])  # sees no vehicle anywhere
    det = Objects.create(np.array([[21, 11, 41, 61], [200, 50, 300, 150], [300, 50, 380, 120]], np.float64),
                         np.array([0.4, 0.5, 0.7]), ["person", "truck", "car"])
    out = confirm_unsure(det, img, second, below=0.6, family=VEHICLES)
    assert out.cls.tolist() == ["person", "car"] and second.calls == 1  # the unsure truck goes, the sure car stays
    out = confirm_unsure(det, img, second, below=0.6, family=VEHICLES, known=np.array([False, True, False]))
    assert len(out) == 3 and second.calls == 1  # a box continuing last frame's kept object: already checked
    out = confirm_unsure(det, img, second, below=0.6, family=VEHICLES, refused=np.array([False, True, False]))
    assert out.cls.tolist() == ["person", "car"] and second.calls == 1  # refused a moment ago: gone, unchecked


def test_crop_around_pads_beyond_the_border():
    img = _scene()
    crop, x0, y0 = crop_around(img, (0, 0, 20, 50), context=3.0, min_side=96)
    assert crop.shape[:2] == (150, 150) and (x0, y0) == (-65, -50)
    assert (crop[-y0, -x0] == (1, 2, 3)).all()  # the image's corner pixel where it belongs
    assert (crop[0, 0] == 114).all()  # grey outside the image


def test_second_network_drops_a_sign_taken_for_a_person_and_keeps_pedestrians():
    """The bundled CenterNet on the KITTI 2015 pair's railway-crossing sign (NanoDet: a
    person at 0.385) and on the two labelled KITTI object pedestrians."""
    sign = cv2.imread(str(data_path("kitti2015-stereo", "training", "image_2", "000046_10.png")))
    walker = cv2.imread(str(data_path("kitti-object", "training", "image_2", "000000.png")))
    stage = Detect(DetectConfig())
    det = Objects.create(np.array([[17.0, 160.2, 33.3, 205.5]]), np.array([0.385]), ["person"])
    assert len(confirm_unsure(det, sign, stage._second_opinion)) == 0
    det = Objects.create(np.array([[712.4, 143.0, 810.7, 307.9]]), np.array([0.4]), ["person"])
    assert len(confirm_unsure(det, walker, stage._second_opinion)) == 1


def test_centernet_checks_its_model(tmp_path):
    from twin.stages.detectors.centernet import DEFAULT_MODEL, CenterNet

    bad = tmp_path / DEFAULT_MODEL.name
    bad.write_bytes(DEFAULT_MODEL.read_bytes()[:1000])
    bad.with_suffix(".json").write_text(DEFAULT_MODEL.with_suffix(".json").read_text())
    with pytest.raises(ValueError, match="sha256 mismatch"):
        CenterNet(bad)
    boxes, scores, ids = CenterNet().detect(np.full((300, 300, 3), 128, np.uint8))
    assert boxes.shape == (len(scores), 4) and len(ids) == len(scores)


def test_the_road_geometry_refuses_impossible_heights_and_relabels_small_trucks():
    from twin.geometry import Camera, Intrinsics
    from twin.objects import Objects
    from twin.stages.detect import road_geometry

    cam = Camera.mounted(Intrinsics(700.0, 700.0, 600.0, 180.0, 1200, 360), 1.65)
    # bottom edges on the road 20 m ahead (v = 180 + 700 * 1.65 / 20): a car 1.5 m tall is
    # 52 px high there, a bus 3.2 m 112 px
    v = 180 + 700 * 1.65 / 20
    boxes = [[100, v - 52, 180, v], [300, v - 112, 500, v], [600, v - 52, 700, v],  # car, bus, "bus" 1.5 m tall
             [800, v - 300, 900, v], [950, v - 10, 1000, v],  # a car 8.6 m tall, one 0.3 m tall
             [1000, 100, 1100, 359.5]]  # cut by the image bottom: nothing to tell
    det = Objects.create(np.array(boxes), [0.9] * 6, ["car", "bus", "bus", "car", "car", "car"])
    out = road_geometry(det, cam, 0.55, 1.7)
    assert out.key.tolist() == [0, 1, 2, 5]
    assert out.cls.tolist() == ["car", "bus", "car", "car"]
    assert len(road_geometry(det, cam, 0.0, 0.0)) == 6


def test_part_boxes_of_a_vehicle_are_dropped_but_not_the_car_behind():
    from twin.objects import Objects
    from twin.stages.detect import drop_vehicle_doubles

    det = Objects.create(np.array([[100, 100, 300, 220], [110, 140, 200, 218],  # a car and a box on its rear half
                                   [150, 90, 250, 160]]),  # a car farther away, seen over the first one's roof
                         [0.8, 0.5, 0.4], ["car", "car", "car"])
    assert drop_vehicle_doubles(det).key.tolist() == [0, 2]


def test_a_box_over_a_car_and_what_shows_above_its_roof_is_dropped():
    from twin.objects import Objects
    from twin.stages.detect import drop_vehicle_doubles

    det = Objects.create(np.array([[550, 156, 642, 236],  # a car
                                   [548, 104, 649, 232],  # one box over it and the truck seen above its roof
                                   [556, 133, 605, 183]]),  # that truck, farther away
                         [0.39, 0.29, 0.3], ["car", "truck", "truck"])
    assert drop_vehicle_doubles(det, union=1.25).key.tolist() == [0, 2]
    assert drop_vehicle_doubles(det).key.tolist() == [0, 1, 2]  # union 0: kept
    det.score[1] = 0.5  # the better-scored box of a truck holding a part box: the part goes, not the truck
    assert drop_vehicle_doubles(det, union=1.25).key.tolist() == [1, 2]


def test_the_road_vouches_for_unsure_objects_of_the_right_size():
    from twin.geometry import Camera, Intrinsics
    from twin.objects import Objects
    from twin.stages.detect import road_agrees

    cam = Camera.mounted(Intrinsics(700.0, 700.0, 600.0, 180.0, 1200, 360), 1.65)
    v20, v10 = 180 + 700 * 1.65 / 20, 180 + 700 * 1.65 / 10  # road 20 m and 10 m ahead
    boxes = [[100, v20 - 54, 180, v20],  # a car 1.54 m tall 20 m out
             [300, v10 - 54, 380, v10],  # the same box 10 m out: 0.77 m tall, not a car
             [500, v20 - 30, 560, v20],  # a small far box: too few pixels to vouch for
             [700, v20 - 54, 780, v20]]  # a sign is no road object
    det = Objects.create(np.array(boxes), [0.3] * 4, ["car", "car", "person", "sign"])
    assert road_agrees(det, cam, 1.3, 40.0).tolist() == [True, False, False, False]


def test_centernet_reads_four_crops_in_one_mosaic_as_it_reads_each():
    """The second network's answer for a crop in a 2x2 mosaic lands in that crop's pixels."""
    from twin.stages.detectors.centernet import CenterNet

    img = cv2.imread(str(data_path("kitti-object", "training", "image_2", "000015.png")))
    if img is None:
        pytest.skip("../shared/data/kitti-object not available")
    net = CenterNet()
    crops = [img[100:340, x:x + 240] for x in (0, 300, 600, 900)]
    found = 0
    for (b1, s1, c1), (b4, s4, c4) in zip([net.detect(c) for c in crops], net.detect_many(crops)):
        strong = s1 >= 0.5
        for box, cls in zip(b1[strong], c1[strong]):  # each confident find of a crop alone is found in the mosaic
            same = c4 == cls
            assert same.any() and box_iou(box[None], b4[same]).max() >= 0.5
            found += 1
    assert found >= 2  # the crops hold cars
    assert len(net.detect_many(crops[:1])) == 1


def test_people_without_a_body_are_dropped_by_their_pose():
    from twin.objects import Objects
    from twin.stages.detect import confirm_poses

    det = Objects.create(np.array([[0, 0, 20, 60], [30, 0, 50, 60], [60, 0, 70, 20], [80, 0, 120, 40.0]]),
                         [0.9, 0.5, 0.5, 0.7], ["person", "person", "person", "car"])
    calls = []

    def poses(image, boxes):  # the first person has a body, the second none; the small one goes unchecked
        calls.append(len(boxes))
        return np.stack([np.full((17, 3), 0.4), np.full((17, 3), 0.05)])[:len(boxes)]

    out = confirm_poses(det, np.zeros((60, 120, 3), np.uint8), poses, 0.15, 30)
    assert out.cls.tolist() == ["person", "person", "car"] and out.xyxy[1, 0] == 60 and calls == [2]
    known = np.array([False, True, False, False])
    assert len(confirm_poses(det, np.zeros((60, 120, 3), np.uint8), poses, 0.15, 30, known=known)) == 4
