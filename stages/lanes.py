"""Lane stage: lane-marking mask, ground-plane polynomial lanes with colour, style and
ego-lane sides, tracked across frames.

Backends of the mask (``backend``):

- ``classical`` (default): HLS colour (white lightness ridge, yellow hue/saturation)
  combined with a perspective-aware dark-light-dark ridge filter, inside the road region
  derived from the calibrated ground plane (see :mod:`twin.stages.lanes_geometry`).
- ``onnx``: a lane segmentation network run with onnxruntime (``onnx_model`` path).
  Conventions: one input, ``float32`` NCHW ``(1, 3, H, W)``, **RGB**, values
  ``(pixel / 255 - mean) / std`` with ``onnx_mean``/``onnx_std`` (default 0 and 1, i.e.
  plain 0..1); ``H x W`` is the model's static input size, else ``onnx_size`` ("WxH"),
  else the working-scale image size. The first output is either one lane map
  ``(1, 1, h, w)``, ``(1, h, w)`` or ``(h, w)`` holding probabilities (values in [0, 1]) or
  logits (anything else; a sigmoid is applied), or class scores ``(1, C, h, w)`` with
  ``C >= 2`` where class 0 is background and a pixel is lane when its arg-max is not 0.
  The map is resized to the working scale, thresholded at ``onnx_threshold`` and kept
  inside the ground road region; colour still comes from HLS over the lane's pixels.

In a run the mask leaves out the detected objects' boxes, the paint is placed on the
frame's measured road plane (the ego stage's ``ground``), the last ``memory`` frames' paint,
carried by the ego motion, joins the fit, and lanes are tracked
(:func:`twin.stages.lanes_geometry.track_lanes`).

Output: ``{"lanes": [...]}`` (:class:`twin.schema.Lane`): points on the ground (z = 0) in
the ego frame, metres, near to far; ``coeffs`` of ``y = c0 + c1·x + c2·x²``; colour, style
(solid/dashed/double), side (ego_left/ego_right/other) and a confidence. Debug images:
``mask`` (lane pixels, full resolution), ``bev`` (bird's-eye view with the points and
fitted curves) and ``overlay`` (curves and labels on the frame), drawn only when the run
saves debug images.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from twin.errors import InputError
from twin.geometry import BevGrid, Camera, box_mask
from twin.stage import Context, Stage, StageConfig, option
from twin.vocab import VEHICLES

from . import lanes_geometry as lg


@dataclass
class LaneConfig(StageConfig):
    backend: str = "classical"  # classical | onnx
    onnx_model: str = ""  # path of the ONNX segmentation model (backend onnx)
    onnx_size: str = ""  # WxH network input where the model's is dynamic
    onnx_mean: str = "0,0,0"  # RGB, after /255
    onnx_std: str = "1,1,1"
    onnx_threshold: float = option(0.5, 0, 1)
    work_width: int = option(640, 64)  # width of the mask's working image, px (never above the frame's)
    x_min: float = option(3.0, gt=0)  # nearest ground seen (raise it above a visible bonnet), m
    x_max: float = option(60.0, gt=0)  # farthest ground searched for paint, m
    y_half: float = option(10.0, gt=0)  # lateral half width of the road region, m
    paint_width: float = option(0.15, gt=0)  # lane paint width, m
    white_contrast: float = option(10.0, 0, 255)  # HLS lightness above both sides (0-255)
    white_ratio: float = option(0.10, 0, 1)  # ... and this share of the brighter side
    yellow_hue_min: float = option(15.0, 0, 180)  # OpenCV hue (0-180)
    yellow_hue_max: float = option(35.0, 0, 180)
    yellow_min_saturation: float = option(70.0, 0, 255)
    dot_contrast: float = option(10.0, 0, 255)  # raised pavement markers: lightness above the rows around (0 = off)
    min_support: float = option(0.12, 0, 1)  # share of the visible range with paint
    max_per_side: int = option(2, 0)  # lines reported each side of the ego (0 = all)
    style_x_max: float = option(30.0, gt=0)  # paint/gap pattern read up to this distance, m
    memory: int = option(2, 0)  # earlier frames whose paint, carried by the ego motion, joins the fit (0 = none)
    track: bool = True  # keep ids and smooth lanes across frames


@dataclass
class Detection:
    """What one frame gives before tracking."""

    mask: np.ndarray  # uint8 0/255 at working scale, full frame
    fits: list[lg.LaneFit]
    region: lg.RoadRegion
    points: tuple[np.ndarray, np.ndarray]  # ground x, y of each mask pixel
    pixels: tuple[np.ndarray, np.ndarray]  # working-scale (row, col) of those pixels
    row_len: np.ndarray  # ground length of each mask pixel's image row, m


def _floats(text: str, n: int, what: str) -> np.ndarray:
    try:
        v = np.array([float(t) for t in text.split(",")], np.float32)
    except ValueError:
        raise InputError(f"lanes: {what} takes {n} comma-separated numbers, got '{text}'") from None
    if len(v) != n:
        raise InputError(f"lanes: {what} takes {n} comma-separated numbers, got '{text}'")
    return v


class OnnxLaneModel:
    """A lane segmentation network (conventions in the module docstring)."""

    def __init__(self, path: str | Path, size: str = "", mean: str = "0,0,0", std: str = "1,1,1") -> None:
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise InputError(f"lanes: ONNX model not found: {path}")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # noqa: BLE001 - onnxruntime raises its own types
            raise InputError(f"lanes: cannot load ONNX model {path}: {e}") from None
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        shape = list(inp.shape)
        if len(shape) != 4 or shape[1] not in (3, "3"):
            if not (len(shape) == 4 and not isinstance(shape[1], int)):
                raise InputError(f"lanes: ONNX model input must be (1, 3, H, W), got {shape}")
        self.static = (shape[3], shape[2]) if isinstance(shape[2], int) and isinstance(shape[3], int) else None
        self.size = None
        if size:
            try:
                w, h = (int(t) for t in size.lower().split("x"))
            except ValueError:
                raise InputError(f"lanes: onnx_size takes WxH, got '{size}'") from None
            self.size = (w, h)
        self.mean = _floats(mean, 3, "onnx_mean")
        self.std = _floats(std, 3, "onnx_std")

    def __call__(self, image: np.ndarray, work_size: tuple[int, int]) -> np.ndarray:
        """Lane probability ``(H_s, W_s)`` float32 at the working size ``(W_s, H_s)``."""
        size = self.static or self.size or work_size
        x = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        x = cv2.cvtColor(x, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
        x = (x - self.mean) / self.std
        x = np.ascontiguousarray(x.transpose(2, 0, 1)[None])
        out = np.asarray(self.session.run(None, {self.input_name: x})[0], dtype=np.float32)
        if out.ndim == 4 and out.shape[1] >= 2:
            prob = (np.argmax(out[0], axis=0) != 0).astype(np.float32)
        else:
            prob = out.reshape(out.shape[-2:])
            if prob.min() < 0.0 or prob.max() > 1.0:
                prob = 1.0 / (1.0 + np.exp(-np.clip(prob, -50, 50)))
        return cv2.resize(prob, work_size, interpolation=cv2.INTER_LINEAR)


class Lanes(Stage):
    """Lane lines on the ground: HLS + ridge mask (or an ONNX model), bird's-eye polynomial fits, colour, style, ego sides."""

    name = "lanes"
    provides = ("lanes",)
    # the measured road plane; object boxes hide the road (no paint is read inside them) and
    # placed vehicles end the lanes that would run through them; the ego motion carries the
    # tracks from frame to frame
    uses = ("ground", "objects.box", "objects.center", "objects.size", "objects.yaw", "ego")
    Config = LaneConfig
    stateful = True

    def __init__(self, config: LaneConfig | None = None) -> None:
        super().__init__(config)
        c = self.config
        if c.backend not in ("classical", "onnx"):
            raise InputError(f"lanes: backend must be 'classical' or 'onnx', got '{c.backend}'")
        if c.x_max <= c.x_min or c.x_min <= 0:
            raise InputError(f"lanes: need 0 < x_min < x_max, got {c.x_min}, {c.x_max}")
        self.mask_params = lg.MaskParams(
            white_contrast=c.white_contrast, white_ratio=c.white_ratio,
            yellow_hue=(c.yellow_hue_min, c.yellow_hue_max), yellow_min_saturation=c.yellow_min_saturation,
            dot_contrast=c.dot_contrast)
        self.fit_params = lg.FitParams(x_min=c.x_min, x_max=c.x_max, y_half=c.y_half,
                                       min_support=c.min_support)
        self.track_params = lg.TrackParams()
        self._model: OnnxLaneModel | None = None
        self._region_key: Any = None
        self._region: lg.RoadRegion | None = None
        self._cache: dict = {}
        self._bev_maps: Any = None
        self.load_state(None)

    # -- state ----------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"tracks": self.tracks, "next_id": self.next_id, "frames": self.frames, "time": self.time,
                "paint": self.paint}

    def load_state(self, state: Any) -> None:
        state = state or {}
        self.tracks: list[dict] = [dict(t) for t in state.get("tracks", [])]
        self.next_id: int = int(state.get("next_id", 0))
        self.frames: int = int(state.get("frames", 0))  # frames of this sequence so far
        self.time: float | None = state.get("time")  # timestamp of the last frame
        # the paint of the last ``memory`` frames in the last frame's ego frame (lg.pack_paint cells), newest last
        self.paint: list[np.ndarray] = [np.asarray(a, np.int32).reshape(3, -1) for a in state.get("paint", [])]

    # -- detection (no memory) -------------------------------------------------------------
    def region(self, camera: Camera) -> lg.RoadRegion:
        c = self.config
        key = (camera.intrinsics, camera.T_ego_cam.tobytes(), c.work_width, c.x_min, c.x_max, c.y_half, c.paint_width)
        if key != self._region_key:
            # one working size for every input: paint is as many pixels wide at 512 px as at 1920
            scale = min(1.0, c.work_width / camera.intrinsics.width)
            self._region = lg.road_region(camera, scale, c.x_min, c.x_max, c.y_half, c.paint_width)
            self._region_key = key
            self._cache = {}
            self._bev_maps = None
        assert self._region is not None
        return self._region

    def lane_mask(self, image: np.ndarray, camera: Camera,
                  boxes: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, tuple]:
        """Working-scale lane mask (uint8 0/255), the HLS rows of the road region and the
        mask pixels ``(rows, cols)`` counted from the region's first row; no pixel lies
        inside ``boxes`` (``(N, 4)`` x1 y1 x2 y2, full-resolution pixels)."""
        region = self.region(camera)
        k = camera.intrinsics
        if image.shape[:2] != (k.height, k.width):
            raise InputError(f"lanes: image is {image.shape[1]}x{image.shape[0]} but the camera is {k.width}x{k.height}")
        outside = box_mask(region.shape, boxes, region.scale)
        hidden = None if outside is None else outside[region.v0:] == 0
        if self.config.backend == "classical":
            return lg.classical_mask(image, region, self.mask_params, self._cache, hidden)
        if self._model is None:
            if not self.config.onnx_model:
                raise InputError("lanes: backend 'onnx' needs onnx_model=PATH")
            self._model = OnnxLaneModel(self.config.onnx_model, self.config.onnx_size,
                                        self.config.onnx_mean, self.config.onnx_std)
        H, W = region.shape
        prob = self._model(image, (W, H))
        mask = np.zeros((H, W), np.uint8)
        v0 = region.v0
        m = (prob[v0:] >= self.config.onnx_threshold) & region.roi
        if hidden is not None:
            m &= ~hidden
        mask[v0:] = m.astype(np.uint8) * 255
        small = cv2.resize(image, (W, H), interpolation=cv2.INTER_AREA)[v0:]
        return mask, cv2.cvtColor(small, cv2.COLOR_BGR2HLS), lg.pixels_of(m)

    def detect(self, image: np.ndarray, camera: Camera, boxes: np.ndarray | None = None,
               ground: Camera | None = None, carried: np.ndarray | None = None) -> Detection:
        """Mask and fitted lanes of one frame, with colour, style, double lines and sides.
        ``camera`` is the calibrated one: the per-pixel tables are built once for it;
        ``ground``, the frame's camera on the measured road plane (default ``camera``),
        places the paint on the ground; ``boxes`` (object boxes, full-resolution pixels)
        hide the road; ``carried`` ``(3, N)`` (ground x, y, row length) is earlier frames'
        paint in this frame's ego frame: it joins the fit (a dash seen a frame ago fills
        this frame's gap), colour and style come from this frame's pixels only, and a lane
        without any of them is left to the tracks."""
        region = self.region(camera)
        mask, hls, (rr, cc) = self.lane_mask(image, camera, boxes)
        flat = rr * region.gx.shape[1] + cc
        if ground is None or (ground.intrinsics == camera.intrinsics
                              and np.array_equal(ground.T_ego_cam, camera.T_ego_cam)):
            ground = camera
            gx = region.gx.ravel()[flat].astype(np.float64)
            gy = region.gy.ravel()[flat].astype(np.float64)
        else:  # only the paint's pixels meet the measured plane: no tables rebuilt per frame
            s = region.scale
            uv = np.column_stack(((cc + 0.5) / s - 0.5, (rr + region.v0 + 0.5) / s - 0.5))
            pts, ok = ground.pixel_to_ground(uv)
            rr, cc, flat, pts = rr[ok], cc[ok], flat[ok], pts[ok]
            gx, gy = pts[:, 0], pts[:, 1]
        row_len = region.dx_row.ravel()[flat].astype(np.float64)
        n = len(gx)
        if carried is not None and carried.shape[1]:
            fits = lg.fit_lanes(np.concatenate((gx, carried[0])), np.concatenate((gy, carried[1])), self.fit_params,
                                region.footprint, np.concatenate((row_len, carried[2])))
            for f in fits:
                f.index = f.index[f.index < n]
            fits = [f for f in fits if len(f.index) >= 5]
        else:
            fits = lg.fit_lanes(gx, gy, self.fit_params, region.footprint, row_len)
        fits = self._describe(fits, rr, hls.reshape(-1, 3)[flat], ground)
        return Detection(mask=mask, fits=fits, region=region, points=(gx, gy), pixels=(rr + region.v0, cc),
                         row_len=row_len)

    def _describe(self, fits: list[lg.LaneFit], rows, hls_px, camera: Camera) -> list[lg.LaneFit]:
        """Colour, style, double lines, confidence; then the nearest lines per side and the
        ego sides. ``rows`` are the working-scale table rows of the mask pixels, ``camera``
        the one whose ground the fits lie on."""
        c = self.config
        region = self._region
        fits = lg.keep_nearest(fits, c.max_per_side)  # only those reported are described
        for f in fits:
            idx = f.index
            f.color = lg.lane_color(hls_px[idx], self.mask_params)
            x_vis = max(c.x_min, region.footprint.x_start(f.coeffs, c.x_min, c.x_max))
            f.style = "double" if f.double else self._style(f, x_vis, rows[idx], camera)
            fit_q = float(np.clip(1.0 - f.residual / 0.25, 0.2, 1.0))
            f.confidence = float(np.clip((0.25 + min(1.0, f.support / 0.5) * 0.75) * fit_q, 0.0, 1.0))
        lg.assign_sides(fits)
        return fits

    def _style(self, f: lg.LaneFit, x_vis: float, pixel_rows: np.ndarray, camera: Camera) -> str:
        """Solid/dashed from the image rows the lane crosses between where it enters the
        view and ``style_x_max``."""
        # up to the last paint seen: an occluded far part is not a gap
        x_to = min(self.config.style_x_max, self.config.x_max, max(f.x_end + 1.0, x_vis + 6.0))
        if x_to - x_vis < 6.0:
            return "unknown"
        s = self._region.scale
        uv, ok = lg.lane_image_points(f.coeffs, camera, x_vis, x_to, 80, geometric=False)
        if ok.sum() < 2:
            return "unknown"
        xs = np.linspace(x_vis, x_to, 80)[ok]
        v = (uv[ok, 1] + 0.5) * s - 0.5 - self._region.v0  # working-scale table rows, falling with x
        r_near, r_far = int(np.floor(v[0])), int(np.ceil(v[-1]))
        if r_near - r_far < 8:
            return "unknown"
        rows = np.arange(r_near, r_far - 1, -1)
        x_of_row = np.interp(rows, v[::-1], xs[::-1])
        painted = np.zeros(len(rows), bool)
        k = r_near - pixel_rows
        k = k[(k >= 0) & (k < len(rows))]
        painted[k] = True
        return lg.lane_style(painted, x_of_row)[0]

    # -- stage ------------------------------------------------------------------------------
    def process(self, ctx: Context) -> dict:
        ground = ctx.product("ground")  # the measured road plane, where the ego stage found one
        camera = ground.camera if ground is not None else ctx.calib.camera
        image = ctx.frame.image
        objects = ctx.objects
        boxes = objects.xyxy[objects.has("box")]
        track = self.config.track
        motion = self._motion(ctx) if track else None
        det = self.detect(image, ctx.calib.camera, boxes, camera, self._carry(motion) if track else None)
        if track:
            self.tracks, self.next_id, report = lg.track_lanes(self.tracks, det.fits, self.next_id, self.track_params,
                                                               motion, self.frames)
            if self.config.memory:
                self.paint = (self.paint + [lg.pack_paint(*det.points, det.row_len)])[-self.config.memory:]
            self.frames += 1
            self.time = ctx.frame.timestamp
        else:
            report = [lg.track_from(f, i, f.coeffs, 1, 0) for i, f in enumerate(det.fits)]
        report = lg.end_at_vehicles(report, vehicle_footprints(objects))
        lanes = [self.lane_doc(t) for t in report]
        k = camera.intrinsics
        # drawn only when the run saves debug images
        ctx.debug("mask", lambda: cv2.resize(det.mask, (k.width, k.height), interpolation=cv2.INTER_NEAREST))
        ctx.debug("bev", lambda: self.draw_bev(image, camera, det, lanes))
        ctx.debug("overlay", lambda: draw_overlay(image, camera, lanes))
        return {"lanes": lanes}

    def _motion(self, ctx: Context) -> tuple[float, float] | None:
        """How far the ego drove and turned since the last frame, from the scene's ego
        motion (None without one)."""
        ego = ctx.get("ego") or ctx.frame.ego or {}
        if self.time is None or ego.get("speed") is None:
            return None
        dt = ctx.frame.timestamp - self.time
        if not 0 < dt < 1.0:
            return None
        return float(ego["speed"]) * dt, float(ego.get("yaw_rate") or 0.0) * dt

    def _carry(self, motion: tuple[float, float] | None) -> np.ndarray | None:
        """The kept paint moved into this frame's ego frame (``(3, N)``), None without any
        or without the motion to carry it (then it is dropped)."""
        if motion is None or not self.paint:
            self.paint = []
            return None
        dx, dyaw = motion
        moved = []
        for cells in self.paint:
            x, y, rl = lg.unpack_paint(cells)
            x2, y2 = lg.move_points(x, y, dx, dyaw)
            keep = x2 >= self.config.x_min
            moved.append(lg.pack_paint(x2[keep], y2[keep], rl[keep]))
        self.paint = moved
        return np.hstack([lg.unpack_paint(c) for c in moved])

    def lane_doc(self, t: dict) -> dict:
        c = np.asarray(t["coeffs"], np.float64)
        x0 = max(self.config.x_min, float(t["x_start"]))
        x1 = max(x0 + 1.0, float(t["x_end"]))
        n = int(np.clip(np.ceil(x1 - x0) + 1, 2, 61))
        xs = np.linspace(x0, x1, n)
        ys = c[0] + c[1] * xs + c[2] * xs * xs
        pts = [[round(float(a), 3), round(float(b), 3), 0.0] for a, b in zip(xs, ys)]
        return {"id": int(t["id"]), "points": pts, "color": t["color"], "style": t["style"],
                "side": t["side"], "confidence": round(float(np.clip(t["confidence"], 0, 1)), 4),
                "coeffs": [round(float(v), 8) for v in c]}

    # -- drawing ------------------------------------------------------------------------------
    def bev_grid(self) -> BevGrid:
        c = self.config
        return BevGrid(x_min=0.0, x_max=c.x_max, y_min=-c.y_half, y_max=c.y_half, resolution=0.05)

    def draw_bev(self, image: np.ndarray, camera: Camera, det: Detection, lanes: list[dict]) -> np.ndarray:
        """Bird's-eye view of the frame (dimmed) with the mask points (magenta) and the
        fitted lanes: thick over their painted range, thin beyond; 10 m ticks on the left."""
        grid = self.bev_grid()
        if self._bev_maps is None:
            self._bev_maps = bev_maps(camera, grid)
        mx, my = self._bev_maps
        bev = (cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT) * 0.55).astype(np.uint8)
        h, w = grid.shape
        gx, gy = det.points
        if len(gx):
            cr = np.round(grid.to_bev(np.column_stack((gx, gy)))).astype(np.int64)
            for dc, dr in ((0, 0), (1, 0), (0, 1), (1, 1)):
                c, r = cr[:, 0] + dc, cr[:, 1] + dr
                ok = (c >= 0) & (c < w) & (r >= 0) & (r < h)
                bev[r[ok], c[ok]] = (255, 0, 255)
        for lane in lanes:
            c = np.asarray(lane["coeffs"])
            col = _lane_bgr(lane)
            x0, x1 = lane["points"][0][0], lane["points"][-1][0]
            for a, b, thick in ((grid.x_min, grid.x_max, 1), (x0, x1, 3)):
                xs = np.linspace(a, b, 100)
                ys = c[0] + c[1] * xs + c[2] * xs * xs
                pts = np.round(grid.to_bev(np.column_stack((xs, ys)))).astype(np.int32)
                cv2.polylines(bev, [pts.reshape(-1, 1, 2)], False, col, thick, cv2.LINE_AA)
            p0 = np.round(grid.to_bev(np.array([[x0, c[0] + c[1] * x0 + c[2] * x0 * x0]]))[0]).astype(int)
            _label(bev, _lane_text(lane), (int(np.clip(p0[0] - 40, 2, w - 150)), int(np.clip(p0[1] + 14, 12, h - 4))), col, 0.4)
        for xm in range(10, int(grid.x_max), 10):
            r = int(round((grid.x_max - xm) / grid.resolution))
            cv2.line(bev, (0, r), (8, r), (200, 200, 200), 1)
            cv2.putText(bev, f"{xm} m", (10, r + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (200, 200, 200), 1, cv2.LINE_AA)
        return bev


def vehicle_footprints(objects) -> np.ndarray:
    """``(N, 5)`` centre x, y, length, width, yaw of the placed vehicles (ego frame)."""
    c, sz, yaw = objects.array("center", 3), objects.array("size", 3), objects.array("yaw")
    ok = objects.of_class(VEHICLES) & np.isfinite(c[:, :2]).all(axis=1) & np.isfinite(sz[:, :2]).all(axis=1)
    return np.column_stack((c[ok, :2], sz[ok, :2], np.nan_to_num(yaw[ok])))


def bev_maps(camera: Camera, grid: BevGrid) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap tables from a BEV grid to the camera's (distorted) image pixels."""
    h, w = grid.shape
    cols, rows = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    xy = grid.to_ground(np.column_stack((cols.ravel(), rows.ravel())))
    uv, ok = camera.project_ego(np.column_stack((xy, np.zeros(len(xy)))))
    uv = np.clip(np.where(ok[:, None], uv, -1e4), -1e4, 1e5)
    return uv[:, 0].reshape(h, w).astype(np.float32), uv[:, 1].reshape(h, w).astype(np.float32)


def _lane_bgr(lane: dict) -> tuple[int, int, int]:
    return (0, 215, 255) if lane["color"] == "yellow" else (255, 255, 255) if lane["color"] == "white" else (160, 160, 160)


def _lane_text(lane: dict) -> str:
    side = {"ego_left": "L", "ego_right": "R"}.get(lane["side"], "")
    return f"{lane['id']}{side} {lane['color']} {lane['style']} {lane['confidence']:.2f}"


def _label(img: np.ndarray, text: str, org: tuple[int, int], col, scale: float = 0.5) -> None:
    """Text on a dark box (readable on any background)."""
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x, y = org
    x0, y0, x1, y1 = max(0, x - 2), max(0, y - th - 3), min(img.shape[1], x + tw + 2), min(img.shape[0], y + base + 1)
    if x1 > x0 and y1 > y0:
        img[y0:y1, x0:x1] = (img[y0:y1, x0:x1] * 0.35).astype(np.uint8)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, col, 1, cv2.LINE_AA)


