import json
import pickle

import numpy as np
import pytest

from twin.geometry import Camera, Intrinsics
from twin.kitti import FRAME_INTERVAL
from twin.lifting import measurement_cov
from twin.stages.box_depth import box_statistic_sigma
from twin.stages.box_flow import BoxMotion
from twin.stages.motion import (Fit, MotionClassifier, MotionConfig, decide, draw_motion, fit_velocity, label,
                                scale_cov, scale_estimate, speed_significance, unexplained_velocity,
                                visible_face_depth)

from .conftest import data_path
from .golden import assert_golden

ORIGIN = np.array([0.0, 0.0])


def drive(clf, frames, ego_speed, world_xy, cls="car", noise=0.0, dt=0.1, seed=0, flow=None, scale=1.0, ego=None,
          stereo=None):
    """Feed one track; ``world_xy(t)`` its world position, lifted ``scale`` times too far
    from the camera; ``ego(i)`` the frame's ego motion (default: ``ego_speed``, straight);
    ``stereo``: the relative noise of a stereo depth of the track in every frame (None:
    no stereo); returns the labels per frame."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(frames):
        t = i * dt
        clf.advance(t, {"speed": ego_speed, "yaw_rate": 0.0} if ego is None else ego(i))
        p = (np.asarray(world_xy(t)) - [ego_speed * t, 0.0]) * scale  # ego frame, straight road
        z = p + rng.normal(0, noise * max(p[0], 1.0), 2) * [1.0, 0.1]
        fv = flow(t) if flow else None
        ratio = None
        if stereo is not None:  # ln(lifted / stereo depth): the scale plus the stereo depth's noise
            ratio = (np.log(scale) + rng.normal(0, stereo), stereo**2, 0.03)
        tm = clf.update(1, cls, t, z, measurement_cov(z, ORIGIN, 0.05), fv, scale=ratio)
        out.append(label(tm))
    return out


def test_parked_car_passed_by_the_ego_is_parked():
    labels = drive(MotionClassifier(MotionConfig()), 30, 12.0, lambda t: (40.0, -4.0), noise=0.01)
    assert labels[0] == "unknown" and set(labels[3:]) == {"parked"}


def test_slow_car_ahead_driving_with_the_ego_is_moving():
    # the Einstein report's failure case: almost no image motion, yet 10.4 m/s in the world
    labels = drive(MotionClassifier(MotionConfig()), 30, 10.0, lambda t: (18.0 + 10.4 * t, 0.0), noise=0.01)
    assert set(labels[3:]) == {"moving"}


def test_stopped_after_moving_with_hysteresis():
    def x(t):  # brakes from 8 m/s to rest at t = 2 s, stays
        return (20.0 + (8.0 * t - 2.0 * t * t if t < 2.0 else 8.0), 0.0)

    labels = drive(MotionClassifier(MotionConfig()), 50, 0.0, x, noise=0.005)
    assert labels[10] == "moving"
    assert labels[-1] == "stopped"
    # hysteresis: once moving, no flicker while it slows down
    first_rest = next(i for i, s in enumerate(labels) if s == "stopped")
    assert all(s == "moving" for s in labels[5:first_rest])
    assert all(s == "stopped" for s in labels[first_rest:])


def test_people_at_rest_are_stopped_and_walkers_moving():
    assert drive(MotionClassifier(MotionConfig()), 20, 8.0, lambda t: (20.0, -6.0), cls="person")[-1] == "stopped"
    assert drive(MotionClassifier(MotionConfig()), 20, 8.0, lambda t: (20.0 + 1.4 * t, -6.0),
                 cls="person")[-1] == "moving"


def test_flow_evidence_decides_a_new_track_early():
    flow = lambda t: (np.array([10.0, 0.0]), np.eye(2) * 0.5)  # noqa: E731
    labels = drive(MotionClassifier(MotionConfig()), 3, 10.0, lambda t: (18.0 + 10.0 * t, 0.0), flow=flow)
    assert labels[1] == "moving"  # from the first frame pair's flow, before 3 positions exist


def test_contradicting_flow_is_dropped():
    clf = MotionClassifier(MotionConfig())
    bad = lambda t: (np.array([-9.0, 0.0]), np.eye(2) * 0.05) if t > 0.5 else None  # noqa: E731
    labels = drive(clf, 20, 10.0, lambda t: (30.0, 3.0), flow=bad, noise=0.005)
    assert labels[-1] == "parked"


def test_without_ego_motion_state_is_unknown():
    clf = MotionClassifier(MotionConfig())
    for i in range(10):
        clf.advance(i * 0.1, None)
        tm = clf.update(1, "car", i * 0.1, np.array([20.0, 0.0]), np.eye(2) * 0.1)
    assert label(tm) == "unknown"


def test_fit_velocity_and_variance_factor():
    pos = [(t, np.array([2.0 * t, 1.0]), np.eye(2) * 0.25) for t in np.arange(0.0, 1.0, 0.1)]
    f = fit_velocity(0.9, pos)
    np.testing.assert_allclose(f.v, [2.0, 0.0], atol=1e-9)
    g = fit_velocity(0.9, pos, prior_dof=4.0)  # exact data: the residuals shrink the covariance
    assert g.cov[0, 0] < f.cov[0, 0] and g.significance > f.significance


def test_state_round_trip():
    c1 = MotionClassifier(MotionConfig())
    drive(c1, 8, 10.0, lambda t: (20.0 + 12 * t, 0.0))
    c2 = MotionClassifier(MotionConfig())
    c2.load(pickle.loads(pickle.dumps(c1.state())))
    assert c2.tracks[1].state == c1.tracks[1].state and np.allclose(c2.pose, c1.pose)


def test_surface_depth_is_nearer_than_the_centre():
    cam = Camera.mounted(Intrinsics(700.0, 700.0, 620.0, 190.0, 1242, 375), 1.65)
    z = visible_face_depth(cam, [20.0, 0.0, 0.75], [4.0, 1.6, 1.5], 0.0)
    assert z == pytest.approx(18.0, abs=0.05)


def test_golden_motion_arrows():
    img = np.full((180, 320, 3), 90, np.uint8)
    objs = [{"track_id": 1, "box": {"x1": 40, "y1": 80, "x2": 110, "y2": 130}, "motion": "moving"},
            {"track_id": 2, "box": {"x1": 180, "y1": 90, "x2": 230, "y2": 125}, "motion": "parked"},
            {"track_id": 3, "box": {"x1": 250, "y1": 60, "x2": 300, "y2": 140}, "motion": "stopped"},
            {"track_id": 4, "box": {"x1": 140, "y1": 20, "x2": 170, "y2": 50}, "motion": "unknown"}]
    flows = {1: BoxMotion(50, np.array([3.0, -1.0]), np.array([4.0, -2.0]), float(np.arctan2(2.0, 4.0)), 0.1,
                          residual=np.array([4.0, -2.0])),
             2: BoxMotion(30, np.zeros(2), np.array([0.2, 0.1]), None, 0.01, residual=np.array([0.2, 0.1]))}
    assert_golden("motion/arrows", draw_motion(img, objs, flows), tol=1.0)


def test_kitti_tracking_state_accuracy_target(tmp_path):
    """The issue's target: >= 0.90 moving/parked accuracy on replayed KITTI tracking labels
    (cars within 40 m, ground truth world speed > 0.5 m/s), from the tracks alone."""
    import argparse

    from twin.eval import motion

    root = data_path("kitti-tracking", "training")
    args = argparse.Namespace(synth_seed=None, data_dir=str(root), sequences=None, max_range=40.0,
                              frame_interval=FRAME_INTERVAL, quiet=True, boxes="gt")
    m = motion.run(args)
    assert m["state_accuracy"] >= 0.90
    assert m["state_coverage"] >= 0.95
    assert m["state_accuracy"] > m["tracker_state_accuracy"]


def test_cli_motion_eval_synthetic(tmp_path, capsys):
    from twin.cli import main

    assert main(["eval", "motion", "--synth-seed", "3", "--frames", "25", "--quiet"]) == 0
    m = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert m["state_count"] > 50 and 0.0 <= m["state_accuracy"] <= 1.0
    assert m["state_accuracy_by_label"]["moving"] >= 0.8


def test_speed_significance_is_along_the_velocity():
    # forward 3 ± 3 m/s, sideways 0.5 ± 0.05: the precise sideways drift must not make it significant
    v, C = np.array([3.0, 0.5]), np.diag([9.0, 0.0025])
    assert float(np.sqrt(v @ np.linalg.solve(C, v))) > 10  # the Mahalanobis norm would call it moving
    assert speed_significance(v, C) == pytest.approx(1.0, rel=0.05)
    assert speed_significance(np.zeros(2), C) == 0.0
    assert Fit(v, C, 3, 0).significance == speed_significance(v, C)


def test_correlated_flows_count_once_and_the_scale_error_does_not_average():
    flows = [(t, np.array([3.0, 0.0]), np.eye(2) * 4.0) for t in np.arange(0.0, 1.0, 0.1)]
    indep = fit_velocity(0.9, [], flows)
    same = fit_velocity(0.9, [], flows, flow_correlation=1.0)
    assert indep.cov[0, 0] == pytest.approx(0.4)  # ten independent ones
    assert same.cov[0, 0] == pytest.approx(4.0)  # fully correlated: as one
    S = scale_cov(np.array([10.0, 0.0]), 0.06)
    np.testing.assert_allclose(S, [[0.36, 0.0], [0.0, 0.0]])
    pos = [(t, np.array([20.0, 1.0]), np.eye(2) * 1e-4) for t in np.arange(0.0, 1.0, 0.1)]
    f = fit_velocity(0.9, pos, extra_cov=S)
    assert f.cov[0, 0] == pytest.approx(0.36, abs=1e-3) and f.cov[1, 1] < 1e-3


def test_unexplained_velocity_of_a_scale_slide():
    e, C = np.array([10.0, 0.0]), np.eye(2)
    # a van lifted 29 % too near slides forward at 2.9 m/s: fully explained
    np.testing.assert_allclose(unexplained_velocity(np.array([2.9, 0.0]), C, e, 0.35, 0.1), [0.0, 0.0], atol=1e-12)
    # beyond the interval only the rest is left; sideways motion is never explained
    np.testing.assert_allclose(unexplained_velocity(np.array([10.4, 0.3]), C, e, 0.35, 0.1), [6.9, 0.3])
    np.testing.assert_allclose(unexplained_velocity(np.array([-3.0, 0.0]), C, e, 0.35, 0.1), [-2.0, 0.0])
    np.testing.assert_allclose(unexplained_velocity(np.array([2.0, 1.0]), C, np.zeros(2), 0.35, 0.1), [2.0, 1.0])
    fit = Fit(np.array([2.9, 0.0]), np.eye(2) * 0.01, 10, 0)
    assert decide(None, fit, 2.0, 1.4, 2.0, 1.0) == "moving"
    assert decide(None, fit, 2.0, 1.4, 2.0, 1.0, onset=np.zeros(2)) == "rest"
    assert decide("moving", fit, 2.0, 1.4, 2.0, 1.0, onset=np.zeros(2)) == "moving"  # coming to rest: the fit


def test_parked_van_lifted_too_near_stays_parked():
    """A van lifted with the car prior reads about 29 % too near: at rest it appears to
    drive along with the ego at 0.29 of its speed, in every frame the same."""
    labels = drive(MotionClassifier(MotionConfig()), 30, 10.0, lambda t: (45.0, -3.0), noise=0.005, scale=0.71)
    assert set(labels[3:]) == {"parked"}


def test_car_moving_slowly_ahead_of_a_stopped_ego_is_moving():
    # the scale interval scales with the ego's speed: with the ego at rest nothing is explained away
    labels = drive(MotionClassifier(MotionConfig()), 30, 0.0, lambda t: (15.0 + 2.5 * t, 0.0), noise=0.005)
    assert labels[-1] == "moving"


def test_flow_biased_alike_in_every_frame_does_not_make_a_parked_car_move():
    # dense flow on a weakly textured body: +3 m/s, the same in every frame, each claimed to ±2 m/s
    flow = lambda t: (np.array([3.0, 0.3]), np.diag([4.0, 0.05]))  # noqa: E731
    labels = drive(MotionClassifier(MotionConfig()), 30, 10.0, lambda t: (40.0, -3.0), noise=0.005, flow=flow)
    assert set(labels[3:]) == {"parked"}


def test_a_frame_without_ego_motion_keeps_the_history():
    clf = MotionClassifier(MotionConfig())
    ego = lambda i: None if i == 5 else {"speed": 10.0, "yaw_rate": 0.0}  # noqa: E731
    drive(clf, 8, 10.0, lambda t: (30.0, 3.0), noise=0.005, ego=ego)
    assert len(clf.tracks[1].positions) == 8
    clf2 = MotionClassifier(MotionConfig(ego_hold=0.0))
    drive(clf2, 8, 10.0, lambda t: (30.0, 3.0), noise=0.005, ego=ego)
    assert len(clf2.tracks[1].positions) == 2  # the world frame was lost at frame 5


@pytest.mark.parametrize("scale", [0.92, 1.0, 1.08])
def test_stereo_scale_tells_a_walker_along_the_road_from_a_person_at_rest(scale):
    """With the ego at 10 m/s, a person walking along at 1.4 m/s lifted 8 % too far moves
    like one at rest lifted 6 % too near: lifting alone cannot tell, stereo depths can."""
    walk = lambda t: (25.0 + 1.4 * t, -4.0)  # noqa: E731
    stand = lambda t: (25.0, -4.0)  # noqa: E731
    if scale > 1.0:  # the ambiguous case: without stereo, the walker reads as at rest
        assert drive(MotionClassifier(MotionConfig()), 30, 10.0, walk, "person", 0.01, scale=scale)[-1] == "stopped"
    assert drive(MotionClassifier(MotionConfig()), 30, 10.0, walk, "person", 0.01, scale=scale,
                 stereo=0.04)[-1] == "moving"
    labels = drive(MotionClassifier(MotionConfig()), 30, 10.0, stand, "person", 0.01, scale=scale, stereo=0.04)
    assert set(labels[5:]) == {"stopped"}


def test_lifted_walker_along_the_road_is_moving_without_stereo():
    """People's range scale error is the measured 6 %, not their wider height prior's
    7.5 %: with the ego at 10 m/s, a person walking along at 1.3 m/s and lifted right is
    moving from lifting alone, and one at rest stays stopped."""
    clf = MotionClassifier(MotionConfig())
    assert clf.scale_sigma("person") == clf.scale_sigma("car") == MotionConfig().scale_sigma
    assert clf.scale_sigma("truck") > MotionConfig().scale_sigma  # pickups to box trucks
    walk = lambda t: (25.0 + 1.3 * t, -4.0)  # noqa: E731
    assert drive(MotionClassifier(MotionConfig()), 30, 10.0, walk, "person", 0.01)[-1] == "moving"
    labels = drive(MotionClassifier(MotionConfig()), 30, 10.0, lambda t: (25.0, -4.0), "person", 0.01)
    assert set(labels[5:]) == {"stopped"}


def test_scale_estimate_shrinks_the_prior_and_drops_contradicting_stereo():
    ratios = [(0.1 * i, 0.05, 0.03**2) for i in range(20)]
    mean, sigma = scale_estimate(ratios, 0.075, 0.6, 0.03)
    assert 0.03 < mean < 0.05 and sigma < 0.04  # pulled towards the measured 5 %, far surer than 7.5 %
    assert scale_estimate([], 0.075, 0.6) is None
    # stereo 40 % off a class that varies by 7.5 %: it saw something else (an occluder)
    assert scale_estimate([(0.0, 0.4, 0.03**2)] * 20, 0.075, 0.6, 0.03) is None
    # cars include vans, lifted up to 35 % too near: that is no contradiction
    assert scale_estimate([(0.0, -0.25, 0.03**2)] * 20, 0.06, 0.6, 0.03, allowed=(-0.35, 0.1)) is not None
    # correlated ratios: twenty of them are worth less than twenty independent ones
    one = scale_estimate(ratios[:1], 1.0, 0.6)[1]
    assert scale_estimate(ratios, 1.0, 0.6)[1] > one / np.sqrt(20)


def test_box_statistic_sigma_falls_with_the_independent_blocks():
    assert box_statistic_sigma(1.0, (0, 0, 4, 4), scale=1.0, block_size=5) == 1.0  # less than a block
    assert box_statistic_sigma(1.0, (0, 0, 100, 100), scale=0.5, block_size=5) == pytest.approx(0.1)
