"""Traffic-light stage: crop classifier (colour, facing, arrows), tracker, stage, eval."""

from __future__ import annotations

import pickle

import cv2
import numpy as np
import pytest

from twin.plan import merge_fragment, scene_document
from twin.stage import Context, FrameInput
from twin.stages.traffic_lights import (LightReading, LightTracker, TrafficLights, TrafficLightsConfig,
                                        arrow_direction, classify_crop, draw_decision, is_flashing, orient,
                                        transition_matrix)

from .conftest import data_path
from .golden import assert_golden

LIT = {"red": (40, 40, 255), "yellow": (0, 200, 255), "green": (200, 255, 60)}
OFF = (30, 32, 30)


def make_light(state: str | None = "red", w: int = 30, h: int = 80, arrow: str | None = None,
               horizontal: bool = False, clipped: bool = False, lamp_colour=None, back: bool = False,
               background=(200, 190, 180), seed: int = 0, noise: float = 3.0) -> np.ndarray:
    """A drawn traffic-light crop: housing on a background, three lamps (red at the top),
    the ``state`` lamp lit (round, or an arrow drawn with cv2.arrowedLine); ``clipped``
    gives the lit lamp a white core (an LED saturating the sensor); ``horizontal`` turns
    the crop so red is on the left."""
    rng = np.random.default_rng(seed)
    img = np.full((h, w, 3), background, np.uint8)
    cv2.rectangle(img, (2, 2), (w - 3, h - 3), (40, 42, 40) if not back else (70, 72, 70), -1)
    r = int(min(w * 0.35, h / 7))
    for k, name in enumerate(("red", "yellow", "green")):
        c = (w // 2, int(h * (k + 0.5) / 3))
        if back:
            continue
        if name != state:
            cv2.circle(img, c, r, OFF, -1, cv2.LINE_AA)
            continue
        colour = lamp_colour or LIT[name]
        if arrow is None:
            cv2.circle(img, c, r, colour, -1, cv2.LINE_AA)
            if clipped:
                cv2.circle(img, c, int(r * 0.6), (235, 240, 255), -1, cv2.LINE_AA)
        else:
            d = {"left": (-1, 0), "right": (1, 0), "straight": (0, -1)}[arrow]
            p1 = (c[0] - int(d[0] * r * 0.9), c[1] - int(d[1] * r * 0.9))
            p2 = (c[0] + int(d[0] * r * 0.9), c[1] + int(d[1] * r * 0.9))
            cv2.arrowedLine(img, p1, p2, colour, max(2, r // 3), cv2.LINE_AA, tipLength=0.5)
    img = cv2.GaussianBlur(img, (3, 3), 0)
    img = np.clip(img + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8)
    if horizontal:
        img = cv2.rotate(img, cv2.ROTATE_90_COUNTERCLOCKWISE)  # top (red) -> left
    return img


# -- single crops ----------------------------------------------------------------------


@pytest.mark.parametrize("state", ["red", "yellow", "green"])
@pytest.mark.parametrize("horizontal", [False, True])
@pytest.mark.parametrize("size", [(30, 80), (12, 32), (60, 150)])
def test_lit_lamp_colour_vertical_and_horizontal(state, horizontal, size):
    r = classify_crop(make_light(state, *size, horizontal=horizontal))
    assert (r.state, r.facing, r.horizontal) == (state, "front", horizontal)


@pytest.mark.parametrize("background", [(200, 190, 180), (40, 40, 40), (245, 245, 245), (200, 140, 90)])
def test_background_colour_does_not_matter(background):
    for state in ("red", "yellow", "green"):
        assert classify_crop(make_light(state, background=background)).state == state


def test_clipped_red_led_reads_red():
    """A white core with a red ring: the ring's hue and the top position give red."""
    assert classify_crop(make_light("red", clipped=True)).state == "red"


def test_red_led_clipped_to_orange_reads_red_by_position():
    """A camera that renders red LEDs orange: the lamp is at the top, position outweighs hue."""
    crop = make_light("red", lamp_colour=(20, 150, 255), clipped=True)
    r = classify_crop(crop)
    assert r.hue[1] > r.hue[0]  # the hue alone says amber
    assert r.state == "red"


def test_washed_out_crop_keeps_the_lamp_position():
    """Overexposed: grey housing on white, the lit lamp only slightly coloured."""
    crop = make_light("green", lamp_colour=(215, 235, 200), background=(240, 240, 240), noise=1.0)
    crop = cv2.addWeighted(crop, 0.4, np.full_like(crop, 225), 0.6, 0)
    assert classify_crop(crop).state == "green"


@pytest.mark.parametrize("background", [(200, 190, 180), (90, 90, 90), (240, 240, 240)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_back_of_housing_shows_no_lamp(background, seed):
    r = classify_crop(make_light(back=True, background=background, seed=seed))
    assert (r.facing, r.state, r.lit) == ("back", "unknown", False)


@pytest.mark.parametrize("crop", [np.zeros((40, 16, 3), np.uint8), np.full((40, 16, 3), 7, np.uint8),
                                  np.zeros((2, 1, 3), np.uint8), np.zeros((1, 9, 3), np.uint8)],
                         ids=["black", "dark", "tiny", "sliver"])
def test_dark_and_degenerate_crops_are_unknown(crop):
    r = classify_crop(crop)
    assert r.state == "unknown" and isinstance(r, LightReading)


def test_orient_turns_wide_boxes():
    img, horizontal = orient(np.zeros((10, 30, 3), np.uint8))
    assert horizontal and img.shape[:2] == (30, 10)
    img, horizontal = orient(np.zeros((30, 10, 3), np.uint8))
    assert not horizontal and img.shape[:2] == (30, 10)


@pytest.mark.parametrize("state", ["red", "yellow", "green"])
@pytest.mark.parametrize("arrow", ["left", "right", "straight", None])
@pytest.mark.parametrize("size", [(30, 80), (40, 100), (60, 160)])
def test_arrows_drawn_with_cv2(state, arrow, size):
    r = classify_crop(make_light(state, *size, arrow=arrow))
    assert r.state == state
    assert r.arrow == (arrow or "none")


def test_small_lamps_have_unknown_arrow():
    assert classify_crop(make_light("green", 12, 32, arrow="left")).arrow == "unknown"


def test_arrow_direction_on_a_plain_drawing():
    lamp = np.zeros((41, 41, 3), np.uint8)
    cv2.arrowedLine(lamp, (32, 20), (8, 20), (60, 255, 60), 4, cv2.LINE_AA, tipLength=0.45)
    assert arrow_direction(lamp)[0] == "left"
    assert arrow_direction(lamp[:, ::-1].copy())[0] == "right"
    assert arrow_direction(np.ascontiguousarray(np.rot90(lamp, -1)))[0] == "straight"
    disc = np.zeros((41, 41, 3), np.uint8)
    cv2.circle(disc, (20, 20), 14, (60, 255, 60), -1, cv2.LINE_AA)
    assert arrow_direction(disc)[0] == "none"


# -- across frames ---------------------------------------------------------------------


def reading(state: str, confidence: float = 4.0) -> LightReading:
    scores = np.zeros(3)
    if state in ("red", "yellow", "green"):
        scores[("red", "yellow", "green").index(state)] = confidence
    lit = state != "off"
    return LightReading(state if lit else "unknown", "front" if lit else "back", "none", scores,
                        np.zeros(3), np.zeros(3), lit, False, (0, 0))


def test_transition_matrix_is_stochastic_and_follows_the_cycle():
    T = transition_matrix(TrafficLightsConfig())
    assert np.allclose(T.sum(axis=0), 1.0)
    red, yellow, green = 0, 1, 2
    assert T[green, red] > T[yellow, red] and T[yellow, green] > T[red, green] and T[red, yellow] > T[green, yellow]


def test_tracker_keeps_ids_of_moving_boxes_and_switches_on_confident_change():
    tr = LightTracker(TrafficLightsConfig())
    box = np.array([[100.0, 50.0, 104.0, 60.0]])
    states = []
    for i in range(12):
        b = box + np.array([0.0, -0.8 * i, 0.3 * i, -0.5 * i])  # drifting up and growing
        out = tr.step([reading("red" if i < 6 else "green")], b, i * 0.1)
        states.append(out[0]["state"])
        assert out[0]["track_id"] == 1
    assert states[:6] == ["red"] * 6 and states[6:] == ["green"] * 6


def test_tracker_holds_through_an_ambiguous_frame():
    tr = LightTracker(TrafficLightsConfig())
    box = np.array([[10.0, 10.0, 20.0, 40.0]])
    for i in range(5):
        tr.step([reading("red")], box, i * 0.1)
    weak = reading("green", confidence=0.7)
    assert tr.step([weak], box, 0.5)[0]["state"] == "red"


def test_two_lights_get_two_ids():
    tr = LightTracker(TrafficLightsConfig())
    boxes = np.array([[10.0, 10.0, 20.0, 40.0], [200.0, 10.0, 210.0, 40.0]])
    out = tr.step([reading("red"), reading("green")], boxes, 0.0)
    again = tr.step([reading("red"), reading("green")], boxes[::-1], 0.1)
    assert {o["track_id"] for o in out} == {1, 2}
    assert [o["track_id"] for o in again] == [out[1]["track_id"], out[0]["track_id"]]


def test_flashing_yellow_is_detected_and_keeps_its_colour():
    tr = LightTracker(TrafficLightsConfig())
    box = np.array([[10.0, 10.0, 20.0, 40.0]])
    out = None
    for i in range(40):  # 1 Hz: lit 0.5 s, dark 0.5 s
        lit = (i // 5) % 2 == 0
        out = tr.step([reading("yellow" if lit else "off")], box, i * 0.1)[0]
    assert out["flashing"] and out["state"] == "yellow" and out["facing"] == "front"


def test_steady_light_is_not_flashing():
    hist = [(i * 0.1, True) for i in range(30)]
    assert not is_flashing(hist, 3.0, 2.9)
    hist = [(i * 0.1, i < 15) for i in range(30)]  # went out once
    assert not is_flashing(hist, 3.0, 2.9)


def test_tracker_state_round_trips_through_pickle():
    tr = LightTracker(TrafficLightsConfig())
    tr.step([reading("green")], np.array([[1.0, 1.0, 5.0, 15.0]]), 0.0)
    fresh = LightTracker(TrafficLightsConfig())
    fresh.load(pickle.loads(pickle.dumps(tr.state())))
    assert fresh.next_id == 2 and fresh.tracks[0].probs.argmax() == 2
    fresh.load(None)
    assert fresh.tracks == [] and fresh.next_id == 1


# -- the stage -------------------------------------------------------------------------


def frame_with_lights(lit: list[str], index: int = 0) -> tuple[FrameInput, list[dict]]:
    from twin.calib import Calibration
    from twin.geometry import Camera, Intrinsics

    image = np.full((120, 200, 3), (190, 170, 150), np.uint8)
    dets = []
    for k, state in enumerate(lit):
        crop = make_light(state, 16, 40, seed=k + index)
        x, y = 30 + 70 * k, 20
        image[y:y + 40, x:x + 16] = crop
        dets.append({"score": 0.9, "box": {"x1": float(x), "y1": float(y), "x2": float(x + 15), "y2": float(y + 39)}})
    calib = Calibration(Camera.mounted(Intrinsics(150.0, 150.0, 100.0, 60.0, 200, 120), 1.5))
    return FrameInput(index, index * 0.1, calib, load_image=lambda: image), dets


def test_stage_writes_state_track_ids_and_debug_image():
    stage = TrafficLights()
    images = {}
    outs = []
    for i in range(3):
        f, dets = frame_with_lights(["red", "green"], i)
        scene = {"traffic_lights": dets}
        ctx = Context(f, None, scene, debug=lambda name, img: images.__setitem__(name, img() if callable(img) else img))
        frag = stage.process(ctx)
        assert [x["key"] for x in frag["traffic_lights"]] == [0, 1]
        merge_fragment(ctx.scene, stage, frag)  # only the fields the stage declares
        outs.append(scene_document(ctx.scene)["traffic_lights"])
    last = outs[-1]
    assert [x["state"] for x in last] == ["red", "green"]
    assert [x["track_id"] for x in last] == [x["track_id"] for x in outs[0]]
    assert all(x["facing"] == "front" and not x["flashing"] for x in last)
    assert images["lights"].shape[1] == 200 and images["lights"].shape[0] > 120
    from twin.schema import TrafficLight

    for x in last:
        TrafficLight.model_validate(x)


def test_stage_without_lights_does_not_decode_the_image():
    def boom():
        raise AssertionError("image decoded")

    from twin.calib import Calibration
    from twin.geometry import Camera, Intrinsics

    calib = Calibration(Camera.mounted(Intrinsics(150.0, 150.0, 100.0, 60.0, 200, 120), 1.5))
    f = FrameInput(0, 0.0, calib, load_image=boom)
    assert TrafficLights().process(Context(f, None, {"traffic_lights": []}, debug=lambda n, i: None)) == \
        {"traffic_lights": []}


def test_registered():
    from twin.eval import EVALUATIONS
    from twin.plan import order_stages
    from twin.stages import STAGES, Detect

    # it reads the boxes detection creates, so it runs after detect
    assert STAGES["traffic_lights"] is TrafficLights and TrafficLights.consumes == ("traffic_lights.box",)
    assert "traffic_lights.box" in Detect.provides
    tl, det = TrafficLights(), Detect()
    assert order_stages([tl, det]) == [det, tl]
    assert EVALUATIONS["traffic-lights"] == EVALUATIONS["lights"] == "twin.eval.lights"


# -- golden images of the decisions ------------------------------------------------------


@pytest.mark.parametrize("name,crop", [
    ("decision_red", lambda: make_light("red")),
    ("decision_clipped_red", lambda: make_light("red", clipped=True)),
    ("decision_green_left_arrow", lambda: make_light("green", 40, 100, arrow="left")),
    ("decision_horizontal_yellow", lambda: make_light("yellow", horizontal=True)),
    ("decision_back", lambda: make_light(back=True)),
])
def test_golden_decision_panels(name, crop):
    """ROI with housing rows and segments, lamp map, hue masks, arrow mask, evidence bars."""
    assert_golden(f"lights/{name}", draw_decision(crop()), tol=1.0)


# -- evaluation --------------------------------------------------------------------------


def test_crop_metrics_and_confusion():
    from twin.eval.lights import crop_metrics

    m = crop_metrics(["red", "red", "green", "yellow"], ["red", "green", "green", "unknown"])
    assert m["accuracy"] == 0.5 and m["red_as_green"] == 1 and m["unknown"] == 1
    assert m["recall_red"] == 0.5 and m["recall_green"] == 1.0 and m["recall_yellow"] == 0.0
    assert m["confusion"]["red"] == {"red": 1, "yellow": 0, "green": 1, "unknown": 0}


def test_eval_on_a_drawn_crops_folder(tmp_path):
    from twin.eval.lights import evaluate_crops

    for state in ("red", "yellow", "green"):
        (tmp_path / state).mkdir()
        for k in range(3):
            cv2.imwrite(str(tmp_path / state / f"{k}.png"), make_light(state, seed=k))
    m = evaluate_crops(tmp_path, [])
    assert m["n"] == 9 and m["accuracy"] == 1.0 and m["red_as_green"] == 0


def test_eval_cli_errors(tmp_path):
    from twin.cli import main

    assert main(["eval", "traffic-lights", str(tmp_path / "missing")]) != 0
    assert main(["eval", "traffic-lights"]) != 0


def test_real_crops_reach_the_targets():
    """The labelled crops (vertical US housings, another camera than KITTI)."""
    from twin.eval.lights import evaluate_crops

    m = evaluate_crops(data_path("traffic-lights"), [])
    assert m["n"] > 1000
    assert m["accuracy"] >= 0.985  # measured 0.9941; the naive brightest third scores 0.878
    assert m["red_as_green"] == 0
    assert m["recall_red"] >= 0.99 and m["recall_green"] >= 0.97 and m["recall_yellow"] >= 0.9
    assert m["ms_per_crop"] < 5.0  # wall time on a shared machine; bench_lights measures CPU time
