"""``twin render``: a run folder as an annotated MP4, the camera beside a bird's-eye view.

The camera panel is the frame's image with the scene drawn over it: boxes in their class
colour labelled with track id, speed and motion state, lane lines and the outlines of
road markings projected into the image, traffic lights and signs, and the frame's events
as banners (warnings in red). The bird's-eye view beside it shows the objects, lanes,
road markings, road, lights and signs around the ego. Like the other viewers it reads the
scene JSON alone, through :class:`~.run_folder.RunFolder` (which also decides which image
files may be read), and no stage code. Frames go through OpenCV's ``mp4v`` encoder into a
temporary file beside the output, renamed into place when the last frame is written.

Convention: images BGR uint8, sizes even (the encoder's chroma is subsampled 2x2). The
camera panel is the frame's image scaled to the panel: a scene pixel ``(u, v)`` lands at
``(u * cam_w / width, v * h / height)`` of the frame's intrinsics. Lanes lie on z = 0 of
the frame's ego frame, the measured road plane (``Frame.ground``) where there is one, so
they are projected with the camera mounted on that plane. The bird's-eye view is the ego
frame from above (:class:`twin.geometry.BevGrid`): x forward up the panel, y left to the
left, the ego at the bottom centre, grid lines every 10 m along and 5 m across. Speeds
are shown in ``units`` (:mod:`twin.units`); the scene keeps m/s.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from twin import palette
from twin.errors import InputError
from twin.geometry import R_EGO_CAM_LEVEL, BevGrid, Camera, Intrinsics, mounting_rotation, transform
from twin.io import temp_beside
from twin.schema import Frame, Object
from twin.units import DEFAULT_UNITS, check_units, speed_text
from twin.vocab import WARNING_EVENTS, size_prior

from .run_folder import (RunFolder, Odometry, box_corners, ego_lane_surface, lane_strips, lead_label, light_label,
                         marking_polygons, object_label, object_size, read_image, resample_polyline, road_surface,
                         sign_label, skeleton_segments, velocity_arrow)

BEV_BACK, BEV_FAR = 6.0, 60.0  # m of road shown behind and ahead of the ego
BEV_SPAN = 30.0  # m across at the camera panel's own size
EGO_CENTER_X, EGO_HALF = -0.9, (2.25, 0.9)  # the ego car's box, as the 3D viewers draw it (m)
MIN_WIDTH, MAX_WIDTH = 160, 8192  # px of the whole video frame
DEFAULT_FPS = 10.0  # for a run with neither a recorded rate nor advancing frame times
FOURCC = "mp4v"  # MPEG-4 part 2: in every OpenCV wheel's bundled ffmpeg, no extra codec library
BACKGROUND, GRID, GRID_TEXT = (34, 36, 40), (70, 73, 80), (150, 152, 158)  # BGR, the bird's-eye view's own
MISSING = (96, 96, 96)  # the canvas of a frame whose image cannot be read
FONT = cv2.FONT_HERSHEY_SIMPLEX
# Hershey fonts draw ASCII only: the viewers' labels use a few other characters
ASCII = str.maketrans({"·": "|", "–": "-", "←": "<-", "→": "->", "↑": "^", "⚠": "!", "±": "+/-"})


def _even(x: float) -> int:
    return max(2, 2 * int(round(x / 2)))


def ascii_text(text: str) -> str:
    """``text`` as the Hershey fonts can draw it."""
    return text.translate(ASCII).encode("ascii", "replace").decode()


@dataclass(frozen=True)
class Layout:
    """Pixel sizes of a video frame: the camera panel (``cam_w`` x ``h``) on the left, the
    bird's-eye view (``bev_w`` x ``h``) on the right."""

    cam_w: int
    bev_w: int
    h: int

    @classmethod
    def fit(cls, image_w: int, image_h: int, width: int | None = None) -> "Layout":
        """The camera at its own size, or the whole frame scaled to ``width``; the view
        beside it as tall, showing ``BEV_SPAN`` m across at the camera's own size."""
        bev_w = image_h * BEV_SPAN / (BEV_BACK + BEV_FAR)
        s = 1.0 if width is None else width / (image_w + bev_w)
        cam_w = _even(image_w * s)
        total = _even(image_w + bev_w if width is None else width)
        return cls(cam_w, max(2, total - cam_w), _even(image_h * s))

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the video frame."""
        return self.cam_w + self.bev_w, self.h

    @property
    def grid(self) -> BevGrid:
        """The bird's-eye view's raster: ``BEV_BACK + BEV_FAR`` m over the panel's height."""
        res = (BEV_BACK + BEV_FAR) / self.h
        half = self.bev_w * res / 2
        return BevGrid(-BEV_BACK, BEV_FAR, -half, half, res)

    @property
    def text(self) -> float:
        """Font scale: readable at 360 px, not shouting at 1080."""
        return max(0.4, 0.5 * self.h / 720)


