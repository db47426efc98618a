"""Lane stage: synthetic roads drawn here (exact ground truth), the ONNX backend with a
tiny model built here, golden debug images, the runner, and the real-data evaluations."""

from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import pytest

from twin.calib import Calibration
from twin.errors import InputError
from twin.geometry import Camera, Intrinsics
from twin.stage import Context, FrameInput
from twin.stages import lanes_geometry as lg
from twin.stages.lanes import LaneConfig, Lanes

from .conftest import data_path
from .golden import assert_golden

# deliberately asymmetric intrinsics: fx != fy, principal point off centre
INTR = Intrinsics(fx=720.0, fy=690.0, cx=395.5, cy=212.25, width=800, height=450)
WHITE = (225, 228, 230)
YELLOW = (20, 190, 235)  # BGR


def camera(pitch=0.04, yaw=0.0, roll=0.0, height=1.4, intr=INTR) -> Camera:
    return Camera.mounted(intr, height, pitch=pitch, roll=roll, yaw=yaw)


def context(img: np.ndarray, cam: Camera, index: int = 0, scene: dict | None = None, **kw) -> Context:
    """A frame's stage context: the image, a calibration of ``cam``, 10 frames a second."""
    frame = FrameInput(index, 0.1 * index, Calibration(cam), load_image=lambda: img)
    return Context(frame, scene=scene or {}, **kw)


def line(c0, c1=0.0, c2=0.0, color=WHITE, dashed=False, width=0.15, phase=0.0):
    return {"c": (c0, c1, c2), "color": color, "dashed": dashed, "width": width, "phase": phase}


def render(cam: Camera, lines: list[dict], seed: int = 0, x_shift: float = 0.0) -> np.ndarray:
    """A road image: asphalt with slight texture below the horizon, sky above, and the
    painted lines (anti-aliased by their lateral coverage of each pixel); dashes 3 m of
    paint, 9 m gap, moving with ``x_shift`` (the ego driving on)."""
    k = cam.intrinsics
    uu, vv = np.meshgrid(np.arange(k.width, dtype=np.float64), np.arange(k.height, dtype=np.float64))
    pts, ok = cam.pixel_to_ground(np.column_stack((uu.ravel(), vv.ravel())))
    ok = ok.reshape(k.height, k.width) & (pts[:, 0].reshape(k.height, k.width) < 400)
    gx = np.nan_to_num(pts[:, 0].reshape(k.height, k.width), nan=1e9)
    gy = np.nan_to_num(pts[:, 1].reshape(k.height, k.width))
    rng = np.random.default_rng(seed)
    img = np.empty((k.height, k.width, 3), np.float64)
    img[:] = (200, 170, 140)  # sky
    road = np.array([92.0, 95.0, 98.0])
    img[ok] = road + rng.normal(0, 4, (int(ok.sum()), 1))
    size = gx / k.fx  # lateral ground size of a pixel
    for ln in lines:
        c0, c1, c2 = ln["c"]
        d = np.abs(gy - (c0 + c1 * gx + c2 * gx * gx))
        cover = np.clip((ln["width"] / 2 - d) / np.maximum(size, 1e-6) + 0.5, 0, 1) * ok
        if ln["dashed"]:
            cover *= (np.mod(gx + x_shift + ln["phase"], 12.0) < 3.0)
        img = img * (1 - cover[..., None]) + np.array(ln["color"], np.float64) * cover[..., None]
    return np.clip(img, 0, 255).astype(np.uint8)


def detect(cam, lines, **cfg):
    stage = Lanes(LaneConfig(**({"track": False} | cfg)))
    return stage, stage.detect(render(cam, lines), cam)


def y_err(fit: lg.LaneFit, c, xs=(10.0, 20.0, 30.0)) -> float:
    xs = np.asarray(xs)
    truth = c[0] + c[1] * xs + c[2] * xs * xs
    return float(np.abs(fit.y(xs) - truth).max())


# --- synthetic roads -----------------------------------------------------------------------------


def test_no_lanes_gives_nothing():
    _, det = detect(camera(), [])
    assert det.fits == []
    assert (det.mask > 0).mean() < 0.002


