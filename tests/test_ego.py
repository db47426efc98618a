import argparse
import math

import numpy as np
import pytest

from twin.geometry import Camera
from twin.stages.ego import (camera_to_ego, feature_cell, fit_rigid_2d, ground_odometry, grid_corners,
                             stereo_odometry)
from twin.flowfield import EgoMotion, static_flow

from .conftest import data_path


def test_camera_motion_round_trip(asym_intrinsics):
    cam = Camera.mounted(asym_intrinsics, 1.5, pitch=0.04, roll=0.01)
    m = EgoMotion.from_ego(cam, 0.1, 13.0, -0.3)
    speed, yaw_rate = camera_to_ego(cam, m, 0.1)
    assert speed == pytest.approx(13.0, rel=1e-6)
    assert yaw_rate == pytest.approx(-0.3, rel=1e-6)


def test_feature_cell_keeps_the_feature_count_across_image_sizes():
    assert feature_cell(24, 1242) == 24
    assert feature_cell(24, 640) == 12
    assert feature_cell(24, 2484) == 48
    assert feature_cell(24, 200) == 8  # a floor: cells of a few pixels hold no corner worth matching


def test_fit_rigid_2d():
    rng = np.random.default_rng(0)
    a = rng.uniform(-10, 10, (30, 2))
    th = 0.1
    R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    b = a @ R.T + [1.0, -0.5]
    R2, t2 = fit_rigid_2d(a, b)
    np.testing.assert_allclose(R2, R, atol=1e-9)
    np.testing.assert_allclose(t2, [1.0, -0.5], atol=1e-9)


def test_ground_odometry_from_road_flow(asym_intrinsics):
    """Monocular: road pixels and their flow under a known ego motion give it back, metric
    from the camera height."""
    cam = Camera.mounted(asym_intrinsics, 1.6, pitch=0.03)
    m = EgoMotion.from_ego(cam, 0.1, 9.0, 0.15)
    rng = np.random.default_rng(1)
    g = np.column_stack((rng.uniform(4, 20, 300), rng.uniform(-6, 6, 300), np.zeros(300)))
    uv, _ = cam.project_ego(g)
    z = cam.ego_to_cam(g)[:, 2]
    prev = uv - static_flow(cam, m, uv, z) + rng.normal(0, 0.2, uv.shape)
    prev[:30] += 15.0  # outliers: a car
    est = ground_odometry(uv, prev, cam, 0.1)
    assert est.speed == pytest.approx(9.0, abs=0.15)
    assert est.yaw_rate == pytest.approx(0.15, abs=0.02)
    assert est.source == "flow"


def test_grid_corners_spread_over_the_image():
    rng = np.random.default_rng(0)
    img = (rng.random((120, 200)) * 255).astype(np.uint8)
    pts = grid_corners(img, cell=20, boxes=np.array([[0, 0, 100, 120.0]]))
    assert len(pts) >= 25 and pts[:, 0].min() > 100


def test_stereo_odometry_on_a_synthetic_pair():
    from twin.synth import Renderer, Scenario, right_camera

    sc = Scenario(2, "small")
    cal = sc.calibration
    left, right = Renderer(cal.camera, sc), Renderer(right_camera(cal), sc)
    s0, s1 = sc.state(30), sc.state(31)
    truth = sc.truth(s1)
    boxes = np.array([[o.box.x1, o.box.y1, o.box.x2, o.box.y2] for o in truth.objects])
    est = stereo_odometry(left.render(s1), right.render(s1), left.render(s0), cal, 0.1, boxes=boxes)
    assert est is not None and est.source == "stereo"
    assert est.speed == pytest.approx(truth.ego.speed, abs=0.5)
    assert est.yaw_rate == pytest.approx(truth.ego.yaw_rate, abs=0.03)


def test_kitti_odometry_ego_speed_target():
    """The issue's target: median ego speed error <= 0.5 m/s on KITTI odometry (about
    15 m/s), the ego motion estimated from the stereo pairs with the poses withheld."""
    from twin.eval import ego

    seq = data_path("kitti-odometry", "sequences", "02")
    m = ego.run(argparse.Namespace(data_dir=str(seq), synth_seed=None, method="auto", quiet=True,
                                          frames=0, preset="small"))
    assert m["frames"] >= 8
    assert m["ego_speed_err_median"] <= 0.5
    assert m["yaw_rate_err_median"] <= 0.01
