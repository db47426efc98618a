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
    assert m["range_err_median"] <= 0.05


def test_bundled_detector_recall_and_range():
    m = run(objects, data_path("kitti-object", "training"), "--quiet")
    assert m["recall"] >= 0.85 and m["fp_per_frame"] <= 1.0
    assert m["range_err_median"] <= 0.10


def test_tracking_with_labelled_boxes():
    m = run(tracking, data_path("kitti-tracking", "training"), "--sequences", "0000,0001,0005", "--quiet")
    assert m["velocity_err_median"] <= 1.0
    assert m["id_switches"] / m["matched"] < 0.01
    assert m["velocity_count"] > 1000
