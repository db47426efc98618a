"""The events stage: each rule, the hysteresis that keeps events from flickering, the
speed limit in force, and the synthetic events evaluation's pairing."""

from __future__ import annotations

from twin.eval.events import pair
from twin.stages.events import EventLatch, EventsConfig, causes, limit_in_force

C = EventsConfig()


def kinds(events: list[dict]) -> list[str]:
    return sorted(e["kind"] for e in events)


def sign(kind: str, x: float, y: float = -4.0, value: float | None = None, unit: str = "unknown", tid: int = 1) -> dict:
    return {"kind": kind, "position": [x, y, 2.2], "value": value, "unit": unit, "track_id": tid}


def test_each_rule_fires_within_its_distance():
    scene = {"signs": [sign("stop", 30.0), sign("speed_bump", 45.0, tid=2), sign("stop", 60.0, tid=3),
                       sign("stop", -5.0, tid=4), sign("stop", 20.0, y=30.0, tid=5)],
             "traffic_lights": [{"state": "red", "facing": "front", "position": [50.0, 2.0, 5.0], "track_id": 7},
                                {"state": "red", "facing": "back", "position": [40.0, 2.0, 5.0], "track_id": 8},
                                {"state": "green", "facing": "front", "position": [20.0, 2.0, 5.0], "track_id": 9}],
             "objects": [{"cls": "person", "center": [12.0, 0.5, 0.9], "velocity": [0, 0, 0], "track_id": 11},
                         {"cls": "person", "center": [12.0, 6.0, 0.9], "velocity": [0, 0, 0], "track_id": 12},
                         {"cls": "person", "center": [15.0, 3.5, 0.9], "velocity": [0, -2.0, 0], "track_id": 13},
                         {"cls": "car", "center": [20.0, 0.0, 0.8], "brake": "on", "track_id": 14}],
             "lead": {"object": 3, "track_id": 14, "cls": "car", "distance": 18.0, "ttc": 2.0}, "ego": {"speed": 10.0}}
    got = causes(scene, None, C)
    assert kinds(got) == ["forward_collision_warning", "lead_vehicle_braking", "pedestrian_in_path",
                          "pedestrian_in_path", "red_light_ahead", "speed_bump_ahead", "stop_sign_ahead"]
    assert {e["track_id"] for e in got if e["kind"] == "pedestrian_in_path"} == {11, 13}  # 13 walks into the path
    assert [e["distance"] for e in got if e["kind"] == "stop_sign_ahead"] == [30.0]


def test_speed_limit_in_force_and_over_it():
    limit = limit_in_force([sign("speed_limit", 30.0, value=50.0, unit="km/h")], None, C)
    assert limit["value"] == 50.0
    assert limit_in_force([], limit, C) == limit  # stays after the sign is passed
    assert limit_in_force([sign("end_of_limit", 20.0)], limit, C) is None
    slow = causes({"ego": {"speed": 13.0}}, limit, C)
    fast = causes({"ego": {"speed": 16.0}}, limit, C)
    assert kinds(slow) == ["speed_limit"] and kinds(fast) == ["over_speed_limit", "speed_limit"]
    assert "50 km/h" in slow[0]["message"]
    mph = causes({"ego": {"speed": 18.0}}, {"value": 35.0, "unit": "mph", "track_id": 1}, C)
    assert "over_speed_limit" in kinds(mph) and "35 mph" in mph[0]["message"] + mph[1]["message"]


def test_hysteresis_no_flicker_at_the_threshold_and_through_a_missed_frame():
    latch = EventLatch()
    seq = [41.0, 39.0, 41.0, 44.0, None, 43.0, 47.0, None, None, None, None]
    on = []
    for x in seq:
        scene = {"signs": [sign("stop", x)] if x is not None else [], "ego": {"speed": 0.0}}
        on.append("stop_sign_ahead" in kinds(latch.step(scene, 0.1, C)))
    # starts at 39 m (< 40), holds to 46 m (40 * 1.15) and through a missed frame, ends beyond 46 m
    assert on == [False, True, True, True, True, True, False, False, False, False, False]


def test_held_event_distance_follows_the_ego():
    latch = EventLatch()
    latch.step({"signs": [sign("stop", 20.0)], "ego": {"speed": 10.0}}, 0.1, C)
    held = latch.step({"signs": [], "ego": {"speed": 10.0}}, 0.1, C)
    assert held[0]["distance"] == 19.0


