import numpy as np
import pytest

from twin.stages.markings import MarkingTracker, Markings, MarkingsConfig, find_markings, off_lines, on_road, runs
from twin import marking_shapes as marks
from twin.eval.markings import score
from twin.stage import Context, FrameInput
from twin.synth import Renderer, Scenario


def paint_view(c: MarkingsConfig, items) -> np.ndarray:
    """A bird's-eye paint mask with each (kind, arrow, width, x, y) painted where it lies."""
    import cv2

    rows, cols = int(round((c.far - c.near) / c.resolution)), int(round(2 * c.half_width / c.resolution))
    view = np.zeros((rows, cols), np.uint8)
    for kind, arrow, width, x, y in items:
        for p in marks.shape(kind, arrow, width):
            ij = np.column_stack(((c.half_width - (y + p[:, 1])) / c.resolution, (c.far - (x + p[:, 0])) / c.resolution))
            cv2.fillPoly(view, [np.round(ij).astype(np.int32)], 1)
    return view > 0


def test_shapes_have_their_sizes():
    assert marks.footprint("stop_line", width=7.0) == pytest.approx((marks.STOP_LINE_DEPTH, 7.0))
    assert marks.footprint("arrow", "straight") == pytest.approx((marks.ARROW_LENGTH, 0.8))
    assert len(marks.crosswalk_shape(6.0)) == 6  # 0.5 m bars with 0.5 m gaps
    left, right = marks.extent(marks.arrow_shape("left")), marks.extent(marks.arrow_shape("right"))
    assert left[3] > 1.0 > -left[2] and right[2] < -1.0 < -right[3]  # the branch on its side
    poly = marks.to_ego(marks.shape("stop_line", width=2.0), [10.0, 1.0, 0.0], np.pi / 2)[0]
    assert np.ptp(poly[:, 0]) == pytest.approx(2.0) and np.ptp(poly[:, 1]) == pytest.approx(0.5)


def test_runs_lists_every_run_of_every_row():
    m = np.array([[0, 1, 1, 0, 1], [1, 0, 0, 0, 0]], bool)
    assert runs(m).tolist() == [[0, 1, 3], [0, 4, 5], [1, 0, 1]]


@pytest.mark.parametrize("arrow", marks.ARROWS)
def test_each_kind_is_found_where_it_lies(arrow):
    c = MarkingsConfig()
    items = [("stop_line", "none", 7.0, 20.0, 1.75), ("crosswalk", "none", 8.0, 25.0, 0.0), ("arrow", arrow, 3.5, 10.0, 0.0),
             ("arrow", "straight", 3.5, 10.0, 3.5)]
    found = find_markings(paint_view(c, items), c, {a: marks.raster(marks.arrow_shape(a), c.resolution)
                                                      for a in marks.ARROWS})
    kinds = sorted((m["kind"], m["arrow"]) for m in found)
    assert kinds == sorted([("stop_line", "none"), ("crosswalk", "none"), ("arrow", arrow), ("arrow", "straight")])
    for m in found:
        truth = min((t for t in items if t[0] == m["kind"] and (m["kind"] != "arrow" or t[1] == m["arrow"])),
                    key=lambda t: abs(t[4] - m["y"]))
        assert m["x"] == pytest.approx(truth[3], abs=0.15)
        assert m["y"] == pytest.approx(truth[4], abs=0.15 if m["kind"] == "arrow" else 0.3)


def test_lane_lines_dashes_and_bars_are_no_markings():
    c = MarkingsConfig()
    view = np.zeros((int((c.far - c.near) / c.resolution), int(2 * c.half_width / c.resolution)), bool)
    view[:, 165:168] = True  # a solid line, 0.15 m wide
    view[100:160, 235:238] = True  # a 3 m dash
    view[100:160, 280:293] = True  # a lone bar 0.65 m wide, 3 m long: no arrow, it has no head
    assert find_markings(view, c, {a: marks.raster(marks.arrow_shape(a), c.resolution) for a in marks.ARROWS}) == []