def frame_camera(frame: Frame) -> Camera:
    """The frame's camera, mounted on the frame's measured road plane where it has one:
    pitch, roll and height from ``Frame.ground``, the calibrated yaw and position along
    the ground kept (the plane is found as the least turn of the calibrated mounting)."""
    k = frame.camera.intrinsics
    cam = Camera(Intrinsics(k.fx, k.fy, k.cx, k.cy, k.width, k.height, tuple(k.dist)),
                 np.asarray(frame.camera.T_ego_cam, np.float64))
    g = frame.ground
    if g is None:
        return cam
    M = cam.R @ R_EGO_CAM_LEVEL.T  # rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)
    yaw = math.atan2(M[1, 0], M[0, 0])
    return Camera(cam.intrinsics, transform(mounting_rotation(g.pitch, g.roll, yaw), [cam.t[0], cam.t[1], g.height]))


def run_fps(run: RunFolder) -> float:
    """The run's frame rate: the source's (``run.json`` ``config.source.fps``), else from
    the frame times, else ``DEFAULT_FPS``."""
    cfg = run.run_json.get("config")
    src = cfg.get("source") if isinstance(cfg, dict) else None
    fps = src.get("fps") if isinstance(src, dict) else None
    if isinstance(fps, (int, float)) and not isinstance(fps, bool) and math.isfinite(fps) and fps > 0:
        return float(fps)
    return run.frame_rate() or DEFAULT_FPS


def object_text(obj: Object, units: str = DEFAULT_UNITS) -> str:
    """The video's label of an object: class, track id, speed in ``units`` and motion
    state, lit lamps."""
    text = object_label(obj, units)
    if obj.speed is not None and obj.motion != "unknown":  # object_label shows the motion only without a speed
        text += f" {obj.motion}"
    if obj.brake == "on":
        text += " BRAKE"
    if obj.indicator in ("left", "right", "hazard"):
        text += f" {obj.indicator.upper()}"
    return text


def _ink(rgb: palette.RGB) -> tuple[int, int, int]:
    """Black or white BGR text, whichever reads on a tag filled with ``rgb``."""
    return (0, 0, 0) if 0.299 * rgb[0] + 0.587 * rgb[1] + 0.114 * rgb[2] > 140 else (255, 255, 255)


def _tag(img: np.ndarray, text: str, x: int, y: int, fill: palette.RGB, scale: float) -> None:
    """``text`` on a box filled with ``fill`` whose bottom-left corner is at ``(x, y)``,
    moved inside the image."""
    text = ascii_text(text)
    (tw, th), base = cv2.getTextSize(text, FONT, scale, 1)
    pad = max(2, int(round(3 * scale)))
    bh = th + base + 2 * pad
    x = int(min(max(0, x), max(0, img.shape[1] - tw - 2 * pad)))
    y = int(min(max(bh, y), img.shape[0]))
    cv2.rectangle(img, (x, y - bh), (x + tw + 2 * pad, y), palette.to_bgr(fill), -1)
    cv2.putText(img, text, (x + pad, y - pad - base), FONT, scale, _ink(fill), 1, cv2.LINE_AA)