def test_pairing_counts_per_frame_and_kind():
    truth = [[{"kind": "stop_sign_ahead", "distance": 20.0}], [{"kind": "stop_sign_ahead", "distance": 10.0}], []]
    called = [[{"kind": "stop_sign_ahead", "distance": 22.0}], [], [{"kind": "red_light_ahead", "distance": 5.0}]]
    m = pair(truth, called)
    assert m["event_recall"] == 0.5 and m["event_precision"] == 0.5
    assert m["distance_err_median"] == 0.1
    assert m["stop_sign_ahead_recall"] == 0.5 and m["red_light_ahead_precision"] == 0.0


def test_a_cause_seen_again_under_a_new_id_is_one_event():
    latch = EventLatch()
    latch.step({"signs": [sign("stop", 20.0, tid=1)], "ego": {"speed": 10.0}}, 0.1, C)
    now = latch.step({"signs": [sign("stop", 19.2, tid=2)], "ego": {"speed": 10.0}}, 0.1, C)
    assert [(e["kind"], e["track_id"]) for e in now] == [("stop_sign_ahead", 2)]


def test_a_collision_warning_needs_two_frames_and_ends_with_its_cause():
    latch = EventLatch()
    car = {"cls": "car", "center": [12.0, 0.0, 0.8], "track_id": 5}

    def scene(ttc):
        return {"objects": [car], "lead": {"object": 0, "track_id": 5, "cls": "car", "distance": 10.0, "ttc": ttc},
                "ego": {"speed": 10.0}}

    got = [kinds(latch.step(scene(t), 0.1, C)).count("forward_collision_warning") for t in (2.0, 2.0, None, 1.9)]
    assert got == [0, 1, 0, 0]  # confirmed on the second frame, gone when the gap stops closing


def test_a_collision_warning_needs_the_image_to_grow_where_its_growth_is_known():
    car = {"cls": "car", "center": [12.0, 0.0, 0.8], "track_id": 5}

    def fcw(expansion):
        lead = {"object": 0, "track_id": 5, "cls": "car", "distance": 10.0, "ttc": 2.0, "expansion": expansion}
        return kinds(causes({"objects": [car], "lead": lead, "ego": {"speed": 10.0}}, None, C))

    assert fcw(None) == ["forward_collision_warning"]  # growth not known yet: the range alone
    assert fcw(0.5) == ["forward_collision_warning"]  # the image says contact in 2 s too
    assert fcw(0.02) == [] and fcw(-0.1) == []  # a range that jumped while the image did not grow


def test_eval_events_runs_the_pipeline_against_the_rules_on_the_truth():
    import json
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "twin", "eval", "events", "--synth-seed", "0", "--frames", "60",
                        "--quiet"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout.strip().splitlines()[-1])
    # the first stop sign comes within 40 m in these frames; the limit is in force from the first sign
    assert m["stop_sign_ahead_true"] > 0 and m["speed_limit_true"] > 0
    assert m["event_recall"] >= 0.7 and m["event_precision"] >= 0.7 and m["distance_err_median"] <= 0.15


def test_a_light_that_turns_green_ends_its_event_at_once():
    latch = EventLatch()
    light = lambda state: {"traffic_lights": [{"state": state, "facing": "front", "position": [30.0, 2.0, 5.0],  # noqa: E731
                                               "track_id": 3}], "ego": {"speed": 5.0}}
    got = [kinds(latch.step(light(st), 0.1, C)) for st in ("red", "green", "red")]
    assert got == [["red_light_ahead"], [], ["red_light_ahead"]]


def test_a_crosswalk_across_the_path_is_ahead():
    def walk(x: float, y: float, width: float, tid: int) -> dict:
        return {"kind": "crosswalk", "position": [x, y, 0.0], "width": width, "length": 3.0, "track_id": tid}

    scene = {"markings": [walk(18.0, 1.0, 10.0, 1),  # across the ego's road
                          walk(15.0, 12.0, 6.0, 2),  # across a side street, off the path
                          walk(40.0, 0.0, 10.0, 3),  # too far yet
                          {"kind": "stop_line", "position": [16.0, 0.0, 0.0], "width": 7.0, "track_id": 4}]}
    got = causes(scene, None, C)
    assert [(e["kind"], e["track_id"], e["distance"]) for e in got] == [("crosswalk_ahead", 1, 18.0)]