def test_only_paint_on_the_road_the_lines_bound_counts():
    lanes = [{"coeffs": [1.75, 0.0, 0.0], "style": "solid"}, {"coeffs": [-1.75, 0.0, 0.0], "style": "solid"}]
    assert on_road(lanes, 10.0, 0.0) and on_road(lanes, 10.0, 2.4)
    assert not on_road(lanes, 10.0, -4.0) and not on_road(lanes, 10.0, 4.0)
    assert on_road(lanes[:1], 10.0, -4.0)  # one line says nothing of the road's width
    lanes[0]["style"] = "dashed"  # another lane lies beyond it
    assert on_road(lanes, 10.0, 5.0) and not on_road(lanes, 10.0, 6.5)
    # an arrow lies in a lane's middle, not on its lines
    assert off_lines(lanes, 10.0, 0.0, 0.6) and not off_lines(lanes, 10.0, -1.5, 0.6)


def test_the_synthetic_world_paints_markings_only_when_asked():
    plain, painted = Scenario(0, "small"), Scenario(0, "small", markings=True)
    index = 30  # 3 s in: the first arrows are 10-20 m ahead
    assert plain.truth(plain.state(index)).markings == []
    truth = painted.truth(painted.state(index))
    assert {m.kind for m in truth.markings} >= {"arrow"}
    # the rest of the world is the same
    assert plain.truth(plain.state(index)).objects == truth.objects
    a = Renderer(plain.camera, plain).render(plain.state(index))
    b = Renderer(painted.camera, painted).render(painted.state(index))
    changed = np.any(a != b, axis=2)
    assert changed.any() and not changed[: int(plain.camera.horizon_v())].any()  # paint lies on the road


def test_the_stage_finds_the_painted_arrows_of_a_synthetic_drive():
    sc = Scenario(0, "kitti", markings=True)
    stage = Markings()
    for index in (19, 20):  # found in two frames: reported
        state = sc.state(index)
        truth = sc.truth(state)
        image = Renderer(sc.camera, sc).render(state)
        objects = [o.model_dump() | {"key": i} for i, o in enumerate(truth.objects)]
        frame = FrameInput(index, state.t, sc.calibration, load_image=lambda image=image: image)
        out = stage.process(Context(frame, None, {"objects": objects, "ego": truth.ego.model_dump()}))["markings"]
        if index == 19:
            assert out == []  # seen once: not yet
    near = [m for m in truth.markings if 5 < m.position[0] < 20 and m.kind == "arrow"]
    assert len(near) == 3  # three arrows 11 m ahead, one in each lane
    for m in near:
        hit = [f for f in out if f["kind"] == "arrow" and np.hypot(f["position"][0] - m.position[0],
                                                                    f["position"][1] - m.position[1]) < 1.0]
        assert hit and hit[0]["arrow"] == m.arrow and hit[0]["track_id"] is not None


def test_markings_are_followed_by_the_ego_motion():
    c = MarkingsConfig()
    tracker = MarkingTracker()
    ego = {"speed": 10.0, "yaw_rate": 0.0}

    def arrow(x):
        return {"kind": "arrow", "arrow": "left", "style": "none", "x": x, "y": 3.5, "length": 4.0, "width": 2.3,
                "score": 0.8}

    assert tracker.update([arrow(20.0)], 0.0, ego, c) == []
    (one,) = tracker.update([arrow(19.0)], 0.1, ego, c)  # 1 m nearer after 0.1 s at 10 m/s
    assert one["arrow"] == "left" and one["x"] == 19.0
    (carried,) = tracker.update([], 0.2, ego, c)  # missed: carried where the ego motion puts it
    assert carried["track_id"] == one["track_id"] and carried["x"] == pytest.approx(18.0)
    assert carried["score"] < one["score"]
    (again,) = tracker.update([arrow(17.0)], 0.3, ego, c)
    assert again["track_id"] == one["track_id"]
    assert tracker.update([], 0.35, ego, c, seen=lambda x, y: x > 20.0) == []  # gone out of view: not carried
    tracker.update([arrow(16.5)], 0.4, ego, c)
    assert tracker.update([], 0.45, None, c) == []  # without the ego's motion nothing is carried
    assert tracker.update([arrow(30.0)], 0.5, None, c) == []  # a new one: once is not enough
    (far,) = tracker.update([arrow(27.0)], 0.6, None, c)  # paired within the reach of any speed
    assert far["x"] == 27.0


