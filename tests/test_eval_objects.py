"""The objects and tracking evaluations on the real KITTI samples (skipped without them)."""

import argparse

from twin.eval import objects, tracking

from .conftest import data_path


def run(module, *argv):
    p = argparse.ArgumentParser()
    module.add_arguments(p)
    return module.run(p.parse_args([str(a) for a in argv]))


def box(x1, y1, x2, y2):
    return {"x1": x1, "y1": y1, "x2": x2, "y2": y2}


def test_a_bicycle_with_its_rider_is_one_cyclist():
    objs = [{"cls": "bicycle", "score": 0.6, "box": box(100, 150, 160, 220)},
            {"cls": "person", "score": 0.8, "box": box(110, 100, 150, 190)},  # riding it
            {"cls": "bicycle", "score": 0.7, "box": box(400, 150, 460, 220)},  # parked, nobody on it
            {"cls": "person", "score": 0.9, "box": box(300, 80, 330, 230)}]  # walking past
    out = objects.with_cyclists(objs)
    cyclists = [o for o in out if o["cls"] == "cyclist"]
    assert len(cyclists) == 1 and cyclists[0]["box"] == box(100, 100, 160, 220) and cyclists[0]["score"] == 0.8
    assert out[:4] == objs  # the detections themselves stay


def test_matching_ignores_what_kitti_ignores():
    import numpy as np

    Label = type("Label", (), {})

    def label(kind, b, occluded=0):
        lb = Label()
        lb.kind, lb.box, lb.occluded, lb.height_px = kind, b, occluded, b[3] - b[1]
        return lb

    labels = [label("Pedestrian", (0, 0, 40, 100)), label("Person_sitting", (100, 0, 140, 60)),
              label("Cyclist", (200, 0, 250, 100))]
    dets = np.array([[0, 0, 40, 100], [100, 0, 140, 60], [200, 0, 250, 100], [300, 0, 340, 100]], float)
    kinds, ignore = objects.CLASSES["person"][1:]
    m = objects.match_frame(dets, np.array([0.9, 0.8, 0.7, 0.6]), labels, kinds=kinds, ignore=ignore)
    assert len(m["matches"]) == 1 and m["gt"] == 1 and m["fp"] == 1  # only the box on nothing is false


def test_lifting_range_with_labelled_boxes():
    m = run(objects, data_path("kitti-object", "training"), "--boxes", "gt", "--quiet")
    assert m["recall"] == 1.0 and m["fp_per_frame"] == 0.0  # replayed boxes match themselves
    assert m["range_count"] >= 3
    # regression bound: 0.059 on the 27 frames of ../shared (0.034 on the first 7 frames);
    # the 0.05 target is the monocular-truth issue's (a per-frame ground plane)
    assert m["range_err_median"] <= 0.065


def test_bundled_detector_recall_and_range():
    m = run(objects, data_path("kitti-object", "training"), "--quiet")
    # regression bounds: recall 0.95 with 1.07 false boxes a frame on the 27 frames of
    # ../shared (1.0 / 0.14 on the first 7); fewer false boxes is the objects issue's target
    assert m["recall"] >= 0.85 and m["fp_per_frame"] <= 1.2
    assert m["range_err_median"] <= 0.10
    # per class, KITTI's way (measured: car 0.94 / 0.52, person 0.75 / 0.60, cyclist 0.13 / 1.0)
    assert m["car_recall"] >= 0.85 and m["person_recall"] >= 0.6 and m["person_precision"] >= 0.5
    assert m["car_gt"] + m["person_gt"] + m["cyclist_gt"] > 50


def test_tracking_with_labelled_boxes():
    m = run(tracking, data_path("kitti-tracking", "training"), "--sequences", "0000,0001,0005", "--quiet")
    assert m["velocity_err_median"] <= 1.0
    assert m["id_switches"] / m["matched"] < 0.01
    assert m["velocity_count"] > 1000


def test_tracking_metrics_of_made_up_tracks():
    import pytest

    pytest.importorskip("trackeval", reason="TrackEval is installed by scripts/test.sh (pip install --no-deps trackeval)")

    def obj(i, x, cls="car"):
        return {"id": i, "box": box(x, 100, x + 50, 150), "cls": cls}

    truth = [[obj(1, 100), obj(2, 400)] for _ in range(10)]
    perfect = tracking.tracking_metrics(truth, [[obj(7, 100), obj(9, 400)] for _ in range(10)])
    assert perfect["idf1"] == 1.0 and perfect["mota"] == 1.0 and perfect["hota"] > 0.99
    assert perfect["id_switches"] == 0 and perfect["track_length_median"] == 10
    # the first object's id changes halfway: one switch, IDF1 drops, MOTA barely
    switched = [[obj(7 if t < 5 else 8, 100), obj(9, 400)] for t in range(10)]
    m = tracking.tracking_metrics(truth, switched)
    assert m["id_switches"] == 1 and m["idf1"] == pytest.approx(0.75) and m["mota"] == pytest.approx(0.95)
    # a box of another family never matches
    wrong = tracking.tracking_metrics(truth, [[obj(7, 100, "person"), obj(9, 400)] for _ in range(10)])
    assert wrong["recall"] == 0.5 and wrong["precision"] == 0.5


def test_objects_hidden_behind_nearer_ones_are_ignored():
    import numpy as np

    near = {"id": 1, "box": box(100, 100, 300, 250), "cls": "car", "center": [10.0, 0.0, 0.7]}
    behind = {"id": 2, "box": box(150, 120, 250, 200), "cls": "car", "center": [25.0, 0.0, 0.7]}  # inside the near one
    beside = {"id": 3, "box": box(400, 120, 500, 200), "cls": "car", "center": [25.0, 5.0, 0.7]}
    share = tracking.visible_share(np.array([[100, 100, 300, 250], [150, 120, 250, 200]]), np.array([10.0, 25.0]))
    assert share.tolist() == [1.0, 0.0]
    out = [dict(behind, id=8), dict(beside, id=9)]
    g, t = tracking.drop_hidden([near, behind, beside], out, 0.5)
    assert [o["id"] for o in g] == [1, 3] and [o["id"] for o in t] == [9]  # the box on the hidden car goes too


def test_detector_and_tracker_on_a_synthetic_drive():
    import pytest

    pytest.importorskip("trackeval", reason="TrackEval is installed by scripts/test.sh (pip install --no-deps trackeval)")
    m = run(tracking, "--synth-seed", "1", "--frames", "30", "--quiet")
    assert m["frames"] == 30 and m["gt_tracks"] >= 3
    assert all(k in m for k in ("idf1", "mota", "hota", "id_switches", "track_length_median"))
    # regression floor: IDF1 0.73 over 90 frames of seed 1 (issue #16's target is 0.85)
    assert m["idf1"] >= 0.4 and m["recall"] >= 0.5
