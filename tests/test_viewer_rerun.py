"""The Rerun recording, read back with the rerun SDK: entities and components per frame."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from twin import palette
from twin.marking_shapes import shape
from twin.viewer.rerun_view import RecordingWriter, blueprint, encode_image, record_run, write_recording
from twin.viewer.run_folder import (MeshLibrary, RunFolder, dash_strips, ego_lane_surface, ego_poses, indicator_lit,
                                    lane_strips, read_glb, road_surface, write_glb)
from twin.viewer.screenshots import sample_run
from twin.vocab import DASH_LENGTH, DASH_PERIOD

FRAMES = 12


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    return sample_run(tmp_path_factory.mktemp("viewer") / "run", FRAMES)


def read_recording(path: Path) -> tuple[dict, dict]:
    """``(static, rows)``: static components per entity, and per entity the components
    logged at each frame (rows of every chunk merged by frame index)."""
    from rerun.chunk import RrdReader

    static: dict[str, dict] = defaultdict(dict)
    rows: dict[str, dict[int, dict]] = defaultdict(lambda: defaultdict(dict))
    for chunk in RrdReader(path).store().stream():
        batch = chunk.to_record_batch()
        skip = {"rerun.controls.RowId", "time", "log_time", "log_tick"}
        d = {name: batch.column(name).to_pylist() for name in batch.schema.names if name not in skip}
        if chunk.is_static:
            static[chunk.entity_path].update({k: v[-1] for k, v in d.items()})
            continue
        frames = d.pop("frame")
        for r, f in enumerate(frames):
            for k, v in d.items():
                if v[r] is not None:
                    rows[chunk.entity_path][f][k] = v[r]
    return static, rows


@pytest.fixture(scope="module")
def recording(run_dir, tmp_path_factory):
    rrd = tmp_path_factory.mktemp("rrd") / "twin.rrd"
    stats = record_run(run_dir, rrd)
    static, rows = read_recording(rrd)
    return stats, static, rows


def _rgb(packed: int) -> tuple[int, int, int]:
    return ((packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255)


def test_static_assets_logged_once(recording):
    _, static, rows = recording
    assert static["/world"]["ViewCoordinates:xyz"] is not None
    # the class meshes are static; only their instance poses change per frame
    for cls in ("car", "truck", "bus", "motorcycle", "bicycle", "person", "cone"):
        entity = f"/world/ego/meshes/{cls}"
        assert len(static[entity]["Mesh3D:vertex_positions"]) > 100, entity
        assert "Mesh3D:vertex_positions" not in rows[entity].get(0, {})
        assert set(rows[entity]) == set(range(FRAMES)) or cls in ("bus",), entity
        assert "InstancePoses3D:translations" in rows[entity][min(rows[entity])]
    assert "Mesh3D:vertex_positions" in static["/world/ego/vehicle"]
    assert "/world/ego/meshes/traffic_light_green" in static and "/world/ego/meshes/sign_stop" in static
    assert len(static["/world/ego_path"]["LineStrips3D:strips"][0]) == FRAMES


def test_timelines_ego_and_camera(recording, run_dir):
    _, static, rows = recording
    run = RunFolder(run_dir)
    poses = ego_poses(run)
    ego = rows["/world/ego"]
    assert sorted(ego) == list(range(FRAMES))
    for i in (0, FRAMES - 1):
        assert ego[i]["Transform3D:translation"][0] == pytest.approx([poses[i].x, poses[i].y, 0.0], abs=1e-4)
    assert ego[FRAMES - 1]["Transform3D:translation"][0][0] > 10  # driving forward at 10 m/s
    cam = rows["/world/ego/camera/image"]
    k = run[0].camera.intrinsics
    assert cam[0]["Pinhole:resolution"][0] == [k.width, k.height]
    assert np.allclose(np.reshape(cam[0]["Pinhole:image_from_camera"][0], (3, 3)).T,
                       [[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1]])
    assert all("EncodedImage:blob" in cam[i] for i in range(FRAMES))
    assert rows["/world/ego/camera"][0]["Transform3D:translation"][0] == pytest.approx([0, 0, 1.5])
    for i in range(FRAMES):  # per-stage debug images
        assert "EncodedImage:blob" in rows["/debug/lanes/bev"][i]


def test_lanes_dashed_and_coloured(recording, run_dir):
    _, static, rows = recording
    run = RunFolder(run_dir)
    lanes = rows["/world/ego/lanes"]
    f0 = run[0]
    assert len(lanes[0]["LineStrips3D:strips"]) > len(f0.lanes)  # the dashed line is cut into dashes
    cols = {_rgb(c) for c in lanes[0]["LineStrips3D:colors"]}
    assert palette.LANE_COLORS["white"] in cols and palette.LANE_COLORS["yellow"] in cols
    assert "Mesh3D:vertex_positions" in rows["/world/ego/road"][0]


def test_objects_batched_by_class(recording, run_dir):
    _, static, rows = recording
    run = RunFolder(run_dir)
    last = run[FRAMES - 1]
    cars = [o for o in last.objects if o.cls == "car"]
    boxes = rows["/world/ego/objects/car"][FRAMES - 1]
    assert len(boxes["Boxes3D:centers"]) == len(cars)
    assert any(lbl.startswith("car #1 ") and lbl.endswith("m/s") for lbl in boxes["Boxes3D:labels"])
    assert np.allclose(boxes["Boxes3D:centers"], [o.center for o in cars], atol=1e-4)
    q = boxes["Boxes3D:quaternions"][0]
    assert q[2] == pytest.approx(np.sin(cars[0].yaw / 2), abs=1e-5)  # yaw about z
    assert static["/world/ego/objects/car/labels"]["Points3D:show_labels"] == [True]
    tops = rows["/world/ego/objects/car/labels"][FRAMES - 1]
    assert tops["Points3D:labels"] == boxes["Boxes3D:labels"]
    assert tops["Points3D:positions"][0][2] > cars[0].center[2] + cars[0].size[2] / 2
    poses = rows["/world/ego/meshes/car"][FRAMES - 1]
    assert len(poses["InstancePoses3D:translations"]) == len(cars)
    people = rows["/world/ego/objects/person"][FRAMES - 1]
    assert len(people["Boxes3D:centers"]) == 2
    for k in (0, 1):  # each person an entity of keypoints, which the annotation context connects
        joints = rows[f"/world/ego/skeletons/{k}"][FRAMES - 1]
        assert len(joints["Points3D:positions"]) >= 12 and set(joints["Points3D:class_ids"]) == {0}
        assert len(set(joints["Points3D:keypoint_ids"])) == len(joints["Points3D:keypoint_ids"])
        assert len(rows[f"/world/ego/camera/image/skeletons/{k}"][FRAMES - 1]["Points2D:positions"]) >= 12
    (person,) = static["/world/ego"]["AnnotationContext:context"][0]
    assert person["class_description"]["info"]["label"] == "person"
    assert len(person["class_description"]["keypoint_connections"]) == 19
    assert len(person["class_description"]["keypoint_annotations"]) == 17
    # both people's poses are known: drawn as skeletons, the stock mesh hidden (one zero-scale pose)
    assert rows["/world/ego/meshes/person"][FRAMES - 1]["InstancePoses3D:scales"] == [[0.0, 0.0, 0.0]]
    moving = [o for o in last.objects if o.motion == "moving"]
    assert len(rows["/world/ego/velocity"][FRAMES - 1]["Arrows3D:vectors"]) == len(moving)
    assert len(rows["/world/ego/camera/image/objects"][FRAMES - 1]["Boxes2D:centers"]) == \
        sum(o.box is not None for o in last.objects)


def test_lamps_brake_and_blinking(recording, run_dir):
    _, _, rows = recording
    run = RunFolder(run_dir)
    lamps = rows["/world/ego/lamps"]
    lit = [i for i in range(FRAMES) if indicator_lit(run[i].timestamp)]
    dark = [i for i in range(FRAMES) if not indicator_lit(run[i].timestamp)]
    assert lit and dark
    braking = [i for i in range(FRAMES) if any(o.brake == "on" for o in run[i].objects)]
    for i in braking:
        assert palette.BRAKE_LIT in {_rgb(c) for c in lamps[i]["Boxes3D:colors"]}
    for i in lit:
        assert palette.INDICATOR_LIT in {_rgb(c) for c in lamps[i]["Boxes3D:colors"]}
    for i in dark:
        assert palette.INDICATOR_LIT not in {_rgb(c) for c in lamps.get(i, {}).get("Boxes3D:colors", [])}


def test_traffic_lights_and_signs(recording, run_dir):
    _, _, rows = recording
    run = RunFolder(run_dir)
    for i in range(FRAMES):
        state = run[i].traffic_lights[0].state
        tl = rows["/world/ego/traffic_lights"][i]
        assert tl["Boxes3D:labels"][0].startswith(f"light {state}")
        assert _rgb(tl["Boxes3D:colors"][0]) == palette.light_color(state)
        assert _rgb(rows["/world/ego/traffic_lights/lamp"][i]["Ellipsoids3D:colors"][0]) == palette.light_color(state)
        mesh = rows[f"/world/ego/meshes/traffic_light_{state}"][i]["InstancePoses3D:scales"]
        assert mesh[0][0] > 0
    states = {run[i].traffic_lights[0].state for i in range(FRAMES)}
    assert len(states) >= 2  # the light changed: the other state's mesh got hidden
    labels = rows["/world/ego/signs"][0]["Boxes3D:labels"]
    assert "speed limit 50 km/h" in labels and "STOP" in labels


def test_entities_cleared_when_empty(tmp_path, run_dir):
    """An entity with data on one frame and none on the next gets an empty batch."""
    run = tmp_path / "run"
    (run / "frames").mkdir(parents=True)
    for i in range(3):
        doc = json.loads((Path(run_dir) / "frames" / f"{i:06d}.json").read_text())
        doc["image"] = None
        doc["debug"] = {}
        if i > 0:
            doc["objects"] = [o for o in doc["objects"] if o["cls"] != "motorcycle"]
            doc["traffic_lights"] = []
        (run / "frames" / f"{i:06d}.json").write_text(json.dumps(doc))
    out = write_recording(run, tmp_path / "t.rrd")
    static, rows = read_recording(out)
    assert len(rows["/world/ego/objects/motorcycle"][0]["Boxes3D:centers"]) == 1
    assert rows["/world/ego/objects/motorcycle"][1]["Boxes3D:centers"] == []
    assert rows["/world/ego/meshes/motorcycle"][1]["InstancePoses3D:scales"] == [[0.0, 0.0, 0.0]]
    assert rows["/world/ego/traffic_lights"][2]["Boxes3D:centers"] == []
    assert "/world/ego/camera/image" in rows and "EncodedImage:blob" not in rows["/world/ego/camera/image"][0]


# a stop line, a crosswalk and a left arrow on the sample's road, off its lane lines and objects
MARKINGS = [{"kind": "stop_line", "position": [18.0, 0.3, 0.0], "length": 0.5, "width": 3.0, "heading": 0.02},
            {"kind": "crosswalk", "position": [44.0, 1.5, 0.0], "length": 3.0, "width": 6.0, "heading": 0.05},
            {"kind": "arrow", "arrow": "left", "position": [5.0, 0.0, 0.0], "length": 5.0, "width": 1.2}]


def with_markings(src: Path, dst: Path, frames: int = 3, on: int = 1) -> Path:
    """The first ``frames`` frames of the run ``src`` (no images) as the run ``dst``, with
    :data:`MARKINGS` on frame ``on`` only."""
    (dst / "frames").mkdir(parents=True)
    for i in range(frames):
        doc = json.loads((Path(src) / "frames" / f"{i:06d}.json").read_text())
        doc.update(image=None, debug={}, markings=MARKINGS if i == on else [])
        (dst / "frames" / f"{i:06d}.json").write_text(json.dumps(doc))
    return dst


def test_markings_outlined_and_cleared(tmp_path, run_dir):
    static, rows = read_recording(write_recording(with_markings(run_dir, tmp_path / "run"), tmp_path / "m.rrd"))
    marks = rows["/world/ego/markings"]
    strips = marks[1]["LineStrips3D:strips"]
    assert len(strips) == sum(len(shape(m["kind"], m.get("arrow", "none"), m["width"])) for m in MARKINGS) == 1 + 6 + 2
    assert all(np.allclose(s[0], s[-1]) for s in strips)  # closed outlines
    assert all(s[0][2] > 0 for s in strips)  # on the road, over its surface
    assert [lbl for lbl in marks[1]["LineStrips3D:labels"] if lbl] == ["left arrow"]
    style = static["/world/ego/markings"]
    assert _rgb(style["LineStrips3D:colors"][0]) == palette.MARKING and style["LineStrips3D:show_labels"] == [True]
    assert 0 not in marks and marks[2]["LineStrips3D:strips"] == []  # none before, cleared after


def test_blueprint_and_stats(recording):
    stats, _, _ = recording
    assert stats.frames == FRAMES and stats.bytes > 0
    assert stats.ms_per_frame < 200  # generous: CI machines are shared; see benchmarks/bench_viewers.py
    from rerun.chunk import RrdReader

    assert RrdReader(stats.path).blueprints(), "the recording carries its default blueprint"
    bp = blueprint(["lanes/bev"])
    assert bp is not None


def test_synth_folder_reads_truth(tmp_path, run_dir):
    """A 'twin synth' folder is a run folder whose frames are in truth/."""
    syn = tmp_path / "syn"
    (syn / "truth").mkdir(parents=True)
    (syn / "left").mkdir()
    for i in range(2):
        doc = json.loads((Path(run_dir) / "frames" / f"{i:06d}.json").read_text())
        img = Path(run_dir) / doc["image"]
        (syn / "left" / img.name).write_bytes(img.read_bytes())
        doc["image"] = f"left/{img.name}"
        doc["debug"] = {}
        (syn / "truth" / f"{i:06d}.json").write_text(json.dumps(doc))
    run = RunFolder(syn)
    assert run.frames_dir.name == "truth" and len(run) == 2
    assert run.image_path(run[0]) == (syn / "left" / "000000.jpg").resolve()
    _, rows = read_recording(write_recording(syn, tmp_path / "s.rrd"))
    assert "EncodedImage:blob" in rows["/world/ego/camera/image"][1]


def test_encode_image(tmp_path):
    import cv2

    img = np.random.default_rng(0).integers(0, 255, (20, 30, 3), dtype=np.uint8)
    png = tmp_path / "a.png"
    cv2.imwrite(str(png), img)
    data, media = encode_image(png, "jpeg")
    assert media == "image/jpeg" and data[:2] == b"\xff\xd8"
    data, media = encode_image(png, "keep")  # lossless: the decoded pixels again, not the file's bytes
    assert media == "image/png" and (cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) == img).all()
    assert encode_image(png, "none") is None


def _curve(c0: float, c2: float = 0.0, x0: float = 5.0, x1: float = 50.0, side: str = "other", i: int = 0):
    from twin.schema import Lane

    xs = np.linspace(x0, x1, 20)
    return Lane(id=i, points=np.column_stack([xs, c0 + c2 * xs * xs, np.zeros_like(xs)]).tolist(),
                side=side, confidence=1)


def test_the_road_follows_its_lane_lines():
    # a road curving left, three lines; the rightmost seen only to 20 m
    lanes = [_curve(1.8, 1e-3, side="ego_left"), _curve(-1.8, 1e-3, side="ego_right", i=1),
             _curve(-5.4, 1e-3, x1=20.0, i=2)]
    v, f = road_surface(lanes, margin=0.0)
    left, right = v[0::2], v[1::2]
    assert left[-1, 0] == pytest.approx(50.0) and left[0, 0] == pytest.approx(-12.0)  # to the far end, behind the ego
    far = left[:, 0] > 30.0
    np.testing.assert_allclose(left[far, 1], 1.8 + 1e-3 * left[far, 0] ** 2, atol=0.05)  # curving with the lines
    np.testing.assert_allclose(right[far, 1], left[far, 1] - 7.2, atol=0.2)  # the short line carried on at the width
    assert f.max() < len(v)
    v, _ = ego_lane_surface(lanes)
    np.testing.assert_allclose(v[0::2, 1] - v[1::2, 1], 3.6, atol=0.05)
    # one line alone: one lane wide on the ego's side of it
    v, _ = road_surface([_curve(1.8)], margin=0.0)
    assert (v[0::2, 1] > v[1::2, 1]).all() and v[1, 1] == pytest.approx(1.8 - 3.6, abs=0.05)
    assert road_surface([]) is None and ego_lane_surface([_curve(5.0)]) is None
    # lines that cross make no road between them
    assert road_surface([_curve(1.0, 1e-3), _curve(2.0, -1e-3)]) is None


def test_dashes_stay_on_the_road():
    """Dashes are anchored to the distance driven, so they do not slide with the ego."""
    from twin.schema import Lane

    pts = np.column_stack([np.linspace(0, 60, 31), np.zeros(31), np.zeros(31)])
    a = lane_strips(Lane(id=0, points=pts.tolist(), style="dashed", confidence=1), odometer=0.0)
    # the ego moved 1 m forward: the line comes 1 m closer in the ego frame
    b = lane_strips(Lane(id=0, points=(pts - [1.0, 0, 0]).tolist(), style="dashed", confidence=1), odometer=1.0)
    assert len(a) == round(60 / DASH_PERIOD)
    assert a[1][0, 0] == pytest.approx(b[1][0, 0] + 1.0, abs=1e-6)
    assert len(dash_strips(pts, 0.0)) == len(a)
    assert all(s[-1, 0] - s[0, 0] <= DASH_LENGTH + 1e-6 for s in a)


def test_glb_reader_matches_trimesh_and_round_trips():
    import io

    trimesh = pytest.importorskip("trimesh")
    lib = MeshLibrary()
    if not lib.available:
        pytest.skip("assets/meshes is absent")
    car = lib.get("car")
    ref = trimesh.load(lib.folder / "car.glb", force="mesh", process=False)
    assert np.allclose(ref.vertices, car.vertices) and (ref.faces == car.faces).all()
    assert (np.asarray(ref.visual.vertex_colors) == car.colors).all()
    blob = write_glb(car.vertices, car.faces, car.tinted((10, 20, 30)).colors, car.normals)
    v, f, c, n = read_glb(blob)
    assert np.allclose(v, car.vertices) and (f == car.faces).all() and (c[:, :3] == (10, 20, 30)).all(axis=1).any()
    back = trimesh.load(io.BytesIO(blob), file_type="glb", force="mesh", process=False)
    assert len(back.faces) == len(car.faces)


def test_lane_styles():
    from twin.schema import Lane

    pts = [[x, 1.0, 0.0] for x in range(0, 40, 2)]
    assert len(lane_strips(Lane(id=0, points=pts, style="solid", confidence=1))) == 1
    double = lane_strips(Lane(id=0, points=pts, style="double", confidence=1))
    assert len(double) == 2 and double[0][0, 1] == pytest.approx(1.12) and double[1][0, 1] == pytest.approx(0.88)
    assert len(lane_strips(Lane(id=0, points=pts, style="dashed", confidence=1))) >= 4


def test_cli_view_save(tmp_path, run_dir):
    out = tmp_path / "cli.rrd"
    res = subprocess.run([sys.executable, "-m", "twin", "view", str(run_dir), "--rerun", "--save", str(out)],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert out.is_file() and f"rerun {out}" in res.stdout and f"rerun --serve-web {out}" in res.stdout
    res = subprocess.run([sys.executable, "-m", "twin", "view", str(tmp_path / "missing")], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2 and res.stderr.strip().startswith("twin: error: no such run folder")
    res = subprocess.run([sys.executable, "-m", "twin", "view", str(run_dir), "--viser", "--save", "x.rrd"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "--save" in res.stderr and "Traceback" not in res.stderr


def test_writer_without_meshes(tmp_path, run_dir):
    """Without assets/meshes the objects are solid boxes and nothing fails."""
    import rerun as rr

    rec = rr.RecordingStream("twin-test", recording_id="no-meshes", send_properties=False)
    rec.save(tmp_path / "n.rrd")
    w = RecordingWriter(rec, RunFolder(run_dir), meshes=MeshLibrary(tmp_path / "none"))
    w.log_static()
    for f in RunFolder(run_dir).frames():
        w.log_frame(f)
    w.finish()
    rec.flush()
    rec.disconnect()
    static, rows = read_recording(tmp_path / "n.rrd")
    assert not any(e.startswith("/world/ego/meshes") for e in rows)
    assert static["/world/ego/objects/car"]["Boxes3D:fill_mode"] == [3]  # FillMode.Solid


def test_point_clouds_from_frame_files(tmp_path, run_dir):
    """Point clouds a stage leaves in ``Frame.files`` (binary PLY) become Points3D."""
    from twin.schema import Frame

    if "files" not in Frame.model_fields:
        pytest.skip("this schema has no Frame.files")
    from twin.viewer.run_folder import read_ply_points

    run = tmp_path / "run"
    (run / "frames").mkdir(parents=True)
    xyz = np.array([[5.0, 0.0, 0.5], [6.0, 1.0, 0.2], [7.0, -1.0, 1.0]], np.float32)
    rgb = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], np.uint8)
    v = np.empty(3, np.dtype([("xyz", "<f4", 3), ("rgb", "u1", 3)]))
    v["xyz"], v["rgb"] = xyz, rgb
    header = ("ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
              "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    (run / "files").mkdir()
    (run / "files" / "000000.ply").write_bytes(header.encode() + v.tobytes())
    doc = json.loads((Path(run_dir) / "frames" / "000000.json").read_text())
    doc.update(image=None, debug={}, files={"stereo/points": "files/000000.ply"})
    (run / "frames" / "000000.json").write_text(json.dumps(doc))
    got_xyz, got_rgb = read_ply_points(run / "files" / "000000.ply")
    assert np.allclose(got_xyz, xyz) and (got_rgb == rgb).all()
    _, rows = read_recording(write_recording(run, tmp_path / "p.rrd"))
    pts = rows["/world/ego/points/stereo/points"][0]
    assert np.allclose(pts["Points3D:positions"], xyz) and len(pts["Points3D:colors"]) == 3