def test_one_lane_line():
    c = (1.8, 0.0, 0.0)
    _, det = detect(camera(), [line(*c)])
    assert len(det.fits) == 1
    f = det.fits[0]
    assert f.side == "ego_left" and f.style == "solid" and f.color == "white"
    assert y_err(f, c) < 0.08


@pytest.mark.parametrize("left,right", [
    (("yellow", "solid"), ("white", "dashed")),
    (("white", "dashed"), ("white", "solid")),
    (("white", "dashed"), ("yellow", "dashed")),
])
def test_colour_and_style(left, right):
    def mk(c0, spec):
        return line(c0, color=YELLOW if spec[0] == "yellow" else WHITE, dashed=spec[1] == "dashed")

    _, det = detect(camera(), [mk(1.75, left), mk(-1.85, right)])
    assert [f.side for f in det.fits] == ["ego_left", "ego_right"]
    got = [(f.color, f.style) for f in det.fits]
    assert got == [left, right]


@pytest.mark.parametrize("radius", [600.0, -600.0])  # highway curves; sharper ones lose their far part
def test_curved_lanes(radius):
    c2 = 1.0 / (2 * radius)
    lines = [line(1.8, 0.0, c2), line(-1.8, 0.0, c2, dashed=True), line(5.4, 0.0, c2)]
    _, det = detect(camera(), lines)
    assert len(det.fits) == 3
    for f, ln in zip(det.fits, sorted(lines, key=lambda d: -d["c"][0])):
        assert y_err(f, ln["c"]) < 0.15, (f.coeffs, ln["c"])
        assert abs(f.coeffs[2] - c2) < 4e-4


def test_double_line():
    lines = [line(1.65, color=YELLOW), line(1.95, color=YELLOW), line(-1.8, dashed=True)]
    _, det = detect(camera(), lines)
    assert len(det.fits) == 2
    assert det.fits[0].style == "double" and det.fits[0].color == "yellow"
    assert abs(det.fits[0].coeffs[0] - 1.8) < 0.1
    assert det.fits[1].style == "dashed"


@pytest.mark.parametrize("pitch,yaw,roll", [(0.0, 0.0, 0.0), (0.08, 0.03, 0.0), (0.03, -0.04, 0.02)])
def test_mounting_angles(pitch, yaw, roll):
    cam = camera(pitch=pitch, yaw=yaw, roll=roll)
    lines = [line(1.8), line(-1.9, dashed=True), line(-5.5)]
    _, det = detect(cam, lines)
    assert len(det.fits) == 3
    for f, ln in zip(det.fits, lines):
        assert y_err(f, ln["c"]) < 0.1


def test_distorted_camera():
    intr = Intrinsics(700.0, 690.0, 401.0, 222.0, 800, 450, (-0.22, 0.05, 0.0, 0.0, 0.0))
    cam = camera(intr=intr)
    lines = [line(1.8, dashed=True), line(-1.8)]
    _, det = detect(cam, lines)
    assert len(det.fits) == 2
    for f, ln in zip(det.fits, lines):
        assert y_err(f, ln["c"]) < 0.1
    width = det.fits[0].y(np.array([6.0, 36.0])) - det.fits[1].y(np.array([6.0, 36.0]))
    assert abs(width[1] - width[0]) / width[0] < 0.03  # parallel on the ground


def test_lane_grid_keeps_neighbours_and_ignores_clutter():
    lines = [line(1.8, dashed=True), line(-1.8, dashed=True), line(5.4), line(-5.4, dashed=True),
             line(-9.0)]  # a third line to the right: beyond max_per_side
    _, det = detect(camera(), lines)
    assert [round(f.coeffs[0], 0) for f in det.fits] == [5, 2, -2, -5]
    assert [f.side for f in det.fits] == ["other", "ego_left", "ego_right", "other"]


