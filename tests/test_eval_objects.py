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
