"""Stereo stage: disparity and depth of a rectified pair, and a coloured point cloud.

OpenCV's semi-global matcher (StereoSGBM, 3-way mode) on the grey images, by default at
half resolution (``scale = 0.5``: a quarter of the pixels and half the disparity range
to search, which on KITTI costs no accuracy, see ``twin eval stereo``). Left-right
consistency is SGBM's own check (``disp12_max_diff``) plus its uniqueness test; speckles
are removed by SGBM's connected-component filter (``speckle_window``, ``speckle_range``).
Optionally (``wls = true``) a right-view matcher and the weighted-least-squares filter
of opencv-contrib's ``ximgproc`` fill holes guided by the image; that needs the
``opencv-contrib-python-headless`` wheel in place of ``opencv-python-headless``.

Depth is ``Z = f·B / (d + doffs)`` (:class:`twin.geometry.StereoRig`: ``doffs`` is 0
for KITTI-style rectification, the Middlebury principal-point offset otherwise), points
``X = x·Z/f``, ``Y = y·Z/f`` in the camera frame, then the ego frame.

Convention: disparities in pixels of the full-resolution left image, ``d = u_left -
u_right``, NaN where unknown; depth in metres, NaN where unknown. The point cloud (ego
frame) goes to the side file ``stereo/points`` (binary PLY) for the viewers. When lifting
ran, each object's range is fused with its robust box depth (the road-sign paper: random
pixels inside the box, sorted, the middle averaged) weighted by the expected errors, and
vehicles with enough stereo points get a yaw from a rectangle fit seen from above. The
frame's disparity is the product ``disparity`` (:class:`twin.products.StereoResult`), the
vehicles' shape yaw the product ``shape_yaw``. Debug
images: ``disparity`` (colour map), ``bev`` (bird's-eye cloud), ``box_depth`` (samples).
On a mono source the stage does nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from twin.calib import Calibration
from twin.errors import InputError
from twin.geometry import BevGrid
from twin.io import ply_bytes
from twin.lifting import height_sigmas, lift_ground, size_priors
from twin.objects import Objects, rows
from twin.products import StereoResult
from twin.stage import Context, Stage, StageConfig, option
from twin.vocab import VEHICLES

from .box_depth import draw_box_samples, fit_rectangle, gated_box_depths, near_face_depth, pixel_point, sample_box

MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "hh": cv2.STEREO_SGBM_MODE_HH,
         "sgbm3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY, "hh4": cv2.STEREO_SGBM_MODE_HH4}


@dataclass
class StereoConfig(StageConfig):
    scale: float = option(0.5, gt=0, hi=1)  # matching resolution relative to the image (1 = full)
    num_disparities: int = option(128, 16)  # search range in full-resolution px (rounded up to 16 when matching)
    block_size: int = option(5, 1, odd=True)  # matched block side, px at matching resolution (odd)
    p1: int = option(8, 1)  # SGBM smoothness penalties, multiplied by block_size²
    p2: int = option(32, 1)
    uniqueness: int = option(10, 0, 100)  # % margin of the best cost over the second best
    disp12_max_diff: int = option(1, -1)  # left-right consistency tolerance, matching px (-1: off)
    speckle_window: int = option(100, 0)  # largest speckle removed, px at matching resolution (0: off)
    speckle_range: int = option(2, 0)  # disparity step inside one component, matching px
    pre_filter_cap: int = option(63, 15, 127)  # SGBM raises lower values to 15; above 127 its 8-bit table overflows
    mode: str = option("sgbm3way", choices=tuple(MODES))  # sgbm, hh, sgbm3way, hh4
    pad_left: bool = True  # match the left band too (SGBM leaves num_disparities columns empty)
    wls: bool = False  # opencv-contrib WLS filter with a right-view matcher (fills holes)
    wls_lambda: float = option(8000.0, 0)
    wls_sigma: float = option(1.5, gt=0)
    max_depth: float = option(80.0, gt=0)  # m: points further away are left out of the cloud
    cloud_stride: int = option(4, 1)  # px between point-cloud samples
    cloud_max_points: int = option(20000, 0)  # (0: no limit)
    box_samples: int = option(256, 1)  # pixels sampled inside each object box for its robust depth
    box_keep: float = option(0.5, gt=0, hi=1)  # middle share of the sorted samples averaged
    disparity_sigma: float = option(0.5, gt=0)  # px at matching resolution, the noise behind the depth uncertainty
    min_yaw_points: int = option(40, 3)  # stereo points on an object needed to fit its yaw from shape
    depth_gate: float = option(3.0, 0)  # a box's stereo depth is taken within this many sigmas of its monocular range ...
    depth_gate_floor: float = option(0.25, 0)  # ... and at least this fraction of it


def has_ximgproc() -> bool:
    return hasattr(cv2, "ximgproc") and hasattr(cv2.ximgproc, "createDisparityWLSFilter")


def matching_size(width: int, height: int, scale: float) -> tuple[int, int]:
    if not 0 < scale <= 1:
        raise ValueError(f"stereo scale must be in (0, 1], got {scale}")
    return max(1, round(width * scale)), max(1, round(height * scale))


class Matcher:
    """SGBM (and WLS) objects for one configuration and matching size."""

    def __init__(self, cfg: StereoConfig, width: int) -> None:
        if cfg.mode not in MODES:
            raise InputError(f"stereo mode '{cfg.mode}' is not one of {', '.join(MODES)}")
        if not 0 < cfg.scale <= 1:
            raise InputError(f"stereo scale must be in (0, 1], got {cfg.scale}")
        if cfg.block_size < 1 or cfg.block_size % 2 == 0:
            raise InputError(f"stereo block_size must be odd and positive, got {cfg.block_size}")
        if cfg.wls and not has_ximgproc():
            raise InputError("stereo option wls=true needs OpenCV's ximgproc module: install "
                             "opencv-contrib-python-headless instead of opencv-python-headless")
        w, _ = matching_size(width, 1, cfg.scale)
        self.factor = width / w  # full-resolution px per matching px
        nd = max(16, int(math.ceil(cfg.num_disparities / self.factor / 16.0)) * 16)
        self.num_disparities = nd
        self.pad_left = cfg.pad_left
        b = cfg.block_size
        self.left = cv2.StereoSGBM_create(
            minDisparity=0, numDisparities=nd, blockSize=b, P1=cfg.p1 * b * b, P2=cfg.p2 * b * b,
            disp12MaxDiff=cfg.disp12_max_diff, preFilterCap=cfg.pre_filter_cap,
            uniquenessRatio=cfg.uniqueness, speckleWindowSize=cfg.speckle_window,
            speckleRange=cfg.speckle_range, mode=MODES[cfg.mode])
        self.right = self.wls = None
        if cfg.wls:
            self.right = cv2.ximgproc.createRightMatcher(self.left)
            self.wls = cv2.ximgproc.createDisparityWLSFilter(self.left)
            self.wls.setLambda(cfg.wls_lambda)
            self.wls.setSigmaColor(cfg.wls_sigma)

    def compute(self, left_bgr: np.ndarray, right_bgr: np.ndarray, scale: float) -> np.ndarray:
        """Full-resolution float32 disparity, NaN where unknown."""
        h, w = left_bgr.shape[:2]
        size = matching_size(w, h, scale)
        if right_bgr.shape[:2] != (h, w):
            raise InputError(f"stereo pair sizes differ: left {w}x{h}, right "
                             f"{right_bgr.shape[1]}x{right_bgr.shape[0]}")
        gl, gr = _grey(left_bgr), _grey(right_bgr)
        guide = left_bgr
        if size != (w, h):  # grey first: area resampling of colour at odd sizes is slow
            gl = cv2.resize(gl, size, interpolation=cv2.INTER_AREA)
            gr = cv2.resize(gr, size, interpolation=cv2.INTER_AREA)
            if self.wls is not None:
                guide = cv2.resize(left_bgr, size, interpolation=cv2.INTER_AREA)
        pad = self.num_disparities if self.pad_left else 0
        if pad:  # replicate the first column so the left band finds small disparities
            gl = cv2.copyMakeBorder(gl, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
            gr = cv2.copyMakeBorder(gr, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
            if self.wls is not None:
                guide = cv2.copyMakeBorder(guide, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
        raw = self.left.compute(gl, gr)
        if self.wls is not None:
            raw_r = self.right.compute(gr, gl)
            raw = self.wls.filter(raw, guide, disparity_map_right=raw_r)
        if pad:
            raw = raw[:, pad:]
        disp = raw.astype(np.float32) * np.float32(1.0 / 16.0)
        # unknown: SGBM marks (minDisparity - 1); WLS can saturate at int16 max where its
        # confidence vanishes, so anything beyond the search range is unknown too; and a
        # disparity larger than the column would match outside the right image
        cols = np.arange(disp.shape[1], dtype=np.float32)
        bad = (raw < 0) | (disp > self.num_disparities) | (disp > cols + 0.5)
        disp[bad] = np.nan
        if size != (w, h):
            disp = cv2.resize(disp, (w, h), interpolation=cv2.INTER_NEAREST_EXACT)
            disp *= np.float32(self.factor)
        return disp


def _grey(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img


def compute_disparity(left_bgr: np.ndarray, right_bgr: np.ndarray,
                      cfg: StereoConfig | None = None) -> np.ndarray:
    """Disparity ``(H, W)`` float32 of a rectified pair in full-resolution px, NaN unknown."""
    cfg = cfg or StereoConfig()
    return Matcher(cfg, left_bgr.shape[1]).compute(left_bgr, right_bgr, cfg.scale)


def depth_from_disparity(disparity: np.ndarray, focal: float, baseline: float,
                         doffs: float = 0.0) -> np.ndarray:
    """``Z = f·B / (d + doffs)`` as float32 (NaN where ``d + doffs <= 0`` or unknown);
    the same formula as :meth:`twin.geometry.StereoRig.depth`."""
    d = np.asarray(disparity, dtype=np.float32) + np.float32(doffs)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.float32(focal * baseline) / d
    z[~(d > 0)] = np.nan
    return z


def point_cloud(disparity: np.ndarray, image_bgr: np.ndarray, calib: Calibration,
                stride: int = 4, max_depth: float = 80.0,
                max_points: int = 20000) -> tuple[np.ndarray, np.ndarray]:
    """Subsampled coloured cloud: ego-frame points ``(N, 3)`` float32 and their RGB
    ``(N, 3)`` uint8, from every ``stride``-th pixel with a known disparity and a depth up
    to ``max_depth``; evenly thinned to ``max_points``."""
    rig = calib.stereo
    if rig is None:
        raise InputError("the calibration has no stereo baseline")
    s = max(1, int(stride))
    off = s // 2
    d = disparity[off::s, off::s]
    vv, uu = np.nonzero(np.isfinite(d))
    u, v = uu * s + off, vv * s + off
    p_cam = rig.triangulate(u, v, d[vv, uu])
    keep = np.isfinite(p_cam[:, 2]) & (p_cam[:, 2] > 0) & (p_cam[:, 2] <= max_depth)
    p_cam, u, v = p_cam[keep], u[keep], v[keep]
    if len(p_cam) > max_points > 0:
        idx = np.linspace(0, len(p_cam) - 1, max_points).round().astype(np.int64)
        p_cam, u, v = p_cam[idx], u[idx], v[idx]
    xyz = calib.camera.cam_to_ego(p_cam).astype(np.float32) if len(p_cam) else np.zeros((0, 3), np.float32)
    rgb = image_bgr[v, u][:, ::-1].astype(np.uint8) if image_bgr.ndim == 3 else \
        np.repeat(image_bgr[v, u][:, None], 3, axis=1).astype(np.uint8)
    return xyz, np.ascontiguousarray(rgb)


def disparity_colormap(disparity: np.ndarray, max_disparity: float | None = None) -> np.ndarray:
    """BGR colour map of a disparity (turbo: near is red, far is blue; unknown black)."""
    d = np.asarray(disparity, dtype=np.float32)
    valid = np.isfinite(d)
    top = float(max_disparity) if max_disparity else (float(np.nanmax(d)) if valid.any() else 1.0)
    scaled = cv2.convertScaleAbs(np.nan_to_num(d, nan=0.0), alpha=255.0 / max(top, 1e-6))
    out = cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO)
    return cv2.bitwise_and(out, out, mask=valid.view(np.uint8))


def render_bev(xyz: np.ndarray, rgb: np.ndarray, grid: BevGrid | None = None,
               rectangles: list[np.ndarray] | None = None, grid_step: float = 10.0) -> np.ndarray:
    """Bird's-eye image (BGR) of an ego-frame cloud: points in their colour on dark grey,
    range rings every ``grid_step`` m, and optional rectangles (``(4, 2)`` ego x/y corner
    arrays, drawn in yellow)."""
    grid = grid or BevGrid()
    h, w = grid.shape
    img = np.full((h, w, 3), 30, np.uint8)
    for x in np.arange(grid_step, grid.x_max + 1e-9, grid_step):  # distance lines
        r = int(round((grid.x_max - x) / grid.resolution))
        if 0 <= r < h:
            img[r, :] = (60, 60, 60)
    c0 = int(round(grid.y_max / grid.resolution))
    if 0 <= c0 < w:
        img[:, c0] = (60, 60, 60)
    if len(xyz):
        cr = np.floor(grid.to_bev(np.asarray(xyz, dtype=np.float64)[:, :2]) + 0.5).astype(np.int64)
        ok = (cr[:, 0] >= 0) & (cr[:, 0] < w) & (cr[:, 1] >= 0) & (cr[:, 1] < h)
        # far points first so that near (larger) ones are drawn on top
        order = np.argsort(-np.asarray(xyz)[ok, 0], kind="stable")
        cc, rr = cr[ok][order, 0], cr[ok][order, 1]
        img[rr, cc] = np.asarray(rgb)[ok][order][:, ::-1]
    for rect in rectangles or []:
        pts = np.floor(grid.to_bev(np.asarray(rect, dtype=np.float64)) + 0.5).astype(np.int32)
        cv2.polylines(img, [pts.reshape(-1, 1, 2)], True, (0, 230, 255), 1, cv2.LINE_AA)
    # ego marker at the bottom centre
    cv2.circle(img, (c0, h - 1), 4, (255, 255, 255), -1)
    return img


class Stereo(Stage):
    """Disparity, depth and a point cloud of a rectified pair; stereo ranges and yaw of lifted objects."""

    name = "stereo"
    Config = StereoConfig
    needs_right = True
    uses = ("objects.box", "objects.cls", "objects.truncated", "objects.size")
    refines = ("objects.center", "objects.size", "objects.confidence")
    provides = ("disparity", "shape_yaw")

    def __init__(self, config: StereoConfig | None = None) -> None:
        super().__init__(config)
        self._matcher: Matcher | None = None
        self._width: int | None = None

    def matcher(self, width: int) -> Matcher:
        if self._matcher is None or self._width != width:
            self._matcher, self._width = Matcher(self.config, width), width
        return self._matcher

    def compute(self, left: np.ndarray, right: np.ndarray, calib: Calibration) -> StereoResult:
        cfg = self.config
        rig = calib.stereo
        if rig is None:
            raise InputError("stage 'stereo' needs a calibration with a stereo baseline")
        if calib.camera.intrinsics.distorted:
            raise InputError("stage 'stereo' needs a rectified pair, but the calibration has distortion")
        disp = self.matcher(left.shape[1]).compute(left, right, cfg.scale)
        depth = depth_from_disparity(disp, calib.camera.intrinsics.fx, rig.baseline, rig.doffs)
        xyz, rgb = point_cloud(disp, left, calib, cfg.cloud_stride, cfg.max_depth, cfg.cloud_max_points)
        return StereoResult(disp, depth, xyz, rgb, cfg.scale, cfg.block_size, cfg.disparity_sigma, cfg.box_samples,
                            cfg.depth_gate, cfg.depth_gate_floor)

    def prefetch(self, frame) -> StereoResult | None:
        """The pair's disparity and points, which need the two images alone."""
        right = frame.right
        return None if right is None else self.compute(frame.image, right, frame.calib)

    def process(self, ctx: Context) -> dict:
        right = ctx.frame.right
        if right is None:  # a mono source: nothing to match (keeps default stage lists usable)
            return {}
        res = ctx.prefetched if ctx.prefetched is not None else self.compute(ctx.frame.image, right, ctx.calib)
        ctx.provide("disparity", res)
        ctx.save("points", ".ply", ply_bytes(res.xyz, res.rgb))
        # drawn only when the run has debug on
        ctx.debug("disparity", lambda: disparity_colormap(res.disparity, self.config.num_disparities))
        ctx.debug("bev", lambda: render_bev(res.xyz, res.rgb))
        objects = ctx.objects
        objects = objects[objects.has("box") & objects.has("size")]
        if not len(objects):
            return {}
        refined, shape_yaw = refine_objects(objects, res, ctx.calib, self.config)
        ctx.provide("shape_yaw", shape_yaw)
        ctx.debug("box_depth", lambda: draw_samples(ctx.frame.image, res.depth, objects.xyxy, self.config))
        return {"objects": refined}