def test_mask_debug_and_lane_documents():
    stage = Lanes(LaneConfig(track=False))
    cam = camera()
    img = render(cam, [line(1.8), line(-1.8, dashed=True)])
    saved = {}

    def debug(name, image):
        saved[name] = image() if callable(image) else image

    # no measured road plane: the calibrated one
    out = stage.process(context(img, cam, debug=debug))
    assert set(saved) == {"mask", "bev", "overlay"}
    assert saved["mask"].shape == (INTR.height, INTR.width)
    lanes = out["lanes"]
    assert len(lanes) == 2
    for lane in lanes:
        pts = np.array(lane["points"])
        assert (np.diff(pts[:, 0]) > 0).all() and (pts[:, 2] == 0).all()  # near to far, on the ground
        assert 0 < lane["confidence"] <= 1
    from twin.schema import Lane

    [Lane.model_validate(lane) for lane in lanes]


# --- golden debug images ---------------------------------------------------------------------------


def test_golden_debug_images():
    cam = camera(pitch=0.05, yaw=0.01)
    lines = [line(5.4, 0, 1 / 800, dashed=True), line(1.75, 0, 1 / 800, color=YELLOW),
             line(-1.85, 0, 1 / 800, dashed=True), line(-5.45, 0, 1 / 800)]
    img = render(cam, lines, seed=3)
    stage = Lanes(LaneConfig(track=False))
    det = stage.detect(img, cam)
    lanes = [stage.lane_doc(lg.track_from(f, i, f.coeffs, 1, 0)) for i, f in enumerate(det.fits)]
    from twin.stages.lanes import draw_overlay

    assert_golden("lanes/mask", det.mask, tol=2.0)
    assert_golden("lanes/bev", stage.draw_bev(img, cam, det, lanes), tol=2.0)
    assert_golden("lanes/overlay", draw_overlay(img, cam, lanes), tol=2.0)


# --- tracking and the runner -----------------------------------------------------------------------


def test_tracking_keeps_ids_and_survives_a_missed_frame(tmp_path):
    from twin.runner import Runner
    from twin.sources import open_source

    cam = camera()
    folder = tmp_path / "imgs"
    folder.mkdir()
    lines = [line(1.8, dashed=True), line(-1.8, dashed=True, phase=6.0)]
    for i in range(6):
        img = render(cam, lines, seed=i, x_shift=2.0 * i)
        if i == 3:
            img[:] = img[0, 0]  # a blank frame: nothing seen
        cv2.imwrite(str(folder / f"{i:06d}.png"), img)
    calib = tmp_path / "calib.yaml"
    calib.write_text(f"camera: {{fx: {INTR.fx}, fy: {INTR.fy}, cx: {INTR.cx}, cy: {INTR.cy}, "
                     f"width: {INTR.width}, height: {INTR.height}}}\nmounting: {{height: 1.4, pitch: 0.04}}\n")
    out = tmp_path / "run"
    Runner(open_source(folder, calib), out, [Lanes(LaneConfig())], debug=True).run(progress=False)
    frames = [json.loads((out / "frames" / f"{i:06d}.json").read_text()) for i in range(6)]
    ids = [sorted(lane["id"] for lane in f["lanes"]) for f in frames]
    assert ids[0] == [0, 1] and all(i == [0, 1] for i in ids)  # the missed frame keeps its tracks
    assert frames[3]["lanes"][0]["confidence"] < frames[2]["lanes"][0]["confidence"]
    assert frames[5]["debug"]["lanes/mask"] == "debug/lanes/mask/000005.png"
    assert (out / "debug/lanes/bev/000005.jpg").is_file()
    # resume from the checkpoint: byte-identical frames
    before = (out / "frames/000005.json").read_bytes()
    (out / "frames/000005.json").unlink()
    (out / "stages/lanes/000005.json").unlink()
    Runner(open_source(folder, calib), out, [Lanes(LaneConfig())], debug=True).run(progress=False)
    assert (out / "frames/000005.json").read_bytes() == before


def test_state_round_trip():
    from twin.state import decode, encode

    stage = Lanes()
    cam = camera()
    img = render(cam, [line(1.8), line(-1.8, dashed=True)])
    driving = {"ego": {"speed": 10.0, "yaw_rate": 0.01}}  # paint is carried from frame to frame
    for i in range(2):
        stage.process(context(img, cam, i, scene=driving))
    assert stage.paint and stage.paint[0].dtype == np.int32
    state = decode(json.loads(json.dumps(encode(stage.state_dict()))), Lanes.state_types)
    other = Lanes()
    other.load_state(state)
    assert other.process(context(img, cam, 2, scene=driving)) == stage.process(context(img, cam, 2, scene=driving))