def test_stills_report_what_they_find():
    sc = Scenario(0, "kitti", markings=True)
    state = sc.state(20)
    image = Renderer(sc.camera, sc).render(state)
    objects = [o.model_dump() | {"key": i} for i, o in enumerate(sc.truth(state).objects)]
    frame = FrameInput(0, 0.0, sc.calibration, still=True, load_image=lambda: image)
    out = Markings().process(Context(frame, None, {"objects": objects}))["markings"]
    assert {m["arrow"] for m in out} >= {"straight", "left"} and all(m["track_id"] is None for m in out)


def test_the_evaluation_pairs_by_kind_and_place_and_forgives_the_hidden():
    class Cam:
        def project_ego(self, p):
            return np.array([[100.0 * p[0][1] + 500, 300.0 - p[0][0]]]), np.array([True])

    car = {"box": {"x1": 400.0, "y1": 0.0, "x2": 600.0, "y2": 300.0}, "center": [8.0, 0.0, 0.7]}
    truth = [{"markings": [
        {"kind": "arrow", "arrow": "left", "position": [12.0, 3.5, 0.0], "width": 2.3},
        {"kind": "stop_line", "arrow": "none", "position": [20.0, 0.0, 0.0], "width": 7.0},  # behind the car
    ], "objects": [car]}]
    found = [{"markings": [
        {"kind": "arrow", "arrow": "straight", "position": [12.4, 3.3, 0.0]},
        {"kind": "stop_line", "arrow": "none", "position": [20.3, 2.0, 0.0]},
        {"kind": "crosswalk", "arrow": "none", "position": [15.0, 0.0, 0.0]},
    ]}]
    out = score(truth, found, Cam(), 5.0, 25.0)
    assert out["arrow_recall"] == 1.0 and out["arrow_accuracy"] == 0.0
    assert out["stop_line_true"] == 0 and out["stop_line_precision"] is None  # found behind the car: neither
    assert out["crosswalk_precision"] == 0.0


def test_a_stop_line_parted_by_a_car_is_one_and_a_bright_edge_is_none():
    c = MarkingsConfig()
    templates = {a: marks.raster(marks.arrow_shape(a), c.resolution) for a in marks.ARROWS}
    paint = paint_view(c, [("stop_line", "none", 8.0, 15.0, 0.0)])
    paint[:, 170:230] = False  # a car on it hides its middle
    view = np.where(paint, 200.0, 90.0).astype(np.float32)
    valid = np.ones_like(paint)
    valid[:, 170:230] = False
    (line,) = find_markings(paint, c, templates, view, valid)
    assert line["kind"] == "stop_line" and line["width"] == pytest.approx(8.0, abs=0.1)
    assert line["y"] == pytest.approx(0.0, abs=0.1)
    # a sidewalk's bright edge along a dark car's body: bright beyond it too, so no paint bar
    view[:] = 90.0
    view[:200, 250:320] = 170.0  # the sidewalk, up to row 200 ...
    view[200:, 250:320] = 20.0  # ... and the car below it
    edge = np.zeros_like(paint)
    edge[190:200, 250:320] = True  # where the sidewalk stands out of the dark car's mean
    assert find_markings(edge, c, templates, view, np.ones_like(paint)) == []


@pytest.mark.parametrize("dist", [(0.0, 0.0, 0.0, 0.0, 0.0), (-0.3, 0.1, 0.0, 0.0, 0.0)])
def test_the_view_puts_paint_where_it_lies_through_any_lens(dist):
    import cv2

    from twin.stages.markings import bird_view
    from twin.geometry import Camera, Intrinsics

    k = Intrinsics(fx=700.0, fy=700.0, cx=640.0, cy=360.0, width=1280, height=720, dist=dist)
    cam = Camera.mounted(k, 1.5, pitch=0.03)
    image = np.full((720, 1280), 80, np.uint8)
    spot = np.array([[12.0, -3.0, 0.0]])  # on the road, 12 m ahead, 3 m right: where the lens bends
    uv, _ = cam.project_ego(spot)
    cv2.circle(image, tuple(int(round(v)) for v in uv[0]), 6, 255, -1)
    c = MarkingsConfig()
    view, valid = bird_view(image, cam, np.zeros((0, 4)), c)
    i, j = np.nonzero(valid & (view > 160))  # the spot, smeared along the road by the view
    assert c.far - i.mean() * c.resolution == pytest.approx(12.0, abs=0.15)
    assert c.half_width - j.mean() * c.resolution == pytest.approx(-3.0, abs=0.1)


