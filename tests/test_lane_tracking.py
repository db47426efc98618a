"""Lanes across frames: the tracks' life (birth, death, ids), the ego motion carrying them,
the reported set (no crossings, unique ego sides), object boxes and placed vehicles."""

from __future__ import annotations

import numpy as np
import pytest

from twin.stages import lanes_geometry as lg
from twin.stages.lanes import LaneConfig, Lanes

from .test_lanes import camera, context, line, render


def fit(c0, c1=0.0, c2=0.0, x_start=4.0, x_end=40.0, support=0.5) -> lg.LaneFit:
    return lg.LaneFit(coeffs=np.array([c0, c1, c2]), x_start=x_start, x_end=x_end, support=support,
                      residual=0.02, paint=20.0, index=np.zeros(0, np.int64), confidence=0.8)


def run_frames(frames: list[list[lg.LaneFit]], tp: lg.TrackParams | None = None, motion=None):
    tp = tp or lg.TrackParams()
    tracks, next_id, out = [], 0, []
    for i, fits in enumerate(frames):
        tracks, next_id, report = lg.track_lanes(tracks, fits, next_id, tp, motion, fresh=i)
        out.append(report)
    return out


def test_a_lane_is_born_after_several_frames_and_keeps_its_id():
    tp = lg.TrackParams(min_hits=4, keep=3)
    # frame 0 starts the sequence (a still would show its lanes); a line appearing later
    # waits for four measurements
    frames = [[fit(1.8)]] + [[fit(1.8), fit(-1.8)] for _ in range(6)]
    out = run_frames(frames, tp)
    assert [len(r) for r in out] == [1, 1, 1, 1, 2, 2, 2]
    assert {t["id"] for r in out for t in r} == {0, 1}
    assert all(next(t for t in r if t["coeffs"][0] > 0)["id"] == 0 for r in out)


def test_a_flicker_never_gets_an_id_and_a_lost_lane_dies():
    tp = lg.TrackParams(min_hits=3, keep=2, keep_unborn=1)
    frames = [[fit(1.8)], [fit(1.8)], [fit(1.8)]] + [[fit(1.8)] + ([fit(5.0)] if i % 3 == 0 else []) for i in range(9)]
    frames += [[], [], [], []]
    out = run_frames(frames, tp)
    assert {t["id"] for r in out for t in r} == {0}  # a line seen one frame in three is never born
    # one seen two frames in three is (a dashed line is not found every frame)
    frames = [[fit(1.8)]] + [[fit(1.8)] + ([fit(5.0)] if i % 3 else []) for i in range(9)]
    assert {t["id"] for r in run_frames(frames, tp) for t in r} == {0, 1}
    assert [len(r) for r in out[-4:]] == [1, 1, 0, 0]  # coasts two frames, then gone


def test_a_line_seen_again_takes_its_id_back():
    tp = lg.TrackParams(min_hits=2, keep=2, remember=6)
    seen = [[fit(1.8), fit(-1.8)] for _ in range(4)]
    out = run_frames(seen + [[fit(1.8)]] * 4 + seen, tp)  # the right line hidden 4 frames
    right = [[t["id"] for t in r if t["coeffs"][0] < 0] for r in out]
    assert right[6] == [] and right[8] == right[0]  # not reported while lost, then the same id
    out = run_frames(seen + [[fit(1.8)]] * 8 + seen, tp)  # hidden longer than remembered
    right = [[t["id"] for t in r if t["coeffs"][0] < 0] for r in out]
    assert right[-1] and right[-1] != right[0]


def test_a_lane_left_unreported_keeps_its_id():
    # three lines right of the ego, two reported a side: the outermost waits with its id
    tp = lg.TrackParams(min_hits=2, keep=1, per_side=2)
    three = [fit(1.8), fit(-1.8), fit(-5.4), fit(-9.0)]
    out = run_frames([three] * 4 + [[fit(1.8), fit(-5.4), fit(-9.0)]] * 3, tp)
    first = {round(t["coeffs"][0]): t["id"] for t in out[3]}
    assert -9 not in first
    later = {round(t["coeffs"][0]): t["id"] for t in out[-1]}
    # born with the others in the first frame (id 3) while unreported, not born again
    assert later.get(-9) == 3 and 3 not in first.values()


def test_ego_motion_carries_the_tracks():
    # a straight line 2 m left; the ego turns left by 0.05 rad while driving 5 m: in the
    # new ego frame the line leans right (negative heading) and sits nearer at x = 10
    c, x0, x1 = lg.move_lane([2.0, 0.0, 0.0], 4.0, 40.0, 5.0, 0.05)
    assert c[1] == pytest.approx(-np.tan(0.05), abs=2e-3)
    assert x0 == pytest.approx(4.0 - 5.0, abs=0.2) and x1 == pytest.approx(40.0 - 5.0, abs=1.0)
    # driving straight on leaves a straight line where it was, only its range moves
    c, x0, _ = lg.move_lane([2.0, 0.0, 0.0], 4.0, 40.0, 3.0, 0.0)
    np.testing.assert_allclose(c, [2.0, 0.0, 0.0], atol=1e-9)
    assert x0 == pytest.approx(1.0)


