import argparse
import math

import cv2
import numpy as np
import pytest

from twin.geometry import Camera, Intrinsics
from twin.stages.ego import (Ego, EgoConfig, SpeedFilter, camera_to_ego, decompose_road, feature_cell, grid_corners,
                             homographies_dlt, plane_homography, road_down, road_mask, road_motion, stereo_odometry)
from twin.flowfield import EgoMotion
from twin.products import GroundPlane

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


def _road_pair(cam, speed, yaw_rate, dt=0.1, seed=0):
    """A textured road seen by ``cam`` before and after a drive: the previous image is the
    current one warped by the road's homography (what a flat road under the motion gives)."""
    k = cam.intrinsics
    rng = np.random.default_rng(seed)
    noise = cv2.resize(rng.integers(0, 255, (k.height // 4, k.width // 4)).astype(np.uint8), (k.width, k.height))
    cur = cv2.GaussianBlur(noise, (0, 0), 1.5)
    motion = EgoMotion.from_ego(cam, dt, speed, yaw_rate)
    H = plane_homography(k.K, motion, road_down(cam), cam.height)  # x_prev ~ H x_cur
    prev = cv2.warpPerspective(cur, np.linalg.inv(H), (k.width, k.height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    return prev, cur, motion


def test_road_motion_gives_the_drive_back_metric_from_the_camera_height():
    """Monocular: the road's homography between two frames, decomposed with the camera
    height, is the drive, at highway speed (1.5 m a frame) and from a cold start."""
    k = Intrinsics(720.0, 720.0, 620.0, 185.0, 1240, 376)
    cam = Camera.mounted(k, 1.65, pitch=0.02)
    prev, cur, _ = _road_pair(cam, 15.0, 0.1)
    cfg = EgoConfig()
    rm = road_motion(prev, cur, cam, road_mask(cam, 30, 4), road_mask(cam, 90, 4), [], cfg,
                     np.random.default_rng(0))
    assert rm is not None
    speed, yaw_rate = camera_to_ego(cam, rm.motion, 0.1)
    assert speed == pytest.approx(15.0, abs=0.2)
    assert yaw_rate == pytest.approx(0.1, abs=0.01)
    assert float(rm.normal @ road_down(cam)) > math.cos(0.005)  # the road's tilt measured too
    spread = np.std([camera_to_ego(cam, m, 0.1)[0] for m in rm.samples])
    assert 0 < spread < 0.2


def test_decompose_road_picks_the_road_side_solution():
    k = Intrinsics(700.0, 700.0, 600.0, 180.0, 1200, 370)
    cam = Camera.mounted(k, 1.5, pitch=0.03, roll=0.01)
    m = EgoMotion.from_ego(cam, 0.1, 12.0, -0.2)
    H = plane_homography(k.K, m, road_down(cam), cam.height)
    got, normal = decompose_road(H, k.K, road_down(cam), cam.height)
    np.testing.assert_allclose(got.t, m.t, atol=1e-6)
    np.testing.assert_allclose(normal, road_down(cam), atol=1e-6)


def test_batched_dlt_homographies():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 1000, (60, 2))
    H = np.array([[1.01, 0.02, 3.0], [0.001, 0.99, -2.0], [1e-5, 2e-5, 1.0]])
    q = np.column_stack((a, np.ones(60))) @ H.T
    b = q[:, :2] / q[:, 2:]
    got = homographies_dlt(a, b, np.array([np.arange(30), np.arange(30, 60)]))
    np.testing.assert_allclose(got, [H, H], atol=1e-8)


def test_speed_filter_smooths_refuses_an_outlier_and_restarts_after_several():
    f = SpeedFilter.start(np.array([10.0, 0.0]), np.array([0.04, 1e-5]), 2.0)
    for z in (10.2, 9.8, 10.1):
        f.predict(0.1, 1.0, 0.3)
        assert f.update(np.array([z, 0.0]), np.array([0.04, 1e-5]))
    assert f.x[0] == pytest.approx(10.0, abs=0.2) and f.var[0] < 0.04
    f.predict(0.1, 1.0, 0.3)
    assert not f.update(np.array([25.0, 0.0]), np.array([0.04, 1e-5]))  # a frame whose road was a car
    for _ in range(2):
        f.predict(0.1, 1.0, 0.3)
        f.update(np.array([25.0, 0.0]), np.array([0.04, 1e-5]))
    assert f.x[0] == pytest.approx(25.0)  # three in a row: the drive did change


def test_speed_filter_keeps_a_car_pulling_away_pulling_away():
    """Readings of a car pulling away at 2 m/s², then a second without any: the filter
    goes on along the acceleration it measured (a constant-velocity filter would hold the
    last speed, 2 m/s behind by then), less sure; a braking car comes to rest, never
    backs up."""
    f = SpeedFilter.start(np.array([5.0, 0.0]), np.array([0.04, 1e-5]), 2.0)
    for k in range(1, 21):
        f.predict(0.1, 1.0, 0.3)
        assert f.update(np.array([5.0 + 0.2 * k, 0.0]), np.array([0.04, 1e-5]))
    assert f.s[1] == pytest.approx(2.0, abs=0.3)
    sure = f.var[0]
    for _ in range(10):
        f.predict(0.1, 1.0, 0.3)
    assert f.x[0] == pytest.approx(11.0, abs=0.4) and f.var[0] > sure
    braking = SpeedFilter(np.array([0.5, -3.0]), np.diag([0.01, 0.1]), 0.0, 1e-5, 2.0)
    braking.predict(0.5, 1.0, 0.3)
    assert braking.x[0] == 0.0 and braking.s[1] == 0.0


def test_an_ambiguous_reading_counts_only_where_it_fits_the_drive():
    """Of a reading's candidate speeds, the one near the prediction pulls the filter to
    it and makes it surer; candidates that fit nowhere leave the prediction as it was."""
    f = SpeedFilter.start(np.array([25.0, 0.0]), np.array([1.0, 1e-4]), 2.0)
    f.associate(((8.0, 0.5), (25.8, 0.3), (40.0, 0.2)), 0.25, 0.0, 1e-4, 0.6, 45.0)
    assert f.x[0] == pytest.approx(25.6, abs=0.15) and f.var[0] < 0.5
    g = SpeedFilter.start(np.array([25.0, 0.0]), np.array([1.0, 1e-4]), 2.0)
    g.associate(((8.0, 0.6), (40.0, 0.4)), 0.25, 0.0, 1e-4, 0.6, 45.0)
    assert g.x[0] == pytest.approx(25.0, abs=1e-3) and g.var[0] == pytest.approx(1.0, rel=1e-3)


def test_readings_scatter_is_their_noise_about_a_smooth_drive():
    from twin.stages.ego import reading_scatter

    rng = np.random.default_rng(1)
    speeds = 10 + 0.3 * np.arange(200) + rng.normal(0, 0.5, 200)  # accelerating, noise 0.5 m/s
    assert reading_scatter(list(enumerate(speeds))) == pytest.approx(0.5, rel=0.15)
    assert reading_scatter([(0, 10.0), (1, 11.0), (2, 10.0), (3, 11.0)]) == 0.0  # too few triples
    assert reading_scatter([(0, 10.0), (2, 14.0), (4, 10.0), (6, 14.0), (8, 10.0)]) == 0.0  # not consecutive


def test_ground_plane_from_a_normal_is_the_camera_mounted_on_it():
    k = Intrinsics(700.0, 700.0, 600.0, 180.0, 1200, 370)
    tilted = Camera.mounted(k, 1.6, pitch=0.035, roll=-0.012)
    plane = GroundPlane.from_normal(Camera.mounted(k, 1.6), road_down(tilted), "mono")
    got = plane.camera
    assert got.pitch == pytest.approx(0.035, abs=1e-9) and got.roll == pytest.approx(-0.012, abs=1e-9)
    assert plane.as_scene() == {"pitch": 0.035, "roll": -0.012, "height": 1.6, "source": "mono"}


def test_the_smoothed_plane_is_as_sure_of_its_tilt_as_the_frames_agree():
    """The smoothed road plane starts as unsure as the calibrated one; frames whose tilt
    agrees to 1 mrad bring it to about ``sqrt(w / (2 - w))`` mrad; a frame far off raises
    it again."""
    from twin.stages.ego import smoothed_tilt_variance

    w, tilt = 0.2, (0.015**2, 0.015**2)
    for step in np.random.default_rng(0).choice([-1e-3, 1e-3], 60):
        tilt = smoothed_tilt_variance(*tilt, step, w)
    assert np.sqrt(tilt[0]) == pytest.approx(1e-3, rel=0.05)
    assert np.sqrt(tilt[1]) == pytest.approx(1e-3 * np.sqrt(w / (2 - w)), rel=0.1)
    jolted = smoothed_tilt_variance(*tilt, 0.02, w)
    assert jolted[0] > 50 * tilt[0] and jolted[1] > 2 * tilt[1]


def test_ego_stage_never_reads_a_still_car_as_reversing():
    """Standing still, the road does not move: the stage writes 0 m/s, never a negative
    speed from noise, with its uncertainty."""
    from twin.calib import Calibration
    from twin.stage import Context, FrameInput

    cam = Camera.mounted(Intrinsics(720.0, 720.0, 620.0, 185.0, 1240, 376), 1.65)
    prev, cur, _ = _road_pair(cam, 0.0, 0.0)
    cal = Calibration(cam)
    frames = [FrameInput(i, 0.1 * i, cal, load_image=lambda img=img: cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
              for i, img in enumerate((prev, cur))]
    out = Ego(EgoConfig(method="mono")).process(Context(frames[1], frames[0], {"objects": []}, {}))
    assert out["ego"]["speed"] == pytest.approx(0.0, abs=0.05) and out["ego"]["speed"] >= 0
    assert out["ego"]["source"] == "mono" and out["ego"]["speed_sigma"] > 0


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
    errors = []
    for f in (10, 20, 30, 40):  # one pair can be 0.6 m/s off (a few far features); the median is the check
        s0, s1 = sc.state(f), sc.state(f + 1)
        truth = sc.truth(s1)
        boxes = np.array([[o.box.x1, o.box.y1, o.box.x2, o.box.y2] for o in truth.objects])
        est = stereo_odometry(left.render(s1), right.render(s1), left.render(s0), cal, 0.1, boxes=boxes)
        assert est is not None and est.source == "stereo"
        assert est.yaw_rate == pytest.approx(truth.ego.yaw_rate, abs=0.03)
        errors.append(abs(est.speed - truth.ego.speed))
    assert np.median(errors) <= 0.5 and max(errors) <= 1.0


@pytest.mark.parametrize("method", ["auto", "mono"])
def test_kitti_odometry_ego_targets(method):
    """The issue's targets at about 15 m/s and 10 Hz, the poses withheld: median speed
    error <= 0.5 m/s and yaw rate error <= 0.01 rad/s, from the stereo pairs (auto) and
    from the left images alone (mono)."""
    from twin.eval import ego

    seq = data_path("kitti-odometry", "sequences", "02")
    m = ego.run(argparse.Namespace(data_dir=str(seq), synth_seed=None, method=method, quiet=True,
                                   frames=0, preset="small"))
    assert m["frames"] >= 8
    assert m["ego_speed_err_median"] <= 0.5
    assert m["yaw_rate_err_median"] <= 0.01
