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
