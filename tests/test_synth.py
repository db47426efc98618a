"""twin synth: determinism, schema validity and the physical consistency of its truth."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from twin import calib as twin_calib
from twin.geometry import Camera, Intrinsics, rot_z
from twin.schema import Frame, load_frame
from twin.synth import Renderer, Scenario, synthesize
from twin.synth import world as W
from twin.vocab import COCO_KEYPOINTS, DASH_LENGTH, DASH_PERIOD

FRAMES = 40  # 4 s at 10 frames/s: the indicator blinks six times, the braking car brakes


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "seq"
    synthesize(out, frames=FRAMES, seed=0, preset="small")
    return out


def _frame(seq, i) -> Frame:
    return load_frame(seq / "truth" / f"{i:06d}.json")


def _image(seq, i, side="left") -> np.ndarray:
    return cv2.imread(str(seq / side / f"{i:06d}.png"))


def _camera(frame: Frame) -> Camera:
    k = frame.camera.intrinsics
    return Camera(Intrinsics(k.fx, k.fy, k.cx, k.cy, k.width, k.height), np.array(frame.camera.T_ego_cam))


def _obj(frame: Frame, track_id: int):
    return next((o for o in frame.objects if o.track_id == track_id), None)


def _lamp_pixel(scenario: Scenario, index: int, track_id: int, tag: str) -> np.ndarray:
    """Pixel of the centre of the (first) lamp polygon tagged ``tag`` of an actor."""
    inst = scenario.state(index).find(track_id)
    i = inst.mesh.tags.index(tag)
    c = inst.to_ego(inst.mesh.polygon(i).mean(axis=0))
    uv, ok = scenario.camera.project_ego(c)
    assert ok[0]
    return uv[0]


def _patch(img: np.ndarray, uv: np.ndarray, r: int = 1) -> np.ndarray:
    u, v = int(round(uv[0])), int(round(uv[1]))
    return img[v - r:v + r + 1, u - r:u + r + 1].reshape(-1, 3)


# ----------------------------------------------------------------------------- files


def test_layout_and_determinism(tmp_path):
    a = synthesize(tmp_path / "a", frames=2, seed=1)
    b = synthesize(tmp_path / "b", frames=2, seed=1)
    c = synthesize(tmp_path / "c", frames=2, seed=2)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert [str(p) for p in files] == [
        "calib.yaml", "left/000000.png", "left/000001.png", "right/000000.png", "right/000001.png",
        "synth.json", "truth/000000.json", "truth/000001.json"]
    for p in files:
        assert (a / p).read_bytes() == (b / p).read_bytes(), p
    assert (a / "left/000000.png").read_bytes() != (c / "left/000000.png").read_bytes()
    assert (a / "truth/000001.json").read_bytes() != (c / "truth/000001.json").read_bytes()
    meta = json.loads((a / "synth.json").read_text())
    assert {k: meta[k] for k in ("seed", "preset", "frames", "fps", "width", "height")} == \
        {"seed": 1, "preset": "small", "frames": 2, "fps": 10.0, "width": 640, "height": 360}
    assert meta["generator_version"] == W.GENERATOR_VERSION


def test_truth_validates_and_matches_calibration(seq):
    cal = twin_calib.load(seq / "calib.yaml")
    k = cal.camera.intrinsics
    assert (k.width, k.height, k.fx, k.cx, k.cy) == (640, 360, 500.0, 322.5, 178.0)
    assert cal.baseline == pytest.approx(0.54)
    assert cal.camera.height == pytest.approx(1.65)
    assert cal.camera.pitch == pytest.approx(0.02)
    for i in range(FRAMES):
        f = Frame.model_validate_json((seq / "truth" / f"{i:06d}.json").read_bytes())
        assert f.index == i and f.timestamp == pytest.approx(i / 10)
        assert f.image == f"left/{i:06d}.png" and (seq / f.image).is_file()
        assert f.ego.source == "synthetic" and f.ego.speed == pytest.approx(10.0)
        assert np.allclose(np.array(f.camera.T_ego_cam), cal.camera.T_ego_cam)
        assert f.camera.baseline == pytest.approx(0.54)
        img = _image(seq, i)
        assert img.shape == (360, 640, 3)
        assert _image(seq, i, "right").shape == img.shape
        for o in f.objects:
            assert o.track_id is not None and o.box is not None
            assert 0 <= o.box.x1 < o.box.x2 <= 639 and 0 <= o.box.y1 < o.box.y2 <= 359
            assert math.hypot(o.center[0], o.center[1]) <= W.TRUTH_RANGE
            if o.cls == "person":
                assert [kp.name for kp in o.keypoints] == list(COCO_KEYPOINTS)


# ----------------------------------------------------------------------------- geometry


def test_centres_project_inside_boxes(seq):
    checked = 0
    for i in range(0, FRAMES, 3):
        f = _frame(seq, i)
        cam = _camera(f)
        for o in f.objects + f.traffic_lights + f.signs:
            p = getattr(o, "center", None) or o.position
            uv, ok = cam.project_ego(np.array(p))
            u, v = uv[0]
            b = o.box
            if getattr(o, "truncated", False) and not (0 <= u <= 639 and 0 <= v <= 359):
                continue
            assert ok[0] and b.x1 <= u <= b.x2 and b.y1 <= v <= b.y2, (i, o.track_id)
            checked += 1
    assert checked > 50


def test_object_pose_and_velocity_are_consistent(seq):
    f0, f1 = _frame(seq, 20), _frame(seq, 21)
    yaw_rate = f0.ego.yaw_rate
    for o in f0.objects:
        if o.cls == "person":
            continue
        o1 = _obj(f1, o.track_id)
        if o1 is None:
            continue
        # ego motion over 0.1 s: translate by the ego displacement along the arc and rotate
        dt = 0.1
        dpsi = yaw_rate * dt
        if abs(yaw_rate) > 1e-12:
            ego = np.array([math.sin(dpsi), 1 - math.cos(dpsi)]) * (10.0 / yaw_rate)
        else:
            ego = np.array([10.0 * dt, 0.0])
        world_disp = np.array(o1.center[:2]) @ rot_z(dpsi)[:2, :2].T + ego - np.array(o.center[:2])
        assert np.allclose(world_disp, np.array(o.velocity[:2]) * dt, atol=0.05), o.track_id
        assert o.speed == pytest.approx(math.hypot(*o.velocity[:2]), abs=1e-3)
        if o.motion == "parked":
            assert o.speed == 0 and o.brake == "off"


def test_lane_points_land_on_paint(seq):
    for i in (0, 7, 15, 33):
        f = _frame(seq, i)
        cam = _camera(f)
        img = _image(seq, i)
        ycc = cv2.cvtColor(img, cv2.COLOR_BGR2YCrCb).astype(float)
        asphalt = np.median(ycc[340:, 250:400, 0])
        s_ego = 10.0 * f.timestamp
        hits = 0
        for lane in f.lanes:
            assert len(lane.points) >= 25 and lane.confidence == 1.0
            x = np.array([p[0] for p in lane.points])
            y = np.array([p[1] for p in lane.points])
            c0, c1, c2 = lane.coeffs
            assert np.allclose(c0 + c1 * x + c2 * x * x, y, atol=0.02)
            uv, ok = cam.project_ego(np.array(lane.points))
            for j, (p, good) in enumerate(zip(uv, ok)):
                ds = 3.0 + 2.0 * j
                if not good or ds > 22 or not (2 <= p[0] <= 637 and 2 <= p[1] <= 357):
                    continue
                if any(o.box.x1 - 2 <= p[0] <= o.box.x2 + 2 and o.box.y1 - 2 <= p[1] <= o.box.y2 + 2
                       for o in f.objects):
                    continue  # possibly hidden by a vehicle
                if lane.style == "dashed":
                    phase = (s_ego + ds) % DASH_PERIOD
                    if not 0.4 < phase < DASH_LENGTH - 0.4:
                        continue
                px = ycc[int(round(p[1])), int(round(p[0]))]
                assert px[0] > asphalt + 40, (i, lane.id, j, px, asphalt)
                if lane.color == "yellow":
                    assert px[2] < 110, (i, lane.id, j, px)  # Cb low: yellow
                hits += 1
        assert hits >= 8


def test_stereo_disparity_matches_depth(seq):
    for i in (0, 12, 25, 38):
        f = _frame(seq, i)
        o = _obj(f, 1)  # lead car, straight ahead
        cam = _camera(f)
        rear = np.array(o.center) - rot_z(o.yaw) @ np.array([o.size[0] / 2, 0, 0])
        z = cam.ego_to_cam(rear)[0, 2]
        expected = cam.intrinsics.fx * f.camera.baseline / z
        left, right = _image(seq, i), _image(seq, i, "right")
        b = o.box
        y0, y1 = int(b.y1 + 0.5 * (b.y2 - b.y1)), int(b.y2 - 0.15 * (b.y2 - b.y1))
        x0, x1 = int(b.x1) + 2, int(b.x2) - 2
        tpl = left[y0:y1, x0:x1]
        lo = max(0, x0 - int(expected) - 15)
        strip = right[y0:y1, lo:x1]
        res = cv2.matchTemplate(strip, tpl, cv2.TM_SQDIFF)[0]
        k = int(np.argmin(res))
        if 0 < k < len(res) - 1:  # parabolic sub-pixel refinement
            a, c, e = res[k - 1], res[k], res[k + 1]
            k = k + 0.5 * (a - e) / (a - 2 * c + e)
        disparity = x0 - (lo + k)
        assert disparity == pytest.approx(expected, abs=1.0), (i, disparity, expected)


# ----------------------------------------------------------------------------- lamps


def test_brake_lamps_light_up_when_braking(seq):
    sc = Scenario(0, "small")
    on, off = [], []
    for i in range(FRAMES):
        o = _obj(_frame(seq, i), 2)
        assert o is not None
        ycc = cv2.cvtColor(_patch(_image(seq, i), _lamp_pixel(sc, i, 2, "brake"))[None], cv2.COLOR_BGR2YCrCb)[0]
        (on if o.brake == "on" else off).append(ycc.mean(axis=0))
    assert len(on) >= 10 and len(off) >= 5
    on, off = np.array(on), np.array(off)
    assert on[:, 0].min() > off[:, 0].max() + 20  # Y
    assert on[:, 1].min() > off[:, 1].max() + 20  # Cr
    f = [_obj(_frame(seq, i), 2) for i in range(FRAMES)]
    assert f[5].brake == "off" and f[5].motion == "moving" and f[20].brake == "on"
    assert f[20].speed < f[10].speed


def test_braking_car_halts_and_moves_on():
    sc = Scenario(0, "small")
    states = []
    for i in range(0, 90):
        o = next(o for o in sc.truth(sc.state(i)).objects if o.track_id == 2) if i < 56 else None
        inst = sc.state(i).find(2)
        states.append(inst.info["motion"] if inst else None)
        if o is not None:
            assert o.motion == inst.info["motion"]
    assert states[0] == "moving" and "stopped" in states
    first_stop = states.index("stopped")
    assert "moving" in states[first_stop:]
    assert sc.state(first_stop + 2).find(2).info["brake"] == "on"


def test_indicator_blinks_at_1_5_hz(seq):
    sc = Scenario(0, "small")
    lit = []
    for i in range(FRAMES):
        assert _obj(_frame(seq, i), 1).indicator == "left"
        px = _patch(_image(seq, i), _lamp_pixel(sc, i, 1, "ind_left")).astype(float).mean(axis=0)
        lit.append(px[2] > 200 and px[1] > 110 and px[0] < 110)  # bright amber
    lit = np.array(lit)
    assert 0.35 < lit.mean() < 0.65
    rises = np.flatnonzero(lit[1:] & ~lit[:-1])
    period = np.diff(rises).mean() / W.FPS
    assert 1 / period == pytest.approx(W.BLINK_HZ, rel=0.15)
    # the right indicator stays dark
    px = _patch(_image(seq, 3), _lamp_pixel(sc, 3, 1, "ind_right")).astype(float).mean(axis=0)
    assert not (px[2] > 200 and px[1] > 110)


def test_traffic_light_cycles_red_green_yellow(seq):
    sc = Scenario(0, "small")
    seen = []
    for i in range(0, 100):
        lights = sc.truth(sc.state(i)).traffic_lights if i < 60 else []
        spec = next(x for x in sc.block(0) if isinstance(x, W.LightSpec))
        state = sc.light_state(spec, i / W.FPS)
        if lights:
            assert lights[0].state == state and lights[0].facing == "front" and lights[0].arrow == "none"
        if not seen or seen[-1][0] != state:
            seen.append([state, 0])
        seen[-1][1] += 1
    names = [s for s, _ in seen]
    assert names[:4] == ["red", "green", "yellow", "red"]
    assert seen[1][1] == 40 and seen[2][1] == 15  # 4 s green, 1.5 s yellow
    # the lit lamp is drawn: red on top at frame 2, yellow in the middle at frame 50
    f = _frame(seq, 2)
    tl = f.traffic_lights[0]
    img = _image(seq, 2)
    crop = img[int(tl.box.y1):int(tl.box.y2) + 1, int(tl.box.x1):int(tl.box.x2) + 1]
    ycc = cv2.cvtColor(crop, cv2.COLOR_BGR2YCrCb)
    top = ycc[: len(ycc) // 3, :, 1].max()
    bottom = ycc[2 * len(ycc) // 3:, :, 1].max()
    assert top > 170 and top > bottom + 30


def test_signs_and_pedestrian(seq):
    f = _frame(seq, 20)
    kinds = {s.kind: s for s in f.signs}
    assert set(kinds) == {"stop", "speed_limit"}
    sl = kinds["speed_limit"]
    assert sl.unit in ("mph", "km/h") and sl.value in W.SPEED_VALUES[sl.unit]
    # km/h limits are red rings showing the figure, mph limits US plates
    assert sl.text == (f"SPEED LIMIT {int(sl.value)}" if sl.unit == "mph" else f"{int(sl.value)}")
    assert kinds["stop"].text == "STOP"
    for s in f.signs:
        assert s.position[2] == pytest.approx(W.meshes.SIGN_BOTTOM + W.meshes.PLATES[(s.kind, s.unit)][1] / 2,
                                              abs=1e-3)
    img = _image(seq, 20)
    stop = kinds["stop"].box
    crop = cv2.cvtColor(img[int(stop.y1):int(stop.y2), int(stop.x1):int(stop.x2)], cv2.COLOR_BGR2YCrCb)
    assert np.median(crop[..., 1]) > 160  # mostly red
    person = next(o for o in f.objects if o.cls == "person")
    assert person.motion == "moving" and len(person.keypoints) == 17
    kp = {k.name: k for k in person.keypoints}
    assert kp["nose"].xyz[2] > kp["left_hip"].xyz[2] > kp["left_ankle"].xyz[2]
    b = person.box
    for k in person.keypoints:
        assert b.x1 - 1 <= k.uv[0] <= b.x2 + 1 and b.y1 - 1 <= k.uv[1] <= b.y2 + 1


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_every_seed_shows_the_whole_cast_early(seed):
    """Over the first 60 frames every kind of actor and state is in view (not hidden)."""
    sc = Scenario(seed, "small")
    renderer = Renderer(sc.camera, sc)
    seen: dict[str, int] = {}
    for i in range(0, 60, 3):
        state = sc.state(i)
        f = sc.truth(state, visible=renderer.render(state, labels=True)[1])
        assert len(f.lanes) >= 3
        tags = set()
        for o in f.objects:
            tags.add(o.cls)
            tags.add(f"motion:{o.motion}")
            if o.brake == "on":
                tags.add("brake")
            if o.indicator == "left":
                tags.add("indicator")
        tags |= {f"light:{t.state}" for t in f.traffic_lights}
        tags |= {f"sign:{s.kind}" for s in f.signs}
        for t in tags:
            seen[t] = seen.get(t, 0) + 1
    for t in ("car", "truck", "bus", "person", "motion:parked", "motion:moving", "motion:stopped", "brake",
              "indicator", "light:red", "light:green", "light:yellow", "sign:stop", "sign:speed_limit"):
        assert t in seen, (seed, t, seen)
    assert seen["car"] == 20 and seen["indicator"] >= 16


def test_kitti_preset(tmp_path):
    out = synthesize(tmp_path / "k", frames=1, seed=0, preset="kitti")
    img = cv2.imread(str(out / "left/000000.png"))
    assert img.shape == (375, 1242, 3)
    f = load_frame(out / "truth/000000.json")
    k = f.camera.intrinsics
    assert (k.fx, k.cx, k.cy) == (721.5, 609.6, 172.9)
    assert {o.cls for o in f.objects} >= {"car", "truck", "bus"}


def test_kinematics_plan():
    kin = W.Kinematics.plan(0.0, 10.0, ((1.0, -2.5, 0.0), (6.0, 2.0, 9.0)))
    assert kin.at(0.5) == pytest.approx((5.0, 10.0, 0.0))
    s, v, a = kin.at(3.0)
    assert v == pytest.approx(5.0) and a == -2.5
    s, v, a = kin.at(5.5)
    assert v == 0 and s == pytest.approx(10.0 + 20.0)
    assert kin.at(20.0)[1] == pytest.approx(9.0)


def test_road_round_trip():
    for k in (0.0, 1 / 450, -1 / 700):
        road = W.Road(k, 2)
        ds = np.array([3.0, 30.0, 75.0])
        d = np.array([-6.0, 1.75, 8.75])
        x, y, _ = road.to_ego(ds, d)
        ds2, d2 = road.from_ego(x, y)
        assert np.allclose(ds2, ds) and np.allclose(d2, d)
