"""Stereo-refined object ranges and yaw on a synthetic pair with exact truth."""

import json

import numpy as np
import pytest

from twin.runner import Runner
from twin.sources import open_source
from twin.stages import Lift, Stereo, Track
from twin.stages.box_depth import near_face_depth, robust_box_depth, sample_box, surface_depth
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
        for p in pred:  # the stage's own fields, by key; replayed boxes keep their order
            t = truth[p["key"]]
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


def test_near_face_depth_looks_only_where_the_object_can_be():
    depth = np.full((100, 100), 50.0)  # a far object fills the box ...
    depth[60:100, 0:100] = 20.0  # ... behind a nearer occluder covering its lower part
    box = (0, 0, 99, 99)
    assert near_face_depth(depth, box) == pytest.approx(20.0)  # the nearest surface: the occluder
    assert near_face_depth(depth, box, z_range=(35.0, 70.0)) == pytest.approx(50.0)
    assert np.isnan(near_face_depth(depth, box, z_range=(70.0, 90.0)))
    u, v, z = sample_box(depth, box, 1000, z_range=(10.0, 30.0))
    assert len(z) == 1000 and (v >= 60).all() and (z == 20.0).all()


def test_stereo_refinement_is_not_taken_in_by_a_nearer_occluder():
    """A far car's box holding a nearer car's roof: the stereo range stays near the car's own."""
    from twin.calib import Calibration
    from twin.geometry import Camera, Intrinsics
    from twin.lifting import lift_ground
    from twin.objects import Objects
    from twin.products import StereoResult
    from twin.stages.stereo import StereoConfig, refine_objects
    from twin.vocab import SIZE_PRIORS

    cam = Camera.mounted(Intrinsics(720.0, 715.0, 610.0, 180.0, 1242, 375), 1.65, 0.0, 0.0, 0.0)
    calib = Calibration(cam, baseline=0.54)
    box = np.array([[580.0, 170.0, 640.0, 200.0]])
    mono = lift_ground(cam, box, np.array([SIZE_PRIORS["car"]]), np.array([False]))["near_depth"][0]
    depth = np.full((375, 1242), mono, np.float32)
    depth[185:, :] = 0.4 * mono  # the occluder: far nearer than the monocular cues allow
    obj = {"cls": "car", "box": dict(zip(("x1", "y1", "x2", "y2"), box[0].tolist())), "size": list(SIZE_PRIORS["car"])}
    c = StereoConfig()
    res = StereoResult(np.full_like(depth, np.nan), depth, np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8),
                       c.scale, c.block_size, c.disparity_sigma, c.box_samples, c.depth_gate, c.depth_gate_floor)
    rows, _ = refine_objects(Objects.from_rows([obj]), res, calib, c)
    out = rows[0]
    assert out["key"] == 0
    near = np.hypot(*out["center"][:2]) - SIZE_PRIORS["car"][0] / 2
    assert near == pytest.approx(mono, rel=0.05)
