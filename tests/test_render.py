"""``twin render``: the sample run as a video, read back with OpenCV; speed units; bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from twin import palette
from twin.cli import main, parser
from twin.errors import InputError
from twin.schema import Frame, Lead, Object, load_frame
from twin.units import check_units, speed_text, to_units
from twin.viewer.run_folder import RunFolder, lead_label, object_info, object_label
from twin.viewer.screenshots import sample_run
from twin.viewer.video import MISSING, FrameRenderer, Layout, frame_camera, object_text, render_run, run_fps

FRAMES = 6


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    return sample_run(tmp_path_factory.mktemp("render") / "run", FRAMES)


@pytest.fixture(scope="module")
def video(run_dir, tmp_path_factory) -> tuple[Path, list[np.ndarray]]:
    out = tmp_path_factory.mktemp("video") / "sample.mp4"
    assert main(["render", str(run_dir), "--out", str(out), "--units", "kmh", "--quiet"]) == 0
    cap = cv2.VideoCapture(str(out))
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img)
    return out, frames


def _near(bgr, rgb, tol: float = 40.0) -> bool:
    return bool(np.abs(np.asarray(bgr, float) - palette.to_bgr(rgb)).max() <= tol)


def test_video_has_every_frame_at_the_layout_size(video, run_dir):
    out, frames = video
    layout = Layout.fit(640, 360)
    assert len(frames) == FRAMES
    assert frames[0].shape == (layout.h, layout.cam_w + layout.bev_w, 3) == (360, 804, 3)
    cap = cv2.VideoCapture(str(out))
    assert cap.get(cv2.CAP_PROP_FRAME_COUNT) == FRAMES
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(10.0)  # the sample's frame times, 0.1 s apart
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # the temporary file was renamed


def test_boxes_in_class_colour_and_objects_in_the_birds_eye_view(video, run_dir):
    _, frames = video
    frame = load_frame(run_dir / "frames" / "000003.json")
    layout = Layout.fit(640, 360)
    img = frames[3]
    grid = layout.grid
    for tid in (1, 2):  # the car ahead and the truck to its left
        o = next(o for o in frame.objects if o.track_id == tid)
        b = o.box
        rows = np.arange(int(b.y1 + 0.3 * (b.y2 - b.y1)), int(b.y1 + 0.7 * (b.y2 - b.y1)))
        left_edge = np.median(img[rows, int(round(b.x1))], axis=0)  # the camera panel has the image's own size
        assert _near(left_edge, palette.class_color(o.cls)), (o.cls, left_edge)
        raw = np.median(cv2.imread(str(run_dir / frame.image))[rows, int(round(b.x1))], axis=0)
        assert not _near(raw, palette.class_color(o.cls))  # the sample paints its cars shaded: the box made it
        col, row = grid.to_bev(np.array([[o.center[0] - o.size[0] / 4, o.center[1]]]))[0]  # behind its arrow
        assert _near(img[int(row), layout.cam_w + int(col)], palette.class_color(o.cls)), o.cls
    ego_col, ego_row = grid.to_bev(np.array([[-0.9, 0.0]]))[0]
    assert _near(img[int(ego_row), layout.cam_w + int(ego_col)], palette.EGO)


def test_markings_painted_in_the_birds_eye_view(run_dir):
    from twin.marking_shapes import to_ego

    from .test_viewer_rerun import MARKINGS

    run = RunFolder(run_dir)
    layout = Layout.fit(640, 360)
    frame = run[3]
    painted = FrameRenderer(run, layout).draw(Frame.model_validate({**frame.model_dump(), "markings": MARKINGS}))
    bare = FrameRenderer(run, layout).draw(frame)
    # inside the stop line, a crosswalk bar and the left arrow's head, in the marking's (u, v)
    for m, uv in zip(MARKINGS, [(0.0, 1.0), (0.0, 1.5), (0.65, 0.68)]):
        x, y, _ = to_ego([np.array([uv])], m["position"], m.get("heading", 0.0))[0][0]
        col, row = np.round(layout.grid.to_bev(np.array([[x, y]]))[0]).astype(int)
        assert _near(painted[row, layout.cam_w + col], palette.MARKING, 25), m["kind"]
        assert not _near(bare[row, layout.cam_w + col], palette.MARKING, 25), m["kind"]
    assert (painted[:, :layout.cam_w] != bare[:, :layout.cam_w]).any()  # outlined in the camera view too


def test_units_change_the_labels():
    assert speed_text(10.0) == "10.0 m/s"
    assert speed_text(10.0, "kmh") == "36.0 km/h"
    assert speed_text(10.0, "mph") == "22.4 mph"
    assert speed_text(-2.5, "kmh", signed=True) == "-9.0 km/h"
    assert speed_text(None, "kmh") == "–"
    assert to_units(1609.344 / 3600.0, "mph") == pytest.approx(1.0)
    car = Object(cls="car", score=0.9, track_id=7, speed=10.0, motion="moving")
    assert object_label(car) == "car #7 10.0 m/s"  # the default, as the viewers' golden images have it
    assert object_label(car, "kmh") == "car #7 36.0 km/h"
    assert object_label(car.model_copy(update={"carried": 2})) == "car #7 10.0 m/s (carried)"
    assert object_text(car, "mph") == "car #7 22.4 mph moving"
    assert "**speed**: 36.00 km/h" in object_info(car, "kmh")
    lead = Lead(object=0, track_id=7, cls="car", distance=12.0, lateral=0.0, closing_speed=5.0, ttc=2.4)
    assert "closing +18.0 km/h" in lead_label(lead, "kmh") and "closing +5.0 m/s" in lead_label(lead)
    with pytest.raises(InputError, match="unknown speed unit 'knots'"):
        check_units("knots")
    assert parser().parse_args(["view", "RUN", "--viser", "--units", "mph"]).units == "mph"
    assert parser().parse_args(["view", "RUN"]).units == "ms"


def test_both_viewers_show_the_chosen_units(run_dir, tmp_path):
    from twin.viewer.rerun_view import record_run
    from twin.viewer.screenshots import free_port
    from twin.viewer.viser_view import ViserTwin

    from .test_viewer_rerun import read_recording

    rrd = tmp_path / "kmh.rrd"
    record_run(run_dir, rrd, limit=2, units="kmh")
    _, rows = read_recording(rrd)
    labels = rows["/world/ego/objects/car"][1]["Boxes3D:labels"]
    assert any(lbl.startswith("car #1 ") and lbl.endswith(" km/h") for lbl in labels), labels
    assert rows["/plots/ego_speed"][1]["Scalars:scalars"] == [pytest.approx(36.0)]  # 10 m/s
    twin = ViserTwin(run_dir, port=free_port(), units="mph", camera_image=False)
    try:
        assert "ego 22.4 mph" in twin.info.content
        assert any(str(t.label.sent.get("text")).endswith(" mph") for t in twin._tracks.values() if t.label is not None)
    finally:
        twin.stop()


def test_frame_rate_from_run_json_and_camera_on_the_road_plane(run_dir, tmp_path):
    run = RunFolder(run_dir)
    assert run_fps(run) == pytest.approx(10.0)
    copy = tmp_path / "run"
    shutil.copytree(run_dir / "frames", copy / "frames")
    (copy / "run.json").write_text(json.dumps({"config": {"source": {"fps": 5.0}}}))
    assert run_fps(RunFolder(copy)) == 5.0
    frame = run[0]
    assert np.allclose(frame_camera(frame).T_ego_cam, frame.camera.T_ego_cam)
    cam = frame_camera(frame)  # the calibrated mounting written as a road plane gives the same camera
    def on(pitch: float, roll: float, height: float) -> Frame:
        return Frame.model_validate({**frame.model_dump(), "ground": {"pitch": pitch, "roll": roll, "height": height,
                                                                      "source": "mono"}})

    assert np.allclose(frame_camera(on(cam.pitch, cam.roll, cam.height)).T_ego_cam, frame.camera.T_ego_cam, atol=1e-9)
    tilted = on(cam.pitch + 0.02, 0.0, 1.6)
    assert frame_camera(tilted).pitch == pytest.approx(cam.pitch + 0.02) and frame_camera(tilted).height == 1.6


def test_missing_image_is_a_grey_canvas_with_a_note(run_dir, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    frame = load_frame(copy / "frames" / "000002.json")
    (copy / frame.image).unlink()
    run = RunFolder(copy)
    img = FrameRenderer(run, Layout.fit(640, 360), "kmh").draw(frame)
    assert (img[300:350, 20:60] == MISSING).all()  # below the boxes, left of the lanes
    note = img[170:190, 200:440]
    assert (note > 200).any() and (note == MISSING).all(axis=-1).mean() > 0.3  # light text on the grey


def test_bad_inputs_are_one_line_errors(run_dir, tmp_path, capsys):
    def error(*args) -> str:
        assert main(["render", *map(str, args), "--quiet"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("twin: error:"), err
        return err[0]

    out = tmp_path / "v.mp4"
    assert "no such run folder" in error(tmp_path / "missing", "--out", out)
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert "is not a folder" in error(run_dir, "--out", blocker / "v.mp4")
    assert "it is a folder" in error(run_dir, "--out", tmp_path)
    assert ".mp4" in error(run_dir, "--out", tmp_path / "v.avi")
    assert "--fps" in error(run_dir, "--out", out, "--fps", "0")
    assert "--width" in error(run_dir, "--out", out, "--width", "10")
    with pytest.raises(SystemExit) as e:  # argparse's choices: usage and one error line
        main(["render", str(run_dir), "--out", str(out), "--units", "knots"])
    assert e.value.code == 2 and "invalid choice: 'knots'" in capsys.readouterr().err
    # a broken frame halfway: an error, and neither the video nor its temporary file is left
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    (copy / "frames" / "000004.json").write_text('{"index": 4}')
    assert "000004.json is not a valid scene frame" in error(copy, "--out", out)
    assert list(tmp_path.glob("*.mp4")) == [] and list(tmp_path.glob(".*")) == []


def test_width_scales_the_whole_frame(run_dir, tmp_path):
    out = tmp_path / "small.mp4"
    stats = render_run(run_dir, out, width=401, fps=4.0, progress=False)
    cap = cv2.VideoCapture(str(out))
    assert stats.size == (400, 180) and stats.frames == FRAMES
    assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (400, 180)
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(4.0)
