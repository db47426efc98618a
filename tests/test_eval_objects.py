"""The objects and tracking evaluations on the real KITTI samples (skipped without them)."""

import argparse

from twin.eval import objects, tracking

from .conftest import data_path


def run(module, *argv):
    p = argparse.ArgumentParser()
    module.add_arguments(p)
    return module.run(p.parse_args([str(a) for a in argv]))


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


def test_tracking_with_labelled_boxes():
    m = run(tracking, data_path("kitti-tracking", "training"), "--sequences", "0000,0001,0005", "--quiet")
    assert m["velocity_err_median"] <= 1.0
    assert m["id_switches"] / m["matched"] < 0.01
    assert m["velocity_count"] > 1000
