"""Brake and indicator stages: lamp regions, YCbCr ratio, baseline and hysteresis, blink
periodicity, left/right/hazard vs braking, the stages over drawn sequences, the
synthetic evaluation and golden debug images."""

from __future__ import annotations

import pickle

import cv2
import numpy as np
import pytest

from twin.plan import merge_fragment
from twin.stage import Context, FrameInput
from twin.stages.brake import Brake, BrakeConfig, BrakeFilter, brake_ratio, draw_brake, third_lamp
from twin.stages.indicator import Indicator, IndicatorConfig, draw_blink_trace
from twin.stages.lamp_signals import (REGIONS, blink_fit, classify_indicator, faces_camera, lamp_energy, lamp_regions,
                                      occluders_of, visible_mask)

from .golden import assert_golden

BODY = {"white": (232, 234, 236), "grey": (115, 118, 120), "black": (38, 36, 34), "red": (42, 40, 180),
        "blue": (105, 52, 30)}
BRAKE_OFF, BRAKE_ON = (30, 30, 100), (60, 60, 255)
IND_OFF, IND_ON = (45, 90, 130), (10, 165, 255)


def lamp_columns(side: str, x1: int, x2: int, w: int) -> tuple[int, int]:
    return (x1 + int(0.04 * w), x1 + int(0.22 * w)) if side == "left" else (x2 - int(0.22 * w), x2 - int(0.04 * w))