def draw_overlay(image: np.ndarray, camera: Camera, lanes: list[dict]) -> np.ndarray:
    """The frame with each lane's curve (solid or dashed as classified) and its label."""
    out = image.copy()
    k = camera.intrinsics
    for lane in lanes:
        c = np.asarray(lane["coeffs"])
        x0, x1 = lane["points"][0][0], lane["points"][-1][0]
        uv, ok = lg.lane_image_points(c, camera, max(x0, 0.5), max(x1, x0 + 1.0), 120)
        uv = uv[ok]
        inside = (uv[:, 0] > -k.width) & (uv[:, 0] < 2 * k.width) & (uv[:, 1] > -k.height) & (uv[:, 1] < 2 * k.height)
        uv = uv[inside]
        if len(uv) < 2:
            continue
        col = _lane_bgr(lane)
        pts = np.round(uv).astype(np.int32)
        if lane["style"] == "dashed":
            for i in range(0, len(pts) - 1, 2):
                cv2.line(out, tuple(pts[i]), tuple(pts[i + 1]), col, 3, cv2.LINE_AA)
        else:
            cv2.polylines(out, [pts.reshape(-1, 1, 2)], False, col, 3, cv2.LINE_AA)
            if lane["style"] == "double":
                cv2.polylines(out, [(pts + [6, 0]).reshape(-1, 1, 2)], False, col, 2, cv2.LINE_AA)
        j = int(np.argmax(pts[:, 1]))
        org = (int(np.clip(pts[j, 0], 5, k.width - 200)), int(np.clip(pts[j, 1] - 10, 15, k.height - 5)))
        _label(out, _lane_text(lane), org, col, 0.6)
    return out