def test_reported_lanes_do_not_cross_and_ego_sides_are_unique():
    a = lg.track_from(fit(1.8), 0, np.array([1.8, 0.0, 0.0]), 10, 0)
    b = lg.track_from(fit(1.2), 1, np.array([1.2, 0.1, 0.0]), 2, 1)  # coasting, crosses a at x = 6 m
    c = lg.track_from(fit(-1.8), 2, np.array([-1.8, 0.0, 0.0]), 10, 0)
    d = lg.track_from(fit(-5.4), 3, np.array([-5.4, 0.0, 0.0]), 10, 0)
    e = lg.track_from(fit(-9.0), 4, np.array([-9.0, 0.0, 0.0]), 10, 0)
    report = lg._tidy([a, b, c, d, e], lg.TrackParams(per_side=2))
    assert [t["id"] for t in report] == [0, 2, 3]  # b gave way to a; e is a third line on the right
    assert [t["side"] for t in report] == ["ego_left", "ego_right", "other"]


def test_lanes_end_before_a_placed_vehicle():
    lane = lg.track_from(fit(0.2, x_start=3.0, x_end=40.0), 0, np.array([0.2, 0.0, 0.0]), 5, 0)
    beside = lg.track_from(fit(-1.8, x_start=3.0, x_end=40.0), 1, np.array([-1.8, 0.0, 0.0]), 5, 0)
    short = lg.track_from(fit(0.0, x_start=3.0, x_end=40.0), 2, np.array([0.0, 0.0, 0.0]), 5, 0)
    car = np.array([[20.0, 0.0, 4.0, 1.8, 0.0]])  # centre x, y, length, width, yaw
    near_car = np.array([[5.0, 0.0, 4.0, 1.8, 0.0]])
    out = lg.end_at_vehicles([lane, beside], car)
    assert out[0]["x_end"] == pytest.approx(19.0, abs=0.3)  # the middle half starts 1 m before the centre
    assert out[1]["x_end"] == 40.0  # the line beside the car is untouched
    assert lg.end_at_vehicles([short], near_car) == []  # what is left is too short to report


def test_no_paint_is_read_inside_object_boxes():
    cam = camera()
    img = render(cam, [line(1.8), line(-1.8)])
    stage = Lanes(LaneConfig(track=False))
    free = stage.detect(img, cam)
    k = cam.intrinsics
    box = np.array([[0.0, k.height * 0.55, k.width / 2, k.height]])  # hides the left line's near part
    hidden = stage.detect(img, cam, box)
    s = hidden.region.scale
    rr, cc = hidden.pixels
    assert len(rr) < len(free.pixels[0])
    inside = (cc >= box[0, 0] * s - 1) & (cc <= box[0, 2] * s) & (rr >= box[0, 1] * s) & (rr <= box[0, 3] * s)
    assert not inside.any()
    assert (hidden.mask[int(box[0, 1] * s) + 1:, : int(box[0, 2] * s)] == 0).all()


def test_the_stage_takes_the_motion_from_the_scene_ego():
    cam = camera()
    stage = Lanes(LaneConfig())
    img = render(cam, [line(1.8), line(-1.8)])
    for i in range(3):
        out = stage.process(context(img, cam, i, scene={"ego": {"speed": 10.0, "yaw_rate": 0.0}}))
    assert len(out["lanes"]) == 2
    assert stage._motion(context(img, cam, 3, scene={"ego": {"speed": 10.0, "yaw_rate": 0.2}})) == \
        pytest.approx((1.0, 0.02))
    assert stage._motion(context(img, cam, 3, scene={})) is None


def test_the_measured_road_plane_places_the_paint_without_new_tables():
    # the road seen 0.6 degrees steeper than calibrated: the lanes come out where they
    # are on that plane, and the per-pixel tables stay those of the calibrated camera
    cam, tilted = camera(pitch=0.04), camera(pitch=0.05)
    img = render(tilted, [line(1.8), line(-1.8)])
    stage = Lanes(LaneConfig(track=False))
    stage.detect(img, cam)
    key = stage._region_key
    det = stage.detect(img, cam, ground=tilted)
    assert stage._region_key == key
    assert [round(f.coeffs[0], 1) for f in det.fits] == [1.8, -1.8]
    assert all(abs(f.coeffs[1]) < 0.01 for f in det.fits)  # parallel on the right plane
    flat = stage.detect(img, cam)  # on the calibrated plane the lines splay
    assert max(abs(f.coeffs[1]) for f in flat.fits) > 0.01