def draw_rear(image: np.ndarray, box: tuple[int, int, int, int], body=BODY["grey"], brake: bool = False,
              left: bool = False, right: bool = False, glow: bool = True) -> dict:
    """A vehicle seen from behind drawn into ``image`` (in place): body, rear window, plate,
    tail/brake lamps over amber indicators in the outer thirds, a third brake lamp on top.
    ``left``/``right`` are the vehicle's sides (image left/right from behind)."""
    x1, y1, x2, y2 = box
    w, h = x2 - x1, y2 - y1
    cv2.rectangle(image, (x1, y1), (x2, y2), body, -1)
    cv2.rectangle(image, (x1 + w // 6, y1 + 2), (x2 - w // 6, y1 + int(0.3 * h)), (62, 52, 44), -1)
    cv2.rectangle(image, (x1 + int(0.38 * w), y1 + int(0.62 * h)), (x2 - int(0.38 * w), y1 + int(0.72 * h)),
                  (205, 210, 212), -1)
    cv2.rectangle(image, (x1 + int(0.42 * w), y1 + int(0.03 * h)), (x2 - int(0.42 * w), y1 + int(0.08 * h)),
                  BRAKE_ON if brake else BRAKE_OFF, -1)
    for side, lit in (("left", left), ("right", right)):
        a, b = (x1 + int(0.04 * w), x1 + int(0.22 * w)) if side == "left" else (x2 - int(0.22 * w), x2 - int(0.04 * w))
        cv2.rectangle(image, (a, y1 + int(0.38 * h)), (b, y1 + int(0.5 * h)), BRAKE_ON if brake else BRAKE_OFF, -1)
        cv2.rectangle(image, (a, y1 + int(0.52 * h)), (b, y1 + int(0.6 * h)), IND_ON if lit else IND_OFF, -1)
    if glow and (brake or left or right):
        layer = np.zeros_like(image)
        for side, lit in (("left", left), ("right", right)):
            a, b = lamp_columns(side, x1, x2, w)
            if brake:
                cv2.rectangle(layer, (a, y1 + int(0.38 * h)), (b, y1 + int(0.5 * h)), (0, 0, 150), -1)
            if lit:
                cv2.rectangle(layer, (a, y1 + int(0.52 * h)), (b, y1 + int(0.6 * h)), (0, 80, 170), -1)
        image[:] = cv2.add(image, cv2.GaussianBlur(layer, (0, 0), max(1.0, w / 40)))
    return {"x1": float(x1), "y1": float(y1), "x2": float(x2), "y2": float(y2)}


def scene(brake=False, left=False, right=False, body="grey", size=(160, 100), box=(40, 30, 120, 80)) -> tuple:
    img = np.full((size[1], size[0], 3), (120, 150, 170), np.uint8)
    b = draw_rear(img, box, BODY[body], brake, left, right)
    return img, b


# -- per frame ----------------------------------------------------------------------------


def test_lamp_regions_are_clipped_and_ordered():
    r = lamp_regions({"x1": -10.0, "y1": 0.0, "x2": 50.0, "y2": 40.0}, 40, 30)
    assert set(r) == set(REGIONS)
    for x0, y0, x1, y1 in r.values():
        assert 0 <= x0 <= x1 <= 40 and 0 <= y0 <= y1 <= 30
    assert r["left"][0] == 0 and r["right"][2] == 40


@pytest.mark.parametrize("body", list(BODY))
def test_brake_ratio_rises_with_the_lamps_on_any_body_colour(body):
    off, b = scene(False, body=body)
    on, _ = scene(True, body=body)
    r_off, r_on = brake_ratio(off, b)[0], brake_ratio(on, b)[0]
    cfg = BrakeConfig()
    assert r_on - r_off > cfg.on_delta and r_on > cfg.on_factor * max(r_off, 1e-3)


def test_amber_indicators_are_not_brake_light():
    off, b = scene(False)
    amber, _ = scene(False, left=True, right=True)
    assert brake_ratio(amber, b)[0] - brake_ratio(off, b)[0] < BrakeConfig().off_delta


def test_lamp_energy_follows_the_indicator():
    off, b = scene()
    lit, _ = scene(left=True)
    r = lamp_regions(b, off.shape[1], off.shape[0])
    assert lamp_energy(lit, r["left"]) > lamp_energy(off, r["left"]) + 1.0
    assert abs(lamp_energy(lit, r["right"]) - lamp_energy(off, r["right"])) < 0.2


def test_nearer_boxes_hide_their_pixels():
    assert visible_mask((0, 0, 10, 10), []) is None
    m = visible_mask((0, 0, 10, 10), [(5.0, -3.0, 20.0, 20.0)])
    assert m.shape == (10, 10) and m[:, :5].all() and not m[:, 6:].any()
    far = {"box": {"x1": 0.0, "y1": 0.0, "x2": 10.0, "y2": 10.0}, "center": [30.0, 0.0, 0.7]}
    near = {"box": {"x1": 5.0, "y1": 2.0, "x2": 15.0, "y2": 14.0}, "center": [12.0, 1.0, 0.7]}
    assert occluders_of(far, [far, near]) == [(5.0, 2.0, 15.0, 14.0)]
    assert occluders_of(near, [far, near]) == []
    img, b = scene(left=True)
    rect = lamp_regions(b, img.shape[1], img.shape[0])["left"]
    assert lamp_energy(img, rect, [(0.0, 0.0, 200.0, 200.0)]) is None


def test_faces_camera():
    assert faces_camera({"yaw": 3.1}) and not faces_camera({"yaw": 0.2}) and not faces_camera({})


# -- brake over time ---------------------------------------------------------------------


def run_filter(ratios, dt=0.1, cfg=None, energies=None):
    cfg = cfg or BrakeConfig()
    f = BrakeFilter()
    return [f.update(i * dt, r, cfg, None if energies is None else energies[i])[0] for i, r in enumerate(ratios)]


def test_brake_on_off_with_hysteresis():
    rng = np.random.default_rng(0)
    ratios = [0.01] * 10 + [0.15] * 20 + [0.01] * 10
    ratios = list(np.clip(np.array(ratios) + rng.normal(0, 0.004, len(ratios)), 0, 1))
    on = run_filter(ratios)
    assert on == [False] * 10 + [True] * 20 + [False] * 10
    # a ratio hovering between the off and on thresholds keeps the state it had
    hover = [0.01] * 5 + [0.15] * 5 + [0.05, 0.045, 0.05, 0.045] + [0.0] * 3
    assert run_filter(hover)[10:14] == [True] * 4 and not run_filter(hover)[-1]
    assert not any(run_filter([0.01] * 5 + [0.045, 0.05, 0.045]))


def test_baseline_is_the_tracks_own():
    """Body paint that passes the lit test adds a constant ratio: only changes count."""
    on = run_filter([0.07] * 10 + [0.22] * 10 + [0.07] * 5)
    assert on == [False] * 10 + [True] * 10 + [False] * 5
    on = run_filter([0.0] * 3 + [0.2] * 30)
    assert all(on[3:])  # a long stop keeps the brake on (the baseline creeps up slowly)


def test_track_first_seen_braking_is_on():
    assert all(run_filter([0.15] * 10))


def test_blinking_red_lamps_are_not_braking():
    """Hazard lights on red rear lamps: both the ratio and the lamp energies blink."""
    t = np.arange(30) * 0.1
    wave = ((1.5 * t) % 1.0) < 0.5
    ratios = np.where(wave, 0.15, 0.01)
    energies = [(8.0 if w else 2.0, 8.0 if w else 2.0) for w in wave]
    on = run_filter(ratios, energies=energies)
    assert not any(on[12:])
    # braking while the hazards blink: the dark phase keeps the brake level
    on = run_filter(np.where(wave, 0.25, 0.15), energies=energies)
    assert all(on[12:])


# -- blinking ------------------------------------------------------------------------------


def square(freq, n=20, dt=0.1, phase=0.0, lo=2.0, hi=6.0):
    t = np.arange(n) * dt
    return t, np.where(((freq * t + phase) % 1.0) < 0.5, hi, lo)


@pytest.mark.parametrize("freq", [1.0, 1.5, 2.0, 2.5])
@pytest.mark.parametrize("phase", [0.0, 0.3, 0.7])
def test_blinks_in_band_are_found(freq, phase):
    t, s = square(freq, phase=phase)
    fit = blink_fit(t, s, IndicatorConfig())
    assert fit.blinking and abs(fit.freq - freq) <= 0.2


@pytest.mark.parametrize("signal", ["steady", "step", "noise", "slow", "fast"])
def test_non_blinks_are_not(signal):
    rng = np.random.default_rng(1)
    t = np.arange(20) * 0.1
    s = {"steady": np.full(20, 4.0), "step": np.where(t > 1.0, 8.0, 2.0),
         "noise": 4.0 + rng.normal(0, 0.3, 20), "slow": square(0.4)[1], "fast": square(4.3)[1]}[signal]
    assert not blink_fit(t, s, IndicatorConfig()).blinking


def test_one_second_of_blinking_is_enough():
    t, s = square(1.5, n=11)  # the evaluation's warm-up: 1 s
    assert blink_fit(t, s, IndicatorConfig()).blinking


@pytest.mark.parametrize("case,expected", [("left", "left"), ("right", "right"), ("hazard", "hazard"),
                                           ("brake", "none"), ("tail", "none"), ("antiphase", "left")])
def test_left_right_hazard_and_braking(case, expected):
    cfg = IndicatorConfig()
    t, blink = square(1.5)
    _, shifted = square(1.5, phase=0.5)
    steady = np.full(20, 2.0)
    step = np.where(t > 0.8, 7.0, 2.0)
    left, right = {"left": (blink, steady), "right": (steady, blink), "hazard": (blink, blink.copy()),
                   "brake": (step, step.copy()), "tail": (steady, steady.copy()),
                   "antiphase": (blink * 1.2, shifted)}[case]
    assert classify_indicator(t, left, right, cfg)[0] == expected


# -- the stages over drawn sequences -----------------------------------------------------


def drawn_frames(n, pattern, body="grey", yaw=0.0):
    """Frames of one vehicle (track 7): ``pattern(t) -> (brake, left, right)``."""
    from twin.calib import Calibration
    from twin.geometry import Camera, Intrinsics

    calib = Calibration(Camera.mounted(Intrinsics(150.0, 150.0, 80.0, 50.0, 160, 100), 1.5))
    for i in range(n):
        t = i * 0.1
        img, b = scene(*pattern(t), body=body)
        obj = {"track_id": 7, "cls": "car", "score": 0.9, "box": b, "yaw": yaw, "center": [12.0, 0.0, 0.7]}
        yield FrameInput(i, t, calib, load_image=lambda img=img: img), obj


def run_stages(frames):
    brake, indicator = Brake(), Indicator()
    out = []
    for f, obj in frames:
        scene = {"objects": [obj]}  # as tracking left it
        for stage in (brake, indicator):
            frag = stage.process(Context(f, None, scene, debug=lambda n, i: None, stage=stage.name))
            merge_fragment(scene, stage, frag)  # only the field the stage declares
        o = scene["objects"][0]
        out.append((o["brake"], o["indicator"]))
    return out, brake, indicator


def blink(t, freq=1.5):
    return ((freq * t) % 1.0) < 0.5


@pytest.mark.parametrize("body", ["grey", "white", "red"])
def test_stages_left_indicator(body):
    out, _, _ = run_stages(drawn_frames(25, lambda t: (False, blink(t), False), body=body))
    assert [b for b, _ in out] == ["off"] * 25
    assert [i for _, i in out][:8] == ["unknown"] * 8
    assert all(i == "left" for _, i in out[10:])


def test_stages_hazard_versus_braking():
    out, _, _ = run_stages(drawn_frames(25, lambda t: (False, blink(t), blink(t))))
    assert all(i == "hazard" for _, i in out[10:]) and all(b == "off" for b, _ in out)
    out, _, _ = run_stages(drawn_frames(25, lambda t: (t >= 1.0, False, False)))
    assert [b for b, _ in out] == ["off"] * 10 + ["on"] * 15
    assert all(i == "none" for _, i in out[8:])


def test_front_view_swaps_sides_and_hides_brakes():
    out, _, _ = run_stages(drawn_frames(20, lambda t: (False, blink(t), False), yaw=np.pi))
    assert all(i == "right" for _, i in out[10:])  # drawn on the image left: the vehicle's right
    assert all(b == "unknown" for b, _ in out)


def test_stage_state_round_trips_and_ignores_other_classes():
    out, brake, indicator = run_stages(drawn_frames(12, lambda t: (True, False, False)))
    b2, i2 = Brake(), Indicator()
    b2.load_state(pickle.loads(pickle.dumps(brake.state_dict())))
    i2.load_state(pickle.loads(pickle.dumps(indicator.state_dict())))
    assert b2.filters[7].on and len(i2.histories[7].t) == len(indicator.histories[7].t)
    b2.load_state(None)
    assert b2.filters == {}
    f, obj = next(drawn_frames(1, lambda t: (True, False, False)))
    person = dict(obj, cls="person")
    res = Brake().process(Context(f, None, {"objects": [person]}, debug=lambda n, i: None))
    assert res == {"objects": []}  # a person gets no brake field: the stage returns no row for it


def test_registered():
    from twin.plan import order_stages
    from twin.stages import STAGES, Detect, Lift, Track

    assert STAGES["brake"] is Brake and STAGES["indicator"] is Indicator
    # both read the track ids tracking provides, so they run after it
    assert "objects.track_id" in Track.provides
    assert "objects.track_id" in Brake.consumes and "objects.track_id" in Indicator.consumes
    b, i, t = Brake(), Indicator(), Track()
    order = order_stages([b, i, t, Detect(), Lift()])
    assert order.index(t) < order.index(b) and order.index(t) < order.index(i)


# -- golden images ------------------------------------------------------------------------


def test_golden_blink_trace_plot():
    cfg = IndicatorConfig()
    t, left = square(1.5, phase=0.2)
    right = np.full(20, 2.1)
    label, fl, fr = classify_indicator(t, left, right, cfg)
    assert label == "left"
    assert_golden("lights/blink_trace_left", draw_blink_trace(t, left, right, (fl, fr), label), tol=1.0)
    _, haz = square(1.5, phase=0.2, lo=1.8, hi=5.0)
    label, fl, fr = classify_indicator(t, left, haz, cfg)
    assert label == "hazard"
    assert_golden("lights/blink_trace_hazard", draw_blink_trace(t, left, haz, (fl, fr), label), tol=1.0)


def test_golden_brake_masks():
    img, b = scene(True, left=True, body="white")
    ratio, info = brake_ratio(img, b, want_mask=True)
    obj = {"track_id": 7, "box": b, "brake": "on"}
    assert_golden("lights/brake_masks", draw_brake(img, [(obj, info, ratio, 0.01)]), tol=1.0)


# -- synthetic evaluation -------------------------------------------------------------------


@pytest.fixture(scope="module")
def synth_metrics(tmp_path_factory):
    from twin.eval.lights import evaluate_synthetic
    from twin.synth import synthesize

    # seed 35: the lead car blinks left, the left-lane car brakes at 1.2 s and stops, a
    # parked car has its hazard lights on, the traffic light turns red -> green
    out = synthesize(tmp_path_factory.mktemp("synth") / "s", frames=60, seed=35, preset="small")
    return evaluate_synthetic(out, [])


def test_synthetic_sequence_reaches_the_targets(synth_metrics):
    m = synth_metrics
    assert m["brake_accuracy"] >= 0.95 and m["indicator_accuracy"] >= 0.95 and m["traffic_light_accuracy"] >= 0.95
    assert m["n_vehicles"] >= 100 and m["n_traffic_lights"] >= 40
    assert {"left", "hazard", "none"} <= set(m["indicator_confusion"])  # every kind of signal was counted


# -- the high-mounted stop lamp -------------------------------------------------------------


@pytest.mark.parametrize("body", ["white", "grey", "black", "red", "blue"])
def test_third_lamp_lit_only_when_braking(body):
    on, box = scene(brake=True, body=body)
    off, _ = scene(brake=False, body=body)
    assert third_lamp(on, box) and not third_lamp(off, box)


def test_third_lamp_saturated_orange_counts_but_not_paint_or_small_boxes():
    img, box = scene(brake=False)
    x1, y1, w, h = int(box["x1"]), int(box["y1"]), 80, 50
    sat = img.copy()  # an overexposed lamp's core: its red has clipped towards orange
    cv2.rectangle(sat, (x1 + int(0.42 * w), y1 + int(0.03 * h)), (x1 + w - int(0.42 * w), y1 + int(0.08 * h)),
                  (100, 200, 255), -1)
    assert third_lamp(sat, box)
    paint = img.copy()  # orange paint across the whole top: no lamp
    cv2.rectangle(paint, (x1, y1), (x1 + w, y1 + int(0.35 * h)), (100, 200, 255), -1)
    assert not third_lamp(paint, box)
    assert third_lamp(sat, box, min_px=100) is None
    # a nearer object's box over the lamp: its pixels do not count
    assert not third_lamp(sat, box, occluders=[(box["x1"], box["y1"], box["x2"], box["y1"] + 10)])


def test_a_lit_third_lamp_keeps_the_brake_on_where_the_ratio_cannot_tell():
    """Overexposed tail lamps fail the red test (ratio stays low), and a track first seen
    braking has no "off" to compare with: the high-mounted lamp still says braking."""
    f, cfg = BrakeFilter(), BrakeConfig()
    on = [f.update(0.1 * k, 0.02, cfg, third=k >= 1)[0] for k in range(6)]
    assert on == [False, False, True, True, True, True]
    on = [f.update(0.6 + 0.1 * k, 0.02, cfg, third=False)[0] for k in range(3)]
    assert on == [True, False, False]  # dark in two of the last three frames: off


def test_a_lit_third_lamp_is_a_rear_whatever_the_heading_says():
    """A young track's noisy velocity can point at the camera; red lamps lit up on top
    still show its rear, so its brake is measured, not "unknown"."""
    img, box = scene(brake=True)
    stage = Brake()
    car = {"key": 0, "cls": "car", "track_id": 1, "box": box, "yaw": 3.1}
    got = []
    for i in range(3):
        f = FrameInput(i, 0.1 * i, None, load_image=lambda: img)
        got.append(stage.process(Context(f, None, {"objects": [dict(car)]}))["objects"][0]["brake"])
    assert got[-1] == "on"
    dark, _ = scene(brake=False)
    f = FrameInput(3, 0.3, None, load_image=lambda: dark)
    assert Brake().process(Context(f, None, {"objects": [dict(car)]}))["objects"][0]["brake"] == "unknown"