def _band(img: np.ndarray, y0: int, y1: int, text: str, scale: float, fill: palette.RGB | None = None) -> None:
    """A full-width strip of text: darkened image under it, or filled with ``fill``."""
    y0, y1 = max(0, y0), min(img.shape[0], y1)
    if fill is None:
        img[y0:y1] = img[y0:y1] // 3  # darkened, not covered: the picture under it stays visible
    else:
        img[y0:y1] = palette.to_bgr(fill)
    (_, th), base = cv2.getTextSize("Ag", FONT, scale, 1)
    y = y0 + (y1 - y0 + th - base) // 2
    cv2.putText(img, ascii_text(text), (int(6 * scale) + 4, y), FONT, scale, (255, 255, 255), 1, cv2.LINE_AA)


def _line_h(scale: float) -> int:
    (_, th), base = cv2.getTextSize("Ag", FONT, scale, 1)
    return th + base + 2 * max(3, int(round(5 * scale)))


class FrameRenderer:
    """Draws the video frames of one run, in order (the lane dashes move with the ego's
    odometry, integrated frame by frame like the 3D viewers do)."""

    def __init__(self, run: RunFolder, layout: Layout, units: str = DEFAULT_UNITS) -> None:
        self.run = run
        self.layout = layout
        self.units = check_units(units)
        self.odometry = Odometry()

    def draw(self, frame: Frame) -> np.ndarray:
        """The video frame ``(h, cam_w + bev_w, 3)`` of a scene frame."""
        lay = self.layout
        odometer = self.odometry.step(frame).odometer
        try:
            cam = frame_camera(frame)
        except ValueError as e:  # a T_ego_cam that is no rigid transform, say
            raise InputError(f"frame {frame.index}: bad camera ({e})") from None
        out = np.empty((lay.h, lay.cam_w + lay.bev_w, 3), np.uint8)
        out[:, :lay.cam_w] = self._camera_panel(frame, cam, odometer)
        out[:, lay.cam_w:] = self._bev_panel(frame, odometer)
        cv2.line(out, (lay.cam_w, 0), (lay.cam_w, lay.h - 1), (0, 0, 0), 2)
        return out

    # -- camera panel ----------------------------------------------------------------
    def _image(self, frame: Frame) -> np.ndarray:
        lay = self.layout
        path = self.run.image_path(frame)
        img = read_image(path, cv2.IMREAD_COLOR) if path is not None else None
        if img is None:
            img = np.full((lay.h, lay.cam_w, 3), MISSING, np.uint8)
            note = f"image missing: {Path(frame.image).name}" if frame.image else "no camera image in the scene"
            s = lay.text * 1.2
            (tw, _), _ = cv2.getTextSize(ascii_text(note), FONT, s, 1)
            cv2.putText(img, ascii_text(note), (max(4, (lay.cam_w - tw) // 2), lay.h // 2), FONT, s,
                        (230, 230, 230), 1, cv2.LINE_AA)
            return img
        if img.shape[:2] != (lay.h, lay.cam_w):
            shrink = img.shape[1] > lay.cam_w
            img = cv2.resize(img, (lay.cam_w, lay.h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        return img

    def _camera_panel(self, frame: Frame, cam: Camera, odometer: float) -> np.ndarray:
        lay, s = self.layout, self.layout.text
        img = self._image(frame)
        k = frame.camera.intrinsics
        scale = np.array([lay.cam_w / k.width, lay.h / k.height])
        thick = max(2, int(round(2.5 * lay.h / 720)))

        for lane in frame.lanes:
            color = palette.to_bgr(palette.lane_color(lane.color))
            for strip in lane_strips(lane, odometer):
                for line in self._project(cam, resample_polyline(strip, 1.0)[0], scale):
                    cv2.polylines(img, [line], False, color, thick, cv2.LINE_AA)
        paint = palette.to_bgr(palette.MARKING)
        for m in frame.markings:  # outlines, not filled: the paint itself stays visible in the image
            for p in marking_polygons(m):
                ring = resample_polyline(np.vstack([p, p[:1]]), 0.5)[0]  # edges bend under lens distortion
                for line in self._project(cam, ring, scale):
                    cv2.polylines(img, [line], False, paint, max(1, thick // 2), cv2.LINE_AA)

        def box(b, rgb: palette.RGB, text: str, outline: bool = False) -> None:
            x1, y1 = np.round(np.array([b.x1, b.y1]) * scale).astype(int)
            x2, y2 = np.round(np.array([b.x2, b.y2]) * scale).astype(int)
            if outline:  # the lead: a white frame around its box
                cv2.rectangle(img, (x1 - thick, y1 - thick), (x2 + thick, y2 + thick),
                              palette.to_bgr(palette.HIGHLIGHT), thick)
            cv2.rectangle(img, (x1, y1), (x2, y2), palette.to_bgr(rgb), thick)
            _tag(img, text, x1 - thick // 2, y1 - thick, rgb, s)

        lead = frame.lead.object if frame.lead is not None else None
        # far ones first: a nearer object's box and label are drawn over them
        for i, o in sorted(enumerate(frame.objects), key=lambda io: io[1].box.y2 if io[1].box else -1.0):
            bones = skeleton_segments(o.keypoints, "uv") if o.keypoints else ()
            for p, q in bones:
                cv2.line(img, tuple(np.round(p * scale).astype(int)), tuple(np.round(q * scale).astype(int)),
                         palette.to_bgr(palette.SKELETON), max(1, thick // 2), cv2.LINE_AA)
            if o.box is not None:
                box(o.box, palette.class_color(o.cls), object_text(o, self.units), outline=i == lead)
        for tl in frame.traffic_lights:
            if tl.box is not None:
                box(tl.box, palette.light_color(tl.state), light_label(tl))
        for sg in frame.signs:
            if sg.box is not None:
                box(sg.box, palette.sign_color(sg.kind), sign_label(sg))

        # header, then one banner per event, warnings first; the timing note at the bottom
        lh = _line_h(s)
        head = f"frame {frame.index}  t {frame.timestamp:.1f} s  ego {speed_text(frame.ego.speed, self.units)}"
        if frame.lead is not None:
            head += "  |  " + lead_label(frame.lead, self.units)
        _band(img, 0, lh, head, s)
        y = lh
        for ev in sorted(frame.events, key=lambda e: e.kind not in WARNING_EVENTS):
            warn = ev.kind in WARNING_EVENTS
            _band(img, y, y + lh, ("! " if warn else "") + ev.message, s,
                  palette.WARNING if warn else palette.NOTICE)
            y += lh
        if self.run.timing_note:
            _band(img, lay.h - lh, lay.h, self.run.timing_note, s * 0.8)
        return img

    def _project(self, cam: Camera, points: np.ndarray, scale: np.ndarray) -> list[np.ndarray]:
        """Panel polylines ``(N, 1, 2)`` int32 of ego-frame ``points (N, 3)``, split where
        points fall behind the camera, beyond the lens model's reach or far off the image."""
        uv, ok = cam.project_ego(points)
        uv = uv * scale
        w, h = self.layout.cam_w, self.layout.h
        ok &= (uv[:, 0] > -w) & (uv[:, 0] < 2 * w) & (uv[:, 1] > -h) & (uv[:, 1] < 2 * h)
        runs, start = [], None
        for i, good in enumerate(np.append(ok, False)):
            if good and start is None:
                start = i
            elif not good and start is not None:
                if i - start >= 2:
                    runs.append(np.round(uv[start:i]).astype(np.int32).reshape(-1, 1, 2))
                start = None
        return runs

    # -- bird's-eye view -------------------------------------------------------------
    def _bev_panel(self, frame: Frame, odometer: float) -> np.ndarray:
        lay, s = self.layout, self.layout.text
        grid = lay.grid
        img = np.full((lay.h, lay.bev_w, 3), BACKGROUND, np.uint8)

        def px(xy) -> np.ndarray:
            return np.round(grid.to_bev(np.asarray(xy, np.float64)[..., :2].reshape(-1, 2))).astype(np.int32)

        for mesh, rgb in ((road_surface(frame.lanes), palette.ROAD), (ego_lane_surface(frame.lanes), palette.EGO_LANE)):
            if mesh is not None:  # a band of quads: left edge at even vertices, right edge at odd ones
                v = mesh[0]
                cv2.fillPoly(img, [px(np.concatenate([v[0::2], v[1::2][::-1]]))], palette.to_bgr(rgb), cv2.LINE_AA)
        small = s * 0.8
        for x in range(0, int(BEV_FAR) + 1, 10):
            row = int(px([[x, 0.0]])[0, 1])
            cv2.line(img, (0, row), (lay.bev_w - 1, row), GRID, 1)
            if x:
                cv2.putText(img, f"{x} m", (4, row - 4), FONT, small, GRID_TEXT, 1, cv2.LINE_AA)
        for y in range(-int(grid.y_max) // 5 * 5, int(grid.y_max) + 1, 5):
            col = int(px([[0.0, y]])[0, 0])
            cv2.line(img, (col, 0), (col, lay.h - 1), GRID, 1)
        thick = max(1, int(round(2 * lay.h / 720)))
        for lane in frame.lanes:
            color = palette.to_bgr(palette.lane_color(lane.color))
            for strip in lane_strips(lane, odometer):
                cv2.polylines(img, [px(strip).reshape(-1, 1, 2)], False, color, thick, cv2.LINE_AA)
        for m in frame.markings:
            for p in marking_polygons(m):  # one at a time: fillPoly leaves where polygons overlap unfilled
                cv2.fillPoly(img, [px(p).reshape(-1, 1, 2)], palette.to_bgr(palette.MARKING), cv2.LINE_AA)

        r = max(3, int(round(0.6 / grid.resolution)))  # lights and signs: 1.2 m marks
        for tl in frame.traffic_lights:
            if tl.position is not None:
                c = tuple(px([tl.position])[0])
                cv2.circle(img, c, r, palette.to_bgr(palette.light_color(tl.state)), -1, cv2.LINE_AA)
                cv2.circle(img, c, r, (0, 0, 0), 1, cv2.LINE_AA)
        for sg in frame.signs:
            if sg.position is not None:
                cx, cy = px([sg.position])[0]
                cv2.rectangle(img, (cx - r, cy - r), (cx + r, cy + r), palette.to_bgr(palette.sign_color(sg.kind)), -1)
                cv2.rectangle(img, (cx - r, cy - r), (cx + r, cy + r), (0, 0, 0), 1)

        lead = frame.lead.object if frame.lead is not None else None
        for i, o in enumerate(frame.objects):
            if o.center is None:
                continue
            corners = box_corners(o.center, object_size(o, size_prior(o.cls)), o.yaw or 0.0)[::2]  # the 4 bottom ones
            poly = px(corners[[0, 1, 3, 2]])  # around the box
            color = palette.to_bgr(palette.class_color(o.cls))
            cv2.fillConvexPoly(img, poly, color, cv2.LINE_AA)
            cv2.polylines(img, [poly.reshape(-1, 1, 2)], True,
                          palette.to_bgr(palette.HIGHLIGHT) if i == lead else (0, 0, 0), 2 if i == lead else 1,
                          cv2.LINE_AA)
            arrow = velocity_arrow(o)
            if arrow is not None:  # where it will be in 1 s
                a, b = px([o.center, np.asarray(o.center) + arrow[1]])
                cv2.arrowedLine(img, tuple(a), tuple(b), palette.to_bgr(palette.VELOCITY), thick, cv2.LINE_AA,
                                tipLength=0.25)
            if o.track_id is not None:
                x, y = poly[:, 0].max() + 3, int(poly[:, 1].mean()) + 4
                cv2.putText(img, f"#{o.track_id}", (int(x), y), FONT, small, color, 1, cv2.LINE_AA)

        (ex, ey), (hx, hy) = (EGO_CENTER_X, 0.0), EGO_HALF
        ego = px([[ex + hx, ey + hy], [ex + hx, ey - hy], [ex - hx, ey - hy], [ex - hx, ey + hy]])
        cv2.fillConvexPoly(img, ego, palette.to_bgr(palette.EGO), cv2.LINE_AA)
        cv2.polylines(img, [ego.reshape(-1, 1, 2)], True, palette.to_bgr(palette.HIGHLIGHT), 2, cv2.LINE_AA)
        cv2.putText(img, "bird's-eye view, 10 m grid", (4, _line_h(small) - 6), FONT, small, GRID_TEXT, 1, cv2.LINE_AA)
        return img


@dataclass(frozen=True)
class RenderStats:
    path: Path
    frames: int
    size: tuple[int, int]  # (width, height) px
    fps: float
    seconds: float

    @property
    def ms_per_frame(self) -> float:
        return 1000.0 * self.seconds / max(1, self.frames)


def render_run(run_dir: str | Path, out: str | Path, *, fps: float | None = None, width: int | None = None,
               units: str = DEFAULT_UNITS, frames_dir: str | None = None, progress: bool = True) -> RenderStats:
    """Write the run folder ``run_dir`` as the MP4 video ``out``: ``fps`` frames per
    second (default the run's, :func:`run_fps`), ``width`` px wide (default: the camera at
    its own size), speeds in ``units``. Bad input is an InputError; ``out`` appears only
    complete."""
    check_units(units)
    out = Path(out)
    if out.is_dir():
        raise InputError(f"cannot write the video {out}: it is a folder")
    if out.suffix.lower() != ".mp4":
        raise InputError(f"--out must name an .mp4 file, got {out}")
    if fps is not None and not (math.isfinite(fps) and 0 < fps <= 1000):
        raise InputError(f"--fps must be a frame rate above 0 and at most 1000, got {fps:g}")
    if width is not None and not MIN_WIDTH <= width <= MAX_WIDTH:
        raise InputError(f"--width must be between {MIN_WIDTH} and {MAX_WIDTH} px, got {width}")
    run = RunFolder(run_dir, frames_dir)
    k = run[0].camera.intrinsics
    layout = Layout.fit(k.width, k.height, width)
    rate = fps if fps is not None else run_fps(run)
    renderer = FrameRenderer(run, layout, units)
    tmp = temp_beside(out, "the video", ".tmp.mp4")  # the writer picks the container from the suffix
    done = False
    t0 = time.perf_counter()
    try:
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*FOURCC), rate, layout.size)
        if not writer.isOpened():
            raise InputError(f"cannot write the video {out}: OpenCV's {FOURCC} encoder did not open")
        try:
            for frame in tqdm(run.frames(), total=len(run), unit="frame", desc="render",
                              disable=None if progress else True):  # None: silent when stderr is no terminal
                writer.write(renderer.draw(frame))
        finally:
            writer.release()
        if tmp.stat().st_size == 0:
            raise InputError(f"cannot write the video {out}: the encoder wrote nothing")
        os.replace(tmp, out)
        done = True
    finally:
        if not done:
            tmp.unlink(missing_ok=True)
    return RenderStats(out, len(run), layout.size, rate, time.perf_counter() - t0)