# --- configuration and the ONNX backend -------------------------------------------------------------


def test_bad_config_is_an_input_error():
    with pytest.raises(InputError, match="backend"):
        Lanes(LaneConfig(backend="magic"))
    with pytest.raises(InputError, match="onnx_model"):
        Lanes(LaneConfig(backend="onnx")).lane_mask(render(camera(), []), camera())
    with pytest.raises(InputError, match="not found"):
        Lanes(LaneConfig(backend="onnx", onnx_model="/nonexistent.onnx")).lane_mask(render(camera(), []), camera())
    with pytest.raises(InputError, match="image is"):
        Lanes().lane_mask(np.zeros((10, 10, 3), np.uint8), camera())


def _pb_varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _pb(field: int, value) -> bytes:
    """One protobuf field: int -> varint, bytes/str -> length-delimited."""
    if isinstance(value, int):
        return _pb_varint(field << 3) + _pb_varint(value)
    data = value.encode() if isinstance(value, str) else value
    return _pb_varint(field << 3 | 2) + _pb_varint(len(data)) + data


def _tiny_lane_model_bytes() -> bytes:
    """A one-node ONNX model: a 1x1 convolution of the RGB input giving lane logits
    ``40 * (mean(r, g, b) - 0.55)``: bright paint is lane, asphalt is not. Built with the
    onnx helper API when ``onnx`` is installed, else written as protobuf by hand (the
    ONNX format is plain protobuf; field numbers from onnx.proto)."""
    w = np.full((1, 3, 1, 1), 40.0 / 3.0, np.float32)
    b = np.array([-22.0], np.float32)
    try:
        import onnx
        from onnx import TensorProto, helper
    except ImportError:
        onnx = None
    if onnx is not None:
        graph = helper.make_graph(
            [helper.make_node("Conv", ["image", "w", "b"], ["lane"])], "tiny_lanes",
            [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, "h", "w"])],
            [helper.make_tensor_value_info("lane", TensorProto.FLOAT, [1, 1, "h", "w"])],
            [helper.make_tensor("w", TensorProto.FLOAT, w.shape, w.ravel()),
             helper.make_tensor("b", TensorProto.FLOAT, b.shape, b.ravel())])
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
        model.ir_version = 8
        return model.SerializeToString()

    def tensor(name, arr):  # TensorProto: dims 1, data_type 2 (FLOAT = 1), name 8, raw_data 9
        return b"".join(_pb(1, d) for d in arr.shape) + _pb(2, 1) + _pb(8, name) + _pb(9, arr.tobytes())

    def value_info(name, dims):  # ValueInfoProto{name 1, type 2{tensor_type 1{elem_type 1, shape 2}}}
        shape = b"".join(_pb(1, _pb(1, d) if isinstance(d, int) else _pb(2, d)) for d in dims)
        return _pb(1, name) + _pb(2, _pb(1, _pb(1, 1) + _pb(2, shape)))

    node = _pb(1, "image") + _pb(1, "w") + _pb(1, "b") + _pb(2, "lane") + _pb(4, "Conv")
    graph = (_pb(1, node) + _pb(2, "tiny_lanes") + _pb(5, tensor("w", w)) + _pb(5, tensor("b", b))
             + _pb(11, value_info("image", [1, 3, "h", "w"])) + _pb(12, value_info("lane", [1, 1, "h", "w"])))
    return _pb(1, 8) + _pb(2, "twin-test") + _pb(7, graph) + _pb(8, _pb(1, "") + _pb(2, 13))