def refine_objects(objects: Objects, res: StereoResult, calib: Calibration,
                   cfg: StereoConfig) -> tuple[list[dict], dict[int, float]]:
    """Rows (by key) of the objects with their range fused from stereo (robust box depth)
    and the ground-plane cues, and the yaw (by key) from the shape of their stereo points
    seen from above where enough points exist. Convention: ego frame, metres, radians."""
    cam = calib.camera
    depth = res.depth
    _, z, sigma = gated_box_depths(objects, depth, calib, res, near_face_depth)
    sigma = np.hypot(sigma, 0.03 * z)  # plus the object's own extent: which part is its near face
    fused = lift_ground(cam, objects.xyxy, size_priors(objects.cls), objects.flag("truncated"),
                        height_sigma=height_sigmas(objects.cls), extra_z=z, extra_sigma=sigma)
    shape_yaw: dict[int, float] = {}
    vehicles = objects.of_class(VEHICLES)
    for i, (b, zi, size) in enumerate(zip(objects.xyxy, z, fused["size"])):
        if np.isfinite(zi) and vehicles[i]:
            u, v, zz = sample_box(depth, b, cfg.box_samples * 2)
            near = np.abs(zz - zi) < 0.5 * size[0] + 1.0  # the object's own surface, not background
            if near.sum() >= cfg.min_yaw_points:
                fit = fit_rectangle(pixel_point(cam, u[near], v[near], zz[near])[:, :2],
                                    min_size=(float(size[0]), float(size[1])), viewpoint=tuple(cam.t[:2]))
                # the shape fixes the axis modulo pi only
                shape_yaw[int(objects.key[i])] = round(float(fit.yaw), 4)
    vec = lambda a: [[round(float(x), 4) for x in row] for row in a]  # noqa: E731
    refined = rows(objects.key, center=vec(fused["center"]), size=vec(fused["size"]),
                   confidence=[round(float(c), 3) for c in fused["confidence"]])
    return refined, shape_yaw


def draw_samples(image: np.ndarray, depth: np.ndarray, boxes: np.ndarray, cfg: StereoConfig) -> np.ndarray:
    out = image
    for b in boxes:
        u, v, z = sample_box(depth, b, cfg.box_samples)
        out = draw_box_samples(out, b, u, v, z, cfg.box_keep)
    return out
