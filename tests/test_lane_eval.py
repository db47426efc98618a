"""Lane evaluations: TuSimple's and OpenLane's metrics on lanes made here, their layouts
(bad input is one clear error), the real sets, and lane-stability of a run."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from twin.errors import InputError
from twin.eval import lane_sets, lane_stability

from .conftest import data_path

ROWS = np.arange(240, 720, 10, dtype=np.float64)


def lane_x(k: float, x0: float, rows=ROWS, top: float = 400.0) -> np.ndarray:
    x = x0 + k * (rows - 700)
    return np.where(rows >= top, x, np.nan)


def test_tusimple_metric_rules():
    gts = [lane_x(-1.0, 500), lane_x(1.0, 800)]
    exact = lane_sets.tusimple_bench([g.copy() for g in gts], gts, ROWS)
    assert exact["accuracy"] == 1.0 and exact["fp"] == 0.0 and exact["fn"] == 0.0
    # 25 px off a 45-degree lane: within 20 px / cos(45°) = 28 px
    lean = lane_sets.tusimple_bench([gts[0] + 25.0, gts[1]], gts, ROWS)
    assert lean["accuracy"] == 1.0
    # a prediction running on above the lane's top: those rows disagree (the official rule)
    long = lane_sets.tusimple_bench([lane_x(-1.0, 500, top=0), gts[1]], gts, ROWS)
    assert long["accuracy"] == pytest.approx((1 + (ROWS >= 400).mean()) / 2)
    assert long["fn"] == 0.5 and long["fp"] == 0.5
    # the pixel threshold scales with the image (20 px at 1280 -> 8 px at 512)
    small = lane_sets.tusimple_bench([gts[0] + 15.0, gts[1]], gts, ROWS, thresh_px=8.0)
    assert small["fn"] == 0.5 and small["accuracy"] < 0.7


def _openlane_lane(y: float, z: float = 0.0, x_to: float = 80.0) -> np.ndarray:
    xs = np.linspace(3.0, x_to, 60)
    return np.column_stack((xs, np.full_like(xs, y), np.full_like(xs, z)))


def test_openlane_metric_rules():
    gts = [_openlane_lane(1.8), _openlane_lane(-1.8)]
    same = lane_sets.openlane_bench([g.copy() for g in gts], gts)
    assert same["recalled"] == same["precise"] == 2
    assert np.mean(same["x_near"]) == pytest.approx(0.0, abs=1e-9)
    near = lane_sets.openlane_bench([_openlane_lane(1.6)], gts)
    assert near["recalled"] == near["precise"] == 1 and np.mean(near["x_far"]) == pytest.approx(0.2)
    off = lane_sets.openlane_bench([_openlane_lane(1.8 + 1.6)], gts)
    assert off["recalled"] == off["precise"] == 0  # 1.6 m off: no point within 1.5 m
    # a prediction half as long matches only part of the lane: precise but not a recall
    half = lane_sets.openlane_bench([_openlane_lane(1.8, x_to=40.0)], gts[:1])
    assert half["precise"] == 1 and half["recalled"] == 0
    # heights count: a lane 2 m above the road is not the road's lane
    assert lane_sets.openlane_bench([_openlane_lane(1.8, z=2.0)], gts[:1])["recalled"] == 0


def test_tusimple_layout_errors(tmp_path):
    (tmp_path / "label_data.json").write_text('{"raw_file": "clips/a/20.jpg", "h_samples": [1, 2], "lanes": [[3]]}\n')
    with pytest.raises(InputError, match="one x per h_samples"):
        lane_sets.read_tusimple(tmp_path, lane_sets.tusimple_label_files(tmp_path))
    (tmp_path / "label_data.json").write_text('{"raw_file": "clips/a/20.jpg", "h_samples": [1], "lanes": [[3]]}\n')
    with pytest.raises(InputError, match="not found"):
        lane_sets.read_tusimple(tmp_path, lane_sets.tusimple_label_files(tmp_path))
    (tmp_path / "label_data.json").write_text("not json\n")
    with pytest.raises(InputError, match=":1: not a TuSimple label line"):
        lane_sets.read_tusimple(tmp_path, lane_sets.tusimple_label_files(tmp_path))


def _args(module, *argv):
    p = argparse.ArgumentParser()
    module.add_arguments(p)
    return p.parse_args([str(a) for a in argv])


@pytest.mark.parametrize("name, keys", [
    ("tusimple-clips", ("accuracy", "fp", "fn")),
    ("openlane", ("f_score", "x_err_near", "x_err_far", "z_err_near", "z_err_far")),
])
def test_official_layouts_are_read(name, keys, capsys):
    from twin.eval import lanes as ev

    m = ev.run(_args(ev, data_path(name)))
    assert m["frames"] >= 1 and all(k in m for k in keys)
    assert m["layout"] == ("tusimple" if name.startswith("tusimple") else "openlane")
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert len(lines) == m["frames"]  # one line per frame before the metrics


CAMERA = {"intrinsics": {"fx": 700, "fy": 700, "cx": 400, "cy": 225, "width": 800, "height": 450},
          "T_ego_cam": np.eye(4).tolist()}


def _frame(i: int, lanes: list, objects: list | None = None) -> dict:
    return {"index": i, "timestamp": 0.1 * i, "camera": CAMERA, "lanes": lanes, "objects": objects or []}


def _lane(i: int, y: float, k: float = 0.0) -> dict:
    xs = np.linspace(3, 40, 10)
    return {"id": i, "points": [[float(x), float(y + k * x), 0.0] for x in xs], "color": "white",
            "style": "solid", "side": "other", "confidence": 0.9}


def test_lane_stability_of_a_run(tmp_path):
    car = {"cls": "car", "score": 0.9, "center": [20.0, 0.0, 0.75], "size": [4.0, 1.8, 1.5], "yaw": 0.0}
    beside = dict(car, center=[20.0, 3.6, 0.75])
    far = dict(car, center=[60.0, 0.0, 0.75])
    frames = [
        _frame(0, [_lane(0, 1.8), _lane(1, -1.8)], [car]),
        _frame(1, [_lane(0, 1.8), _lane(1, -1.8), _lane(2, 0.0)], [car, beside, far]),  # lane 2 runs under the car
        _frame(2, [_lane(0, 1.8), _lane(3, 3.0, -0.1)], []),  # lane 3 crosses lane 0
    ]
    (tmp_path / "frames").mkdir()
    for f in frames:
        (tmp_path / "frames" / f"{f['index']:06d}.json").write_text(json.dumps(f))
    m = lane_stability.run(_args(lane_stability, tmp_path))
    assert m["frames"] == 3 and m["lanes_per_frame_max"] == 3
    assert m["lane_ids"] == 4 and m["new_ids_per_100_frames"] == pytest.approx(400 / 3, abs=0.01)
    assert m["vehicles"] == 3  # the car 60 m out does not count
    assert m["through_vehicles"] == pytest.approx(1 / 3, abs=1e-4)  # lane 2 through the first car of frame 1
    assert m["crossings"] == 1


def test_lane_stability_needs_a_run(tmp_path):
    with pytest.raises(InputError, match="no scene frames"):
        lane_stability.run(_args(lane_stability, tmp_path))
