"""Stereo-refined object ranges and yaw on a synthetic pair with exact truth."""

import json

import numpy as np
import pytest

from twin.runner import Runner
from twin.sources import open_source
from twin.stages import Lift, Stereo, Track
from twin.stages.depth import robust_box_depth, surface_depth
from twin.stages.detect import Detect, DetectConfig
from twin.synth import synthesize
from twin.viewer.run_folder import read_ply_points


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("stereo_objects")
    data = synthesize(tmp / "synth", frames=6, seed=1, preset="kitti")  # KITTI focal length and baseline
    boxes = tmp / "truth.jsonl"
    with boxes.open("w") as f:  # replay the true boxes: this measures stereo, not the detector
        for t in sorted((data / "truth").glob("*.json")):
            frame = json.loads(t.read_text())
            for o in frame["objects"]:
                b = o["box"]
                f.write(json.dumps({"frame": frame["index"], "cls": o["cls"], "score": 1.0,
                                    "box": [b["x1"], b["y1"], b["x2"], b["y2"]]}) + "\n")
    stages = [Detect(DetectConfig(backend="files", boxes=str(boxes))), Lift(), Stereo(), Track()]
    Runner(open_source(data), tmp / "run", stages).run(progress=False)
    return data, tmp / "run"


def test_stereo_runs_between_lift_and_track_and_saves_the_cloud(run):
    data, out = run
    frame = json.loads((out / "frames" / "000005.json").read_text())
    assert frame["stages"] == ["detect", "lift", "stereo", "track"]
    xyz, rgb = read_ply_points(out / frame["files"]["stereo/points"])
    assert len(xyz) > 1000 and rgb.dtype == np.uint8
    assert np.nanmedian(xyz[:, 2]) < 3.0  # ego frame: most points are on or near the road


def test_stereo_near_face_depth_within_three_percent(run):
    """The rear face's distance (what stereo sees; the centre adds the class length prior)."""
    data, out = run
    errs = []
    for i in range(6):
        pred = json.loads((out / "stages" / "stereo" / f"{i:06d}.json").read_text())["objects"]
        truth = json.loads((data / "truth" / f"{i:06d}.json").read_text())["objects"]
        for p, t in zip(pred, truth):  # replayed boxes keep their order
            if t["cls"] == "car" and not t["truncated"] and abs(t["center"][1]) < 4 and t["center"][0] < 30:
                near_t = t["center"][0] - t["size"][0] / 2
                errs.append(abs(p["center"][0] - p["size"][0] / 2 - near_t) / near_t)
    assert len(errs) >= 5
    assert np.median(errs) < 0.03


def test_surface_depth_ignores_background_in_a_loose_box():
    depth = np.full((100, 100), 40.0)  # a far background ...
    depth[40:100, 20:80] = 12.0  # ... behind a near object filling the lower part of the box
    box = (20, 0, 80, 100)
    assert surface_depth(depth, box) == pytest.approx(12.0)
    assert robust_box_depth(depth, box) > 13.0  # the paper's middle mean is pulled away
