"""`twin export`: each format read back and checked against the scene it came from
(CSV rows, KITTI lines through twin's own KITTI reader, OpenLABEL against ASAM's JSON
schema, MCAP through the mcap reader), and bad input as one error line."""

from __future__ import annotations

import csv
import json
import math
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from twin.cli import main
from twin.export import FORMATS, export
from twin.export.csv import COLUMNS
from twin.export.kitti import TYPES, camera
from twin.kitti import read_tracking_labels
from twin.viewer.run_folder import RunFolder
from twin.viewer.screenshots import sample_run

FRAMES = 8


@pytest.fixture(scope="module")
def sample(tmp_path_factory) -> Path:
    """The viewers' sample scene (every class, lanes, signs, a light, camera images, ego motion)."""
    return sample_run(tmp_path_factory.mktemp("export") / "run", FRAMES)


@pytest.fixture
def run(sample, tmp_path) -> Path:
    """A fresh copy of the sample run (tests edit it)."""
    return Path(shutil.copytree(sample, tmp_path / "run"))


def scene(run: Path) -> list:
    return list(RunFolder(run))


def _edit(run: Path, i: int, edit) -> None:
    p = run / "frames" / f"{i:06d}.json"
    doc = json.loads(p.read_text())
    edit(doc)
    p.write_text(json.dumps(doc))


# ------------------------------------------------------------------------------ csv --
def test_csv_one_row_per_object_per_frame(run, tmp_path):
    def unknowns(doc):
        doc["objects"][0].update(speed=None, velocity=None, track_id=None, motion="unknown")
    _edit(run, 3, unknowns)
    out = tmp_path / "t.csv"
    assert "rows" in export(run, "csv", out)
    with out.open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == COLUMNS
    frames = scene(run)
    assert len(rows) == sum(len(f.objects) for f in frames)
    by_key = {(int(r["frame"]), r["track_id"], r["class"]): r for r in rows}
    for f in frames:
        for o in f.objects:
            r = by_key[(f.index, "" if o.track_id is None else str(o.track_id), o.cls)]
            assert float(r["timestamp_s"]) == f.timestamp
            assert [float(r[k]) for k in ("x_m", "y_m", "z_m")] == o.center
            assert [float(r[k]) for k in ("length_m", "width_m", "height_m")] == o.size
            assert float(r["yaw_rad"]) == o.yaw and r["brake"] == o.brake and r["indicator"] == o.indicator
    odd = by_key[(3, "", frames[3].objects[0].cls)]
    assert odd["speed_mps"] == odd["vx_mps"] == "" and odd["motion"] == "unknown"  # unknown: empty, or said


# ---------------------------------------------------------------------------- kitti --
def test_kitti_lines_parse_and_boxes_match(run, tmp_path):
    out = tmp_path / "0000.txt"
    export(run, "kitti", out)
    labels = read_tracking_labels(out)  # twin's reader of KITTI tracking labels: the same 17 fields
    frames = {f.index: f for f in scene(run)}
    n = 0
    for index, lines in labels.items():
        f = frames[index]
        cam = camera(f.camera)
        objs = {o.track_id: o for o in f.objects}
        for lb in lines:
            o = objs[lb.track_id]
            n += 1
            assert lb.kind == TYPES[o.cls]
            assert lb.box == pytest.approx((o.box.x1, o.box.y1, o.box.x2, o.box.y2), abs=0.006)
            h, w, l = lb.dims
            assert (l, w, h) == pytest.approx(o.size, abs=1e-6)
            bottom = cam.cam_to_ego(np.array(lb.location))[0]  # bottom centre, camera frame -> ego
            assert bottom + [0, 0, h / 2] == pytest.approx(o.center, abs=1e-5)
            # rotation_y about camera y: the heading in the camera frame is (cos ry, 0, -sin ry); the
            # camera is pitched 0.04 rad to the road, so a heading on the road is off its xz plane a little
            d = cam.R @ np.array([math.cos(lb.rotation_y), 0.0, -math.sin(lb.rotation_y)])
            assert math.atan2(d[1], d[0]) == pytest.approx(o.yaw, abs=1e-3)
            ray = math.atan2(lb.location[0], lb.location[2])
            assert math.remainder(lb.alpha - (lb.rotation_y - ray), 2 * math.pi) == pytest.approx(0, abs=1e-5)
            assert lb.occluded == 3 and lb.truncated == int(o.truncated)
    written = [o for f in frames.values() for o in f.objects if o.cls in TYPES and o.box is not None]
    assert n == len(written) > 0
    assert "cone" not in {o.cls for o in written}