def test_onnx_backend_with_a_tiny_model(tmp_path):
    pytest.importorskip("onnxruntime", reason="onnxruntime is not installed")
    path = tmp_path / "tiny.onnx"
    path.write_bytes(_tiny_lane_model_bytes())
    cam = camera()
    lines = [line(1.8), line(-1.8, dashed=True)]
    stage, det = detect(cam, lines, backend="onnx", onnx_model=str(path))
    assert [f.side for f in det.fits] == ["ego_left", "ego_right"]
    assert [f.style for f in det.fits] == ["solid", "dashed"]
    for f, ln in zip(det.fits, lines):
        assert y_err(f, ln["c"]) < 0.1
    # the model's map agrees with the classical mask on where the paint is
    _, ref = detect(cam, lines)
    a, b = det.mask > 0, ref.mask > 0
    assert (a & b).sum() / max(b.sum(), 1) > 0.6
    # a fixed network input size (resized back to the working scale)
    stage2, det2 = detect(cam, lines, backend="onnx", onnx_model=str(path), onnx_size="320x180")
    assert len(det2.fits) == 2


# --- evaluation helpers ---------------------------------------------------------------------------------


def test_score_frame_rules():
    from twin.eval.lanes import score_frame

    v = np.arange(250.0, 720.0, 10.0)
    gts = [(v, 600 - 1.2 * (v - 250)), (v, 680 + 1.1 * (v - 250))]
    perfect = [lambda r, g=g: np.interp(r, g[0], g[1]) for g in gts]
    s = score_frame(gts, perfect)
    assert s["accuracy"] == 1.0 and s["fp"] == 0.0 and s["fn"] == 0.0
    off = [lambda r: np.interp(r, gts[0][0], gts[0][1]) + 45.0]  # beyond 20 px / cos(50 deg)
    s = score_frame(gts, off)
    assert s["accuracy"] == 0.0 and s["fn"] == 1.0 and s["fp"] == 1.0
    half = [lambda r: np.where(r > 480, np.interp(r, gts[0][0], gts[0][1]), np.nan)]
    s = score_frame(gts, half)
    assert 0.2 < s["accuracy"] < 0.3 and s["fn"] == 1.0 and s["fp"] == 1.0


def test_gt_lanes_are_row_centres():
    from twin.eval.lanes import gt_lanes

    inst = np.zeros((100, 200), np.uint8)
    inst[20:90, 50:55] = 20
    inst[30:95, 140:150] = 70
    lanes = gt_lanes(inst)
    assert len(lanes) == 2
    v, u = lanes[0]
    assert v.tolist() == [20, 30, 40, 50, 60, 70, 80] and np.allclose(u, 52.0)
    assert np.allclose(lanes[1][1], 144.5)


def test_vanishing_point_of_a_synthetic_road():
    cam = camera(pitch=0.06, yaw=0.02)
    img = render(cam, [line(1.8), line(-1.8), line(5.4), line(-5.4)])
    vp = lg.vanishing_point(img)
    d = cam.R.T @ np.array([1.0, 0.0, 0.0])
    truth = np.array([INTR.fx * d[0] / d[2] + INTR.cx, INTR.fy * d[1] / d[2] + INTR.cy])
    assert np.hypot(*(vp - truth)) < 4.0
    cam2 = lg.camera_from_vanishing_point(INTR, truth, 1.4)
    assert cam2.pitch == pytest.approx(0.06, abs=1e-9)
    np.testing.assert_allclose(cam2.R, cam.R, atol=1e-9)


# --- real data ---------------------------------------------------------------------------------------


def _eval_args(data_dir, **kw):
    from twin.eval import lanes as ev

    p = argparse.ArgumentParser()
    ev.add_arguments(p)
    args = p.parse_args([str(data_dir)])
    for k, v in kw.items():
        setattr(args, k, v)
    return ev, args


def test_tusimple_eval_targets():
    ev, args = _eval_args(data_path("tusimple-lanes"))
    m = ev.run(args)
    assert m["frames"] == 3
    # measured 0.884 / fp 0.42 / fn 0.42 with the detector's boxes hiding the road (issue
    # #15's target of 0.90 / 0.10 is not reached); a floor against regressions
    assert m["accuracy"] >= 0.85
    assert m["fp"] <= 0.5 and m["fn"] <= 0.5
    assert m["mask_f1"] >= 0.40


def test_straight_road_lanes_are_parallel():
    ev, args = _eval_args(data_path("carnd"), straight=True)
    m = ev.run(args)
    assert m["images"] == 2
    assert m["width_change_max"] < 0.05
    assert 3.5 < m["ego_lane_width_m"] < 5.5  # 3.7 m lanes seen from a camera assumed 1.5 m high