def test_a_view_that_ends_before_it_starts_is_refused():
    from twin.errors import InputError

    with pytest.raises(InputError, match="near 40 m, far 30 m"):
        Markings(MarkingsConfig(near=40.0))


def test_a_us_crosswalk_is_two_lines_across_the_road_and_the_stop_line_before_it_stays_one():
    c = MarkingsConfig()
    templates = {a: marks.raster(marks.arrow_shape(a), c.resolution) for a in marks.ARROWS}
    assert [len(marks.crosswalk_shape(8.0, s)) for s in marks.CROSSWALK_STYLES] == [8, 2]
    paint = paint_view(c, [("stop_line", "none", 7.0, 14.0, 1.75)])
    for p in marks.shape("crosswalk", width=10.0, style="lines"):  # its middle 3 m beyond the stop line
        ij = np.column_stack(((c.half_width - (1.0 + p[:, 1])) / c.resolution, (c.far - (17.0 + p[:, 0])) / c.resolution))
        import cv2

        mask = np.zeros(paint.shape, np.uint8)
        cv2.fillPoly(mask, [np.round(ij).astype(np.int32)], 1)
        paint |= mask > 0
    found = sorted(find_markings(paint, c, templates), key=lambda m: m["x"])
    assert [(m["kind"], m["style"]) for m in found] == [("stop_line", "none"), ("crosswalk", "lines")]
    assert found[0]["x"] == pytest.approx(14.0, abs=0.1) and found[1]["x"] == pytest.approx(17.0, abs=0.1)
    assert found[1]["length"] == pytest.approx(marks.LINE_PITCH + marks.LINE_DEPTH, abs=0.1)


def test_mph_worlds_paint_us_crosswalks():
    for seed in range(8):
        sc = Scenario(seed, "small", markings=True)
        walks = [m for m in sc.paint(0) if m.kind == "crosswalk"]
        assert [m.style for m in walks] == ["lines" if sc.unit == "mph" else "bars"]


def test_parts_of_one_line_become_one_track_and_a_us_crosswalks_line_is_no_stop_line():
    c = MarkingsConfig()
    tracker = MarkingTracker()
    ego = {"speed": 0.0, "yaw_rate": 0.0}

    def bar(kind, x, y, width, style="none"):
        return {"kind": kind, "arrow": "none", "style": style, "x": x, "y": y, "length": 0.5, "width": width,
                "score": 0.9}

    parts = [bar("stop_line", 15.0, 3.0, 3.0), bar("stop_line", 15.1, -1.0, 2.0)]  # parted by a car
    tracker.update([parts[0]], 0.0, ego, c)
    tracker.update([parts[1]], 0.1, ego, c)  # too far across to pair: a second track, then joined
    (line,) = tracker.update(parts, 0.2, ego, c)
    assert line["width"] == pytest.approx(6.5) and line["y"] == pytest.approx(1.25)  # from -2 to 4.5 m
    walk = bar("crosswalk", 20.0, 1.0, 8.0, "lines")
    near_line = bar("stop_line", 20.0 - marks.LINE_PITCH / 2, 1.0, 8.0)
    for t in (0.3, 0.4):
        out = tracker.update([walk, near_line], t, ego, c)
    assert sorted((m["kind"], round(m["x"])) for m in out) == [("crosswalk", 20), ("stop_line", 15)]


def test_a_stop_line_seen_only_between_waiting_cars_is_found_and_short_bars_on_open_road_are_not():
    c = MarkingsConfig()
    templates = {a: marks.raster(marks.arrow_shape(a), c.resolution) for a in marks.ARROWS}
    paint = paint_view(c, [("stop_line", "none", 9.0, 20.0, 0.0)])
    valid = np.ones_like(paint)
    for j0 in (130, 186, 242):  # three cars on the line, 1.8 m wide each: 0.8 m of paint shows between them
        paint[:, j0:j0 + 36] = False
        valid[:, j0:j0 + 36] = False
    view = np.where(paint, 200.0, 90.0).astype(np.float32)
    (line,) = find_markings(paint, c, templates, view, valid)
    assert line["kind"] == "stop_line" and line["x"] == pytest.approx(20.0, abs=0.1)
    # the same short bars with open road between them: no line
    open_road = np.ones_like(paint)
    assert find_markings(paint, c, templates, np.where(paint, 200.0, 90.0).astype(np.float32), open_road) == []
