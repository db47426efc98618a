"""The lead stage: the nearest road user in the ego lane or on the driven arc."""

from __future__ import annotations

import pytest

from twin.schema import Lead as LeadDoc
from twin.path import lane_y
from twin.stages.lead import LeadConfig, lead_object


def car(key, x, y, vx=None, length=4.0, cls="car"):
    return {"key": key, "cls": cls, "center": [x, y, 0.75], "size": [length, 1.8, 1.5], "track_id": 10 + key,
            "velocity": None if vx is None else [vx, 0.0, 0.0]}


def line(y, side):
    return {"side": side, "points": [[3.0, y, 0.0], [40.0, y, 0.0]]}


LANES = [line(1.8, "ego_left"), line(-1.8, "ego_right")]


def test_the_nearest_car_in_the_ego_lane_leads():
    rows = [car(0, 30.0, 0.3, vx=8.0), car(1, 12.0, 3.6, vx=0.0), car(2, -8.0, 0.0)]  # ahead, beside, behind
    lead = lead_object(rows, LANES, {"speed": 10.0, "yaw_rate": 0.0}, LeadConfig())
    assert lead["object"] == 0 and lead["track_id"] == 10
    assert lead["distance"] == pytest.approx(28.0) and lead["closing_speed"] == pytest.approx(2.0)
    assert lead["ttc"] == pytest.approx(14.0)
    LeadDoc.model_validate(lead)


def test_without_lanes_the_driven_arc_decides():
    ego = {"speed": 10.0, "yaw_rate": 0.2}  # turning left: at 20 m the arc is 4 m to the left
    rows = [car(0, 20.0, 0.0), car(1, 20.0, 4.0)]
    assert lead_object(rows, [], ego, LeadConfig())["object"] == 1
    assert lead_object(rows, [], {"speed": None}, LeadConfig())["object"] == 0  # straight on
    # a car pulling away has no time to collision; nothing in the path, no lead
    away = lead_object([car(0, 20.0, 0.0, vx=15.0)], [], {"speed": 10.0, "yaw_rate": 0.0}, LeadConfig())
    assert away["closing_speed"] == pytest.approx(-5.0) and away["ttc"] is None
    assert lead_object([car(0, 20.0, 6.0)], [], {"speed": 10.0, "yaw_rate": 0.0}, LeadConfig()) is None


def test_lane_lines_are_carried_on_past_their_ends():
    import numpy as np

    pts = [[5.0, 1.0, 0.0], [10.0, 1.5, 0.0]]
    np.testing.assert_allclose(lane_y(pts, np.array([0.0, 7.5, 20.0])), [0.5, 1.25, 2.5])


def test_the_lead_stage_measures_the_growth_of_its_image():
    """A textured car's image growing 5 % a frame at 10 Hz: expansion ln(1.05)/0.1."""
    import cv2
    import numpy as np

    from twin.stage import Context, FrameInput
    from twin.stages.lead import Lead

    from .test_box_carry import textured

    def frame(i: int, scale: float) -> tuple[FrameInput, dict]:
        img = np.full((240, 320), 90, np.uint8)
        w, h = round(80 * scale), round(60 * scale)
        x0, y0 = 140 - w // 2, 110 - h // 2
        img[y0:y0 + h, x0:x0 + w] = cv2.resize(textured(3, (60, 80)), (w, h), interpolation=cv2.INTER_LINEAR)
        bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        f = FrameInput(i, 0.1 * i, None, load_image=lambda: bgr)
        row = {"key": 0, "cls": "car", "track_id": 3, "center": [10.0, 0.0, 0.75], "size": [4.5, 1.8, 1.5],
               "box": {"x1": x0, "y1": y0, "x2": x0 + w, "y2": y0 + h}}
        return f, row

    stage, prev, got = Lead(), None, []
    for i in range(4):
        f, row = frame(i, 1.05 ** i)
        lead = stage.process(Context(f, prev, {"objects": [row], "ego": {"speed": 5.0, "yaw_rate": 0.0}}))["lead"]
        got.append(lead.get("expansion"))
        prev = f
    assert got[0] is None
    assert got[-1] == pytest.approx(np.log(1.05) / 0.1, rel=0.15)
    stage.load_state(stage.state_dict())  # plain data: a checkpoint round-trips
    assert stage.rates and stage.track == 3