def test_kitti_projects_a_missing_box_and_skips_untracked(run, tmp_path):
    f0 = scene(run)[0]
    car = next(i for i, o in enumerate(f0.objects) if o.track_id == 1)
    def edit(doc):
        doc["objects"][car]["box"] = None
        doc["objects"][car + 1]["track_id"] = None
    _edit(run, 0, edit)
    out = tmp_path / "0000.txt"
    export(run, "kitti", out)
    lines = read_tracking_labels(out)[0]
    mine = next(lb for lb in lines if lb.track_id == 1)
    b = f0.objects[car].box  # the box the renderer drew from the same 3D box: the projection bounds it
    assert mine.box == pytest.approx((b.x1, b.y1, b.x2, b.y2), abs=3.0)
    assert f0.objects[car + 1].track_id not in {lb.track_id for lb in lines}


# ------------------------------------------------------------------------ openlabel --
def test_openlabel_validates_against_the_asam_schema(run, tmp_path):
    checker = pytest.importorskip("openlabel_checker", reason="openlabel-checker (the official ASAM OpenLABEL 1.0 "
                                  "JSON schema) is not installed: pip install openlabel-checker")
    out = tmp_path / "t.json"
    export(run, "openlabel", out)
    report = checker.check_file(str(out))
    assert [i.to_dict() for i in report.issues] == []  # schema and the checker's structural checks
    ol = json.loads(out.read_text())["openlabel"]
    frames = scene(run)
    assert ol["metadata"]["schema_version"] == "1.0.0"
    assert ol["coordinate_systems"]["camera"]["pose_wrt_parent"]["matrix4x4"] == sum(frames[0].camera.T_ego_cam, [])
    k = frames[0].camera.intrinsics
    pin = ol["streams"]["camera"]["stream_properties"]["intrinsics_pinhole"]
    assert pin["camera_matrix"][:3] == [k.fx, 0.0, k.cx] and (pin["width_px"], pin["height_px"]) == (k.width, k.height)
    assert len(ol["frames"]) == len(frames)
    types = {uid: o["type"] for uid, o in ol["objects"].items()}
    for f in frames:
        fr = ol["frames"][str(f.index)]
        props = fr["frame_properties"]
        assert props["timestamp"] == f.timestamp and props["streams"]["camera"]["uri"] == f.image
        assert "ego_to_odom" in props["transforms"]
        data = [fr["objects"][uid]["object_data"] for uid in fr["objects"]]
        assert sum(types[uid] == "lane_line" for uid in fr["objects"]) == len(f.lanes)
        assert sum(types[uid] == "traffic_sign" for uid in fr["objects"]) == len(f.signs)
        boxes = sorted(tuple(c["val"]) for d in data for c in d.get("cuboid", []))
        assert boxes == sorted((*o.center, 0.0, 0.0, o.yaw, *o.size) for o in f.objects)
        lines = sorted(tuple(p["val"]) for d in data for p in d.get("poly3d", []))
        assert lines == sorted(tuple(v for p in lane.points for v in p) for lane in f.lanes)
        kinds = sorted(t["val"] for d in data for t in d.get("text", []) if t["name"] == "kind")
        assert kinds == sorted(s.kind for s in f.signs)
    x = frames[-1].ego.speed * frames[-1].timestamp  # the ego drives a gentle curve: about its arc length
    assert ol["frames"][str(frames[-1].index)]["frame_properties"]["transforms"]["ego_to_odom"][
        "transform_src_to_dst"]["translation"][0] == pytest.approx(x, rel=0.01)


# ----------------------------------------------------------------------------- mcap --
def _read_mcap(path: Path) -> tuple[dict[str, str], dict[str, list]]:
    """``(schema name by topic, decoded messages by topic)``."""
    reader_mod = pytest.importorskip("mcap.reader", reason="mcap is not installed: pip install \"twin[export]\"")
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    schemas, messages, classes = {}, {}, {}
    with path.open("rb") as f:
        for schema, channel, msg in reader_mod.make_reader(f).iter_messages(log_time_order=True):
            if schema.name not in classes:
                pool = descriptor_pool.DescriptorPool()
                for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                    pool.Add(fd)
                classes[schema.name] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
            schemas[channel.topic] = schema.name
            messages.setdefault(channel.topic, []).append(classes[schema.name].FromString(msg.data))
    return schemas, messages


