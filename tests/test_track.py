import pickle

import numpy as np
import pytest

from twin.geometry import Camera, Intrinsics
from twin.objects import box_iou
from twin.stages.track import TrackConfig, Tracker, ego_transform

from .test_lift import box_of

K = Intrinsics(fx=721.0, fy=707.0, cx=611.5, cy=178.25, width=1242, height=375)
CAM = Camera.mounted(K, 1.65)
CAR = (3.9, 1.6, 1.53)


def scene(t: float, ego_speed: float, actors: dict[int, tuple[np.ndarray, np.ndarray]], rng, noise=0.0):
    """Ego-frame detections at time t of actors given world (start, velocity); straight road."""
    ego_x = ego_speed * t
    objs = []
    for key, (p0, v) in actors.items():
        p = p0 + v * t - np.array([ego_x, 0.0])
        if p[0] < 5:
            continue
        box = box_of(CAM, p, CAR)
        centre = p + rng.normal(0, noise * p[0], 2) * [1.0, 0.1]
        b = dict(zip(("x1", "y1", "x2", "y2"), box.tolist()))
        objs.append({"cls": "car", "score": 0.9, "box": b, "center": [*centre, 0.76], "confidence": 1.0, "_key": key})
    return objs


def run(tracker, frames, ego_speed, actors, noise=0.0, drop=(), start=0):
    rng = np.random.default_rng(1)
    history = []
    for i in range(start, frames):
        t = i * 0.1
        objs = [o for o in scene(t, ego_speed, actors, rng, noise) if (i, o["_key"]) not in drop]
        keys = [o.pop("_key") for o in objs]
        out = tracker.step(objs, t, {"speed": ego_speed, "yaw_rate": 0.0}, CAM.t[:2])
        history.append(dict(zip(keys, out)))
    return history


def test_ids_stable_and_world_velocity():
    actors = {"parked": (np.array([40.0, 4.0]), np.zeros(2)), "lead": (np.array([20.0, 0.0]), np.array([12.0, 0.0])),
              "oncoming": (np.array([80.0, -3.5]), np.array([-8.0, 0.0]))}
    hist = run(Tracker(TrackConfig()), 25, 10.0, actors, noise=0.01)
    for key in actors:
        ids = {h[key]["track_id"] for h in hist if key in h}
        assert len(ids) == 1, key
    last = hist[-1]
    assert np.hypot(*last["parked"]["velocity"][:2]) < 1.0
    assert last["lead"]["velocity"][0] == pytest.approx(12.0, abs=1.0)
    assert last["oncoming"]["velocity"][0] == pytest.approx(-8.0, abs=1.0)
    assert last["parked"]["motion"] == "parked"
    assert last["lead"]["motion"] == "moving"
    assert last["lead"]["yaw"] == pytest.approx(0.0, abs=0.2)


def test_missed_frames_keep_the_id():
    actors = {"a": (np.array([25.0, 0.0]), np.array([10.0, 0.0])), "b": (np.array([30.0, 3.5]), np.array([9.0, 0.0]))}
    drop = {(i, "a") for i in (8, 9, 10)}
    hist = run(Tracker(TrackConfig()), 20, 10.0, actors, drop=drop)
    assert len({h["a"]["track_id"] for h in hist if "a" in h}) == 1
    assert len({h["b"]["track_id"] for h in hist}) == 1


def test_stopped_after_moving():
    tracker = Tracker(TrackConfig())
    rng = np.random.default_rng(0)
    for i in range(40):
        t = i * 0.1
        x = 20.0 + (8.0 * t - 2.0 * t * t if t < 2.0 else 8.0)  # brakes from 8 m/s to rest at t = 2 s
        box = box_of(CAM, (x, 0.0), CAR)
        obj = {"cls": "car", "score": 0.9, "box": dict(zip(("x1", "y1", "x2", "y2"), box.tolist())),
               "center": [x + rng.normal(0, 0.05), 0.0, 0.76], "confidence": 1.0}
        out = tracker.step([obj], t, {"speed": 0.0, "yaw_rate": 0.0}, CAM.t[:2])[0]
        if i == 10:
            assert out["motion"] == "moving"
    assert out["motion"] == "stopped"


def test_state_round_trip_continues_identically():
    actors = {"a": (np.array([25.0, 0.0]), np.array([10.0, 0.0]))}
    full = run(Tracker(TrackConfig()), 12, 8.0, actors)
    t1 = Tracker(TrackConfig())
    run(t1, 6, 8.0, actors)
    t2 = Tracker(TrackConfig())
    t2.load(pickle.loads(pickle.dumps(t1.state())))  # as the runner checkpoints it
    assert run(t2, 12, 8.0, actors, start=6) == full[6:]


def test_ego_transform_moves_points_backwards():
    R, shift = ego_transform(0.1, 10.0, 0.0)
    np.testing.assert_allclose(R @ np.array([20.0, 0.0]) + shift, [19.0, 0.0])
    R, shift = ego_transform(0.1, 10.0, None)  # unknown ego motion: no compensation
    np.testing.assert_allclose(shift, 0.0)


def test_box_iou():
    a = np.array([[0, 0, 10, 10.0]])
    b = np.array([[0, 0, 10, 10.0], [5, 0, 15, 10], [20, 20, 30, 30]])
    np.testing.assert_allclose(box_iou(a, b)[0], [1.0, 1 / 3, 0.0])


def test_velocities_survive_a_gap_in_the_ego_motion():
    """A car driving with the ego at 20 m/s and a parked car; the ego's motion is unknown
    for frames 10-19. Through the gap velocities are relative to the ego; once it is known
    again the lead is back at its world speed at once (not read as slowing, which made a
    false collision warning), and the parked car at rest."""
    actors = {"lead": (np.array([25.0, 0.0]), np.array([20.0, 0.0])), "parked": (np.array([60.0, 4.0]), np.zeros(2))}
    tracker, rng = Tracker(TrackConfig()), np.random.default_rng(1)
    seen = []
    for i in range(24):
        t = i * 0.1
        objs = scene(t, 20.0, actors, rng)
        keys = [o.pop("_key") for o in objs]
        ego = None if 10 <= i < 20 else {"speed": 20.0, "yaw_rate": 0.0}
        seen.append(dict(zip(keys, tracker.step(objs, t, ego, CAM.t[:2]))))
    assert seen[15]["lead"]["velocity"][0] == pytest.approx(0.0, abs=0.5)  # in the gap: relative
    assert seen[15]["parked"]["velocity"][0] == pytest.approx(-20.0, abs=0.5)
    for i in (20, 21, 23):
        assert seen[i]["lead"]["velocity"][0] == pytest.approx(20.0, abs=0.5)
        assert seen[i]["parked"]["speed"] == pytest.approx(0.0, abs=0.5)
    assert seen[23]["lead"]["track_id"] == seen[0]["lead"]["track_id"]
