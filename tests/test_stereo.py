"""Stereo stage, disparity evaluation and their protocol details.

Synthetic pairs are ray-cast here (textured ground, a far wall and a box-shaped car), so
the true disparity of every pixel is known; real-data tests use ../shared/data and skip
without it. Golden images come from the synthetic scene only (no third-party data in the
repository).
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass

import cv2
import numpy as np
import pytest

from twin.calib import Calibration
from twin.errors import InputError
from twin.geometry import Camera, Intrinsics, StereoRig
from twin.products import StereoResult
from twin.stages.stereo import (Matcher, Stereo, StereoConfig, compute_disparity, depth_from_disparity,
                                disparity_colormap, point_cloud, render_bev)

from .conftest import data_path
from .golden import assert_golden

# -- a tiny ray-caster -------------------------------------------------------------------

_TEX = None


def texture() -> np.ndarray:
    global _TEX
    if _TEX is None:
        rng = np.random.default_rng(7)
        t = rng.uniform(0, 255, (512, 512)).astype(np.float32)
        t = cv2.GaussianBlur(t, (0, 0), 1.2)
        _TEX = cv2.normalize(t, None, 0, 255, cv2.NORM_MINMAX)
    return _TEX


@dataclass(frozen=True)
class Car:
    x: float = 14.0
    y: float = 1.0
    yaw: float = 0.5
    length: float = 4.4
    width: float = 1.8
    height: float = 1.5


def _sample(a: np.ndarray, b: np.ndarray, texel: float, offset: float) -> np.ndarray:
    tex = texture()
    mx = (a / texel + offset).astype(np.float32)
    my = (b / texel + 2 * offset).astype(np.float32)
    return cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)


def cast(intr: Intrinsics, origin_ego: np.ndarray, height: float, car: Car | None,
         wall_x: float = 60.0, ss: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Grey image and camera depth Z from a level camera at ``origin_ego`` (ego frame),
    ``ss`` x ``ss`` supersampled."""
    w, h = intr.width, intr.height
    uu, vv = np.meshgrid((np.arange(w * ss) + 0.5) / ss - 0.5, (np.arange(h * ss) + 0.5) / ss - 0.5)
    # camera-frame rays with z = 1, so the ray parameter is the depth Z
    xc, yc = (uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy
    d = np.stack((np.ones_like(xc), -xc, -yc), axis=-1)  # ego directions (level camera)
    o = np.asarray(origin_ego, dtype=np.float64)
    inf = np.full(xc.shape, np.inf)
    t_ground = np.where(d[..., 2] < -1e-9, (0.0 - o[2]) / np.where(d[..., 2] < -1e-9, d[..., 2], -1), np.inf)
    t_wall = (wall_x - o[0]) / d[..., 0]
    t_car, face = inf.copy(), np.zeros(xc.shape, np.int8)
    if car is not None:
        c, s = math.cos(car.yaw), math.sin(car.yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # box -> ego
        ob = R.T @ (o - np.array([car.x, car.y, car.height / 2]))
        db = d @ R  # directions in the box frame
        half = np.array([car.length / 2, car.width / 2, car.height / 2])
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-half - ob) / db
            t2 = (half - ob) / db
        tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
        enter = tmin.max(axis=-1)
        leave = tmax.min(axis=-1)
        hit = (enter <= leave) & (enter > 0)
        t_car = np.where(hit, enter, np.inf)
        face = np.argmax(tmin, axis=-1).astype(np.int8)  # 0: +-x face, 1: +-y face, 2: top
    t = np.minimum(np.minimum(t_ground, t_wall), t_car)
    p = o + d * t[..., None]
    img = np.zeros(xc.shape, np.float32)
    g = t == t_ground
    img[g] = _sample(p[..., 0], p[..., 1], 0.04, 0.0)[g]
    wl = (t == t_wall) & ~g
    img[wl] = _sample(p[..., 1], p[..., 2], 0.08, 101.0)[wl]
    if car is not None:
        cm = (t == t_car) & np.isfinite(t_car)
        pb = (p - np.array([car.x, car.y, car.height / 2])) @ R
        a = np.where(face == 0, pb[..., 1], pb[..., 0])
        b = np.where(face == 2, pb[..., 1], pb[..., 2])
        tex = 0.6 * _sample(a, b, 0.02, 57.0 + 13.0 * face) + 60.0
        img[cm] = tex[cm]
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    z = t[ss // 2::ss, ss // 2::ss]
    on_car = np.isfinite(t_car) & (t == t_car)
    return img, z, on_car[ss // 2::ss, ss // 2::ss]


def render_pair(intr: Intrinsics, baseline: float = 0.5, height: float = 1.5, car: Car | None = Car()):
    """``(left BGR, right BGR, true left disparity, true left depth, calibration)``."""
    left, z, car_l = cast(intr, np.array([0.0, 0.0, height]), height, car)
    right, _, car_r = cast(intr, np.array([0.0, -baseline, height]), height, car)

    def to_bgr(g: np.ndarray, on_car: np.ndarray) -> np.ndarray:  # the car red, the rest grey-blue
        tint = np.where(on_car[..., None], [0.45, 0.45, 1.0], [1.0, 0.9, 0.8])
        return np.clip(g[..., None] * tint, 0, 255).astype(np.uint8)

    cal = Calibration(Camera.mounted(intr, height), baseline)
    disp = (intr.fx * baseline / z).astype(np.float32)
    return to_bgr(left, car_l), to_bgr(right, car_r), disp, z.astype(np.float32), cal


@pytest.fixture(scope="module")
def scene():
    intr = Intrinsics(fx=520.0, fy=480.0, cx=330.5, cy=170.25, width=640, height=360)
    return render_pair(intr)


def shifted_pair(d: int, shape=(120, 320), seed=0):
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.uniform(0, 255, (shape[0], shape[1] + d)).astype(np.float32), (0, 0), 0.8)
    base = np.clip(base, 0, 255).astype(np.uint8)
    left = base[:, :shape[1]]  # right(u) = base(u + d) = left(u + d): u_left - u_right = d
    right = base[:, d:]
    return cv2.cvtColor(left, cv2.COLOR_GRAY2BGR), cv2.cvtColor(right, cv2.COLOR_GRAY2BGR)


# -- disparity ---------------------------------------------------------------------------

@pytest.mark.parametrize("scale", [1.0, 0.5])
@pytest.mark.parametrize("d", [6, 24])
def test_constant_shift_gives_its_disparity(d, scale):
    left, right = shifted_pair(d)
    disp = compute_disparity(left, right, StereoConfig(scale=scale, num_disparities=64))
    assert disp.shape == left.shape[:2] and disp.dtype == np.float32
    core = disp[10:-10, 80:-10]
    assert np.isfinite(core).mean() > 0.95
    assert np.nanmedian(core) == pytest.approx(d, abs=0.3 if scale == 1 else 0.6)


def test_left_band_is_matched_and_impossible_disparities_dropped():
    left, right = shifted_pair(8)
    cfg = StereoConfig(scale=1.0, num_disparities=64)
    padded = compute_disparity(left, right, cfg)
    plain = compute_disparity(left, right, StereoConfig(scale=1.0, num_disparities=64, pad_left=False))
    assert np.isfinite(plain[:, :64]).mean() == 0  # SGBM leaves num_disparities columns empty
    band = padded[10:-10, 12:64]
    assert np.isfinite(band).mean() > 0.9 and np.nanmedian(band) == pytest.approx(8, abs=0.3)
    cols = np.arange(padded.shape[1])[None].repeat(padded.shape[0], 0)
    assert not np.any(padded[np.isfinite(padded)] > cols[np.isfinite(padded)] + 0.5)


def test_synthetic_scene_disparity_accuracy(scene):
    left, right, true_d, _, _ = scene
    for scale in (1.0, 0.5):
        est = compute_disparity(left, right, StereoConfig(scale=scale))
        ok = np.isfinite(est) & (true_d > 2)
        err = np.abs(est[ok] - true_d[ok])
        assert ok.mean() > 0.8, scale
        assert (err > 3).mean() < 0.04, scale
        assert np.median(err) < 0.5, scale


def test_depth_matches_the_rig_formula_with_doffs():
    intr = Intrinsics(999.4, 999.4, 294.2, 252.9, 741, 497)
    rig = StereoRig(Camera.mounted(intr, 1.0), 0.193, doffs=32.778)
    d = np.array([[10.0, 0.0, -40.0, np.nan]], np.float32)
    z = depth_from_disparity(d, intr.fx, 0.193, 32.778)
    np.testing.assert_allclose(z[0, :3], rig.depth(d)[0, :3], rtol=1e-6)
    assert np.isnan(z[0, 2]) and np.isnan(z[0, 3])  # d + doffs <= 0, unknown


def test_point_cloud_asymmetric_intrinsics(asym_intrinsics):
    k = asym_intrinsics
    cal = Calibration(Camera.mounted(k, 1.5), 0.5)
    d = np.full((k.height, k.width), 13.0, np.float32)
    d[:, :100] = np.nan
    img = np.zeros((k.height, k.width, 3), np.uint8)
    img[..., 2] = 200  # red in BGR
    xyz, rgb = point_cloud(d, img, cal, stride=8, max_depth=80, max_points=0)
    z = k.fx * 0.5 / 13.0
    assert len(xyz) == len(rgb) > 0 and xyz.dtype == np.float32
    np.testing.assert_allclose(xyz[:, 0], z, rtol=1e-5)  # ego x = camera Z
    # ego y = -X = -(u - cx) Z / fx, ego z = h - Y = h - (v - cy) Z / fy; first sample (u, v) = (4 + 8i, 4)
    u = -xyz[:, 1] * k.fx / z + k.cx
    v = (1.5 - xyz[:, 2]) * k.fy / z + k.cy
    np.testing.assert_allclose((u - 4 + 4) % 8 - 4, 0, atol=1e-3)  # on the stride grid
    np.testing.assert_allclose((v - 4 + 4) % 8 - 4, 0, atol=1e-3)
    assert u.min() >= 100 and (rgb == [200, 0, 0]).all()
    xyz2, _ = point_cloud(d, img, cal, stride=8, max_points=50)
    assert len(xyz2) == 50
    assert len(point_cloud(d, img, cal, stride=8, max_depth=z - 1)[0]) == 0


def test_synthetic_cloud_lies_on_the_scene(scene):
    left, right, true_d, _, cal = scene
    est = compute_disparity(left, right)
    xyz, _ = point_cloud(est, left, cal, stride=2, max_depth=40, max_points=0)
    car = Car()
    c, s = math.cos(car.yaw), math.sin(car.yaw)
    local = (xyz[:, :2] - [car.x, car.y]) @ np.array([[c, -s], [s, c]])
    on_car = (np.abs(local[:, 0]) < car.length / 2 + 0.3) & (np.abs(local[:, 1]) < car.width / 2 + 0.3) & \
        (xyz[:, 2] > 0.2)
    ground = ~on_car & (xyz[:, 0] < 30)
    assert np.median(np.abs(xyz[ground, 2])) < 0.05  # flat road at z = 0 (fy != fx exercised)
    assert on_car.sum() > 200


# -- the stage in a run -------------------------------------------------------------------

def _stereo_folder(tmp_path, scene, frames=2):
    left, right, _, _, cal = scene
    for sub in ("left", "right"):
        (tmp_path / "src" / sub).mkdir(parents=True)
    for i in range(frames):
        cv2.imwrite(str(tmp_path / "src" / "left" / f"{i:06d}.png"), left)
        cv2.imwrite(str(tmp_path / "src" / "right" / f"{i:06d}.png"), right)
    k = cal.camera.intrinsics
    calib = tmp_path / "calib.yaml"
    calib.write_text(f"camera: {{fx: {k.fx}, fy: {k.fy}, cx: {k.cx}, cy: {k.cy}, width: {k.width}, "
                     f"height: {k.height}}}\nmounting: {{height: 1.5}}\nstereo: {{baseline: {cal.baseline}}}\n")
    return tmp_path / "src", calib


def test_stage_runs_on_a_stereo_source(tmp_path, scene):
    from twin.runner import Runner
    from twin.sources import open_source

    src, calib = _stereo_folder(tmp_path, scene)
    out = tmp_path / "run"
    Runner(open_source(src, calib), out, [Stereo()], debug=True).run(progress=False)
    frame = json.loads((out / "frames" / "000001.json").read_text())
    assert frame["stages"] == ["stereo"]
    assert set(frame["debug"]) == {"stereo/disparity", "stereo/bev"}
    bev = cv2.imread(str(out / frame["debug"]["stereo/bev"]))
    assert bev.shape == (600, 300, 3)


def test_stage_keeps_its_result_for_later_stages(scene):
    from twin.stage import Context, FrameInput

    left, right, true_d, _, cal = scene
    f = FrameInput(0, 0.0, cal, load_image=lambda: left, load_right=lambda: right)
    images = {}
    ctx = Context(f, None, {}, debug=lambda n, im: images.__setitem__(n, im()), stage="stereo")
    frag = Stereo().process(ctx)
    assert frag == {}
    assert set(ctx.provided) == {"disparity"}  # no objects: no shape yaw
    res = ctx.provided["disparity"]
    assert isinstance(res, StereoResult)
    assert res.disparity.shape == left.shape[:2] and res.depth.dtype == np.float32
    ok = np.isfinite(res.depth)
    np.testing.assert_allclose(res.depth[ok], cal.camera.intrinsics.fx * cal.baseline / res.disparity[ok], rtol=1e-5)
    assert set(images) == {"disparity", "bev"} and len(res.xyz) == len(res.rgb)
    assert images["disparity"].shape == left.shape and images["bev"].dtype == np.uint8


def test_stage_on_mono_source_does_nothing(scene):
    from twin.stage import Context, FrameInput

    left, _, _, _, cal = scene
    f = FrameInput(0, 0.0, cal, load_image=lambda: left)
    ctx = Context(f, None, {}, debug=lambda *a: None)
    assert Stereo().process(ctx) == {}
    assert ctx.provided == {}  # no disparity product either


def test_stage_needs_a_baseline(scene):
    from twin.stage import Context, FrameInput

    left, right, _, _, cal = scene
    mono_cal = Calibration(cal.camera, None)
    f = FrameInput(0, 0.0, mono_cal, load_image=lambda: left, load_right=lambda: right)
    with pytest.raises(InputError, match="baseline"):
        Stereo().process(Context(f, None, {}, debug=lambda *a: None))


def test_bad_options_are_input_errors():
    with pytest.raises(InputError, match="mode"):
        Matcher(StereoConfig(mode="fast"), 640)
    with pytest.raises(InputError, match="odd"):
        Matcher(StereoConfig(block_size=4), 640)
    with pytest.raises(InputError, match="scale"):
        compute_disparity(*shifted_pair(4), StereoConfig(scale=0))


def test_wls_without_contrib_says_what_to_install(monkeypatch):
    import twin.stages.stereo as st

    monkeypatch.setattr(st, "has_ximgproc", lambda: False)
    with pytest.raises(InputError, match="opencv-contrib-python-headless"):
        Matcher(StereoConfig(wls=True), 640)


@pytest.mark.skipif(not hasattr(cv2, "ximgproc"), reason="opencv-contrib (ximgproc) not installed")
def test_wls_fills_holes(scene):
    left, right, true_d, _, _ = scene
    plain = compute_disparity(left, right)
    wls = compute_disparity(left, right, StereoConfig(wls=True))
    assert np.isfinite(wls).mean() >= np.isfinite(plain).mean()
    ok = np.isfinite(wls) & (true_d > 2)
    assert (np.abs(wls[ok] - true_d[ok]) > 3).mean() < 0.06


# -- evaluation protocol -----------------------------------------------------------------

def test_fill_background_follows_the_devkit():
    from twin.eval.stereo import fill_background

    d = np.array([[np.nan, 5, np.nan, np.nan, 9, np.nan],
                  [np.nan] * 6,
                  [1, 0, 7, 0, 0, 2]], np.float32)
    f = fill_background(d)
    np.testing.assert_array_equal(f[0], [5, 5, 5, 5, 9, 9])  # gaps take the smaller neighbour
    np.testing.assert_array_equal(f[2], [1, 1, 7, 2, 2, 2])
    assert np.isfinite(f[1]).all()  # an empty row borrows a neighbouring row
    assert (fill_background(np.full((2, 3), np.nan)) == 0).all()


def test_kitti_and_middlebury_metrics():
    from twin.eval.stereo import kitti_metrics, middlebury_metrics

    gt = np.full((2, 4), np.nan, np.float32)
    gt[0] = [10, 10, 100, 100]
    est = np.array([[10, 14, 104, np.nan], [1, 1, 1, 1]], np.float32)
    m = kitti_metrics(est, gt)
    # errors 0, 4 (> 3 px and > 5 %), 4 (> 3 px but 4 % of 100: fine), hole filled with 104 -> 4
    assert m["d1_all"] == pytest.approx(0.25)
    assert m["epe"] == pytest.approx(3.0)
    assert m["density"] == pytest.approx(0.75)
    mb = middlebury_metrics(est, gt, np.array([[1, 1, 1, 0], [1, 1, 1, 1]], bool))
    assert mb["bad2"] == pytest.approx(2 / 3) and mb["density"] == 1.0


def test_read_pfm_roundtrip(tmp_path):
    from twin.eval.stereo import read_pfm

    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    a[1, 2] = np.inf
    p = tmp_path / "d.pfm"
    with open(p, "wb") as f:
        f.write(b"Pf\n4 3\n-1.0\n")
        f.write(a[::-1].astype("<f4").tobytes())
    np.testing.assert_array_equal(read_pfm(p), a)
    (tmp_path / "bad.pfm").write_bytes(b"P6\n")
    with pytest.raises(InputError):
        read_pfm(tmp_path / "bad.pfm")


def _eval(path, *sets):
    from twin.eval import stereo as ev

    return ev.run(argparse.Namespace(data_dir=str(path), set=list(sets), limit=None))


def test_eval_on_a_synthetic_kitti_layout(tmp_path, scene):
    left, right, true_d, _, _ = scene
    root = tmp_path / "kitti"
    for sub in ("image_2", "image_3", "disp_occ_0"):
        (root / "training" / sub).mkdir(parents=True)
    cv2.imwrite(str(root / "training/image_2/000000_10.png"), left)
    cv2.imwrite(str(root / "training/image_3/000000_10.png"), right)
    gt = np.where(true_d > 1, np.round(true_d * 256), 0).astype(np.uint16)
    gt[::2] = 0  # sparse, like LiDAR
    cv2.imwrite(str(root / "training/disp_occ_0/000000_10.png"), gt)
    m = _eval(root)
    assert m["layout"] == "kitti2015" and m["pairs"] == 1
    assert m["d1_all"] < 0.04 and m["epe"] < 1.0 and m["density"] > 0.9


def test_eval_on_a_synthetic_middlebury_layout(tmp_path, scene):
    left, right, true_d, _, _ = scene
    sc = tmp_path / "mb" / "Synth"
    sc.mkdir(parents=True)
    cv2.imwrite(str(sc / "im0.png"), left)
    cv2.imwrite(str(sc / "im1.png"), right)
    gt = np.where(true_d > 1, true_d, np.inf).astype(np.float32)
    with open(sc / "disp0GT.pfm", "wb") as f:
        f.write(f"Pf\n{gt.shape[1]} {gt.shape[0]}\n-1.0\n".encode())
        f.write(gt[::-1].astype("<f4").tobytes())
    cv2.imwrite(str(sc / "mask0nocc.png"), np.full(gt.shape, 255, np.uint8))
    (sc / "calib.txt").write_text("cam0=[520 0 330.5; 0 480 170.25; 0 0 1]\ncam1=[520 0 330.5; 0 480 170.25; 0 0 1]\n"
                                  "doffs=0\nbaseline=500\nwidth=640\nheight=360\nndisp=80\n")
    for path in (sc, sc.parent):  # one scene or a folder of scenes
        m = _eval(path)
        assert m["layout"] == "middlebury" and m["scale"] == 1.0
        assert m["bad2"] < 0.05 and m["epe"] < 1.0


def test_eval_rejects_other_folders(tmp_path):
    from twin.eval.stereo import stereo_config

    with pytest.raises(InputError, match="neither"):
        _eval(tmp_path)
    with pytest.raises(InputError, match="unknown option"):
        stereo_config(["nonsense=1"])


# -- golden images -----------------------------------------------------------------------

def test_golden_disparity_and_bev(scene):
    from twin.stages.box_depth import fit_rectangle

    left, right, _, _, cal = scene
    est = compute_disparity(left, right)
    assert_golden("stereo/disparity", disparity_colormap(est, 64), tol=3.0)
    xyz, rgb = point_cloud(est, left, cal, stride=2, max_depth=40, max_points=0)
    car = Car()
    near = (np.hypot(xyz[:, 0] - car.x, xyz[:, 1] - car.y) < 3.5) & (xyz[:, 2] > 0.3)
    fit = fit_rectangle(xyz[near, :2], min_size=(car.length, car.width))
    # the slanted side face comes out biased at half resolution: a few degrees off
    assert abs(math.remainder(fit.yaw - car.yaw, math.pi)) < math.radians(6)
    assert np.hypot(fit.centre[0] - car.x, fit.centre[1] - car.y) < 0.5
    from twin.geometry import BevGrid

    bev = render_bev(xyz, rgb, BevGrid(0, 30, -10, 10, 0.05), [fit.corners()])
    assert_golden("stereo/bev", bev, tol=3.0)


# -- real data ------------------------------------------------------------------------------

def test_kitti2015_reaches_the_target():
    root = data_path("kitti2015-stereo")
    m = _eval(root)
    assert m["d1_all"] <= 0.07  # target; measured 0.030 at half resolution
    assert m["d1_all"] <= 0.04 and m["epe"] <= 1.1 and m["density"] >= 0.9


def test_middlebury_motorcycle_reaches_the_target():
    root = data_path("middlebury2014", "trainingQ", "Motorcycle")
    m = _eval(root)
    assert m["bad2"] <= 0.10  # target; measured 0.049
    assert m["bad2"] <= 0.07 and m["epe"] <= 1.2