def test_mcap_reads_back_with_topics_and_counts(run, tmp_path):
    pytest.importorskip("foxglove", reason="foxglove-sdk is not installed: pip install \"twin[export]\"")
    out = tmp_path / "t.mcap"
    export(run, "mcap", out)
    schemas, msgs = _read_mcap(out)
    n = FRAMES
    assert schemas == {"/scene/objects": "foxglove.SceneUpdate", "/scene/lanes": "foxglove.SceneUpdate",
                       "/scene/signs": "foxglove.SceneUpdate", "/scene/traffic_lights": "foxglove.SceneUpdate",
                       "/tf": "foxglove.FrameTransform", "/camera/image": "foxglove.CompressedImage",
                       "/camera/calibration": "foxglove.CameraCalibration"}
    assert {t: len(m) for t, m in msgs.items()} == {**dict.fromkeys(schemas, n), "/tf": 2 * n}
    frames = scene(run)
    for f, objs, lanes, signs in zip(frames, msgs["/scene/objects"], msgs["/scene/lanes"], msgs["/scene/signs"]):
        assert sorted(e.id for e in objs.entities) == sorted(f"object/{o.track_id}" for o in f.objects)
        assert len(objs.deletions) == 1  # the previous frame's entities go first
        cube = {e.id: e.cubes[0] for e in objs.entities}[f"object/{f.objects[0].track_id}"]
        assert [cube.pose.position.x, cube.pose.position.y, cube.pose.position.z] == pytest.approx(f.objects[0].center)
        assert [len(e.lines[0].points) for e in lanes.entities] == [len(lane.points) for lane in f.lanes]
        assert len(signs.entities) == len(f.signs)
    assert msgs["/camera/image"][0].format == "jpeg" and msgs["/camera/image"][0].data[:2] == b"\xff\xd8"
    cal = msgs["/camera/calibration"][0]
    k = frames[0].camera.intrinsics
    assert (cal.width, cal.height, cal.K[0], cal.K[2]) == (k.width, k.height, k.fx, k.cx)
    world = [t for t in msgs["/tf"] if t.parent_frame_id == "world"]
    assert len(world) == n and world[-1].child_frame_id == "ego" and world[-1].translation.x > 5
    stamp = world[-1].timestamp
    assert stamp.seconds + stamp.nanos * 1e-9 == pytest.approx(frames[-1].timestamp)


def test_mcap_without_ego_motion_or_images(run, tmp_path):
    pytest.importorskip("foxglove", reason="foxglove-sdk is not installed: pip install \"twin[export]\"")
    for i in range(FRAMES):
        _edit(run, i, lambda doc: doc["ego"].update(speed=None, yaw_rate=None))
    shutil.rmtree(run / "images")
    out = tmp_path / "t.mcap"
    export(run, "mcap", out)
    _, msgs = _read_mcap(out)
    assert "/camera/image" not in msgs
    assert {(t.parent_frame_id, t.child_frame_id) for t in msgs["/tf"]} == {("ego", "camera")}


def test_missing_optional_package_names_the_extra(run, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "foxglove", None)  # import foxglove now raises ImportError
    assert main(["export", str(run), "--format", "mcap", "--out", str(tmp_path / "t.mcap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "foxglove-sdk" in err[0] and "twin[export]" in err[0], err
    assert list(tmp_path.glob("*mcap*")) == []


# ------------------------------------------------------------------------ bad input --
def _one_line_error(argv: list[str], capsys, text: str) -> None:
    assert main(argv) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("twin: error: ") and text in err[0], err


def test_bad_input_is_one_line(run, tmp_path, capsys):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    _one_line_error(["export", str(tmp_path / "nope"), "--format", "csv", "--out", str(tmp_path / "o.csv")], capsys,
                    "no such run folder")
    _one_line_error(["export", str(run), "--format", "xls", "--out", str(tmp_path / "o.xls")], capsys,
                    "unknown export format 'xls' (available: csv, kitti, openlabel, mcap)")
    _one_line_error(["export", str(run), "--format", "csv", "--out", str(tmp_path)], capsys, "it is a folder")
    _one_line_error(["export", str(run), "--format", "csv", "--out", str(a_file / "o.csv")], capsys,
                    "is not a folder")
    if Path("/proc/self").is_dir():  # unwritable even for root
        _one_line_error(["export", str(run), "--format", "kitti", "--out", "/proc/o.txt"], capsys,
                        "cannot write the export /proc/o.txt")
    # a broken frame: one line naming it, and the file already there is left as it was
    (run / "frames" / "000002.json").write_text('{"index": 2}')
    for fmt in FORMATS:
        _one_line_error(["export", str(run), "--format", fmt, "--out", str(a_file)], capsys, "000002.json")
    assert a_file.read_text() == "x" and list(tmp_path.glob(".*.tmp")) == []


def test_cli_writes_and_says_what(run, tmp_path, capsys):
    out = tmp_path / "sub" / "t.csv"
    assert main(["export", str(run), "--format", "csv", "--out", str(out), "--quiet"]) == 0
    said = capsys.readouterr().out
    assert f"wrote csv to {out} ({FRAMES} frames," in said and out.is_file()
