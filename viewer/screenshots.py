"""Screenshots of both viewers from a synthetic run or a run folder, in headless Chromium.

    python -m twin.viewer.screenshots [--out docs] [--source auto|synth|sample] [--frames 40]
    python -m twin.viewer.screenshots --run RUN [--frame K] [--prefix tesla-]

writes ``docs/rerun.png`` (the Rerun web viewer, served offline by ``rerun --serve-web``
from the wheel) and ``docs/viser.png`` (the Viser page). ``--source synth`` renders a
``twin synth`` sequence (its ``truth/`` frames), ``sample`` the built-in sample scene
below, ``auto`` the synthesiser when it is installed and the sample scene otherwise.

The module also holds what the browser tests share with it: :func:`sample_run`, a small
deterministic road scene written as a run folder (every class, a braking car, a blinking
indicator, a traffic light turning red, signs, pedestrians with keypoints, debug images),
and :class:`Browser`, headless Chromium driven through selenium and the Debian
chromedriver.

Chromium: ``apt-get install -y chromium chromium-driver``; selenium: the ``browser`` extra.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from twin import palette
from twin.vocab import MOTOR_VEHICLES

from .run_folder import free_port, lane_strips, skeleton_segments, wait_for_port  # free_port: tests, benchmarks

# ========================================================================= sample run ==
FPS = 10.0
RADIUS = 600.0  # m, the road bends gently left
WIDTH, HEIGHT = 640, 360
EGO_SPEED = 10.0
# lane lines: lateral offset (m, left +), colour, style
LANE_LINES = [(8.75, "white", "solid"), (5.25, "yellow", "double"), (1.75, "white", "dashed"),
              (-1.75, "white", "solid")]


@dataclass
class Actor:
    track_id: int
    cls: str
    lateral: float  # m from the ego lane centre, left +
    s0: float  # arc length at t = 0, m
    speed: float  # along the road, m/s (negative: oncoming)
    size: tuple[float, float, float]
    subclass: str = "unknown"
    brake_after: float | None = None  # brake lamp lit from this time, s
    indicator: str = "none"
    decel: float = 0.0  # m/s² while braking
    motion: str = "moving"


ACTORS = [
    Actor(1, "car", 0.0, 13.0, 9.0, (4.5, 1.85, 1.5), "sedan", brake_after=0.3, decel=2.5),
    Actor(2, "truck", 3.5, 21.0, 10.5, (8.0, 2.5, 3.2), indicator="right"),
    Actor(3, "bus", 7.0, 95.0, -9.0, (12.0, 2.55, 3.2)),
    Actor(4, "motorcycle", 3.5, 30.0, 12.5, (2.1, 0.8, 1.4)),
    Actor(5, "bicycle", -2.6, 12.0, 4.5, (1.8, 0.6, 1.1)),
    Actor(6, "car", -3.3, 30.0, 0.0, (4.3, 1.8, 1.45), "hatchback", motion="parked"),
    Actor(7, "car", -3.3, 40.0, 0.0, (4.8, 1.9, 1.7), "suv", motion="parked", indicator="hazard"),
    Actor(8, "person", -5.4, 16.0, 1.3, (0.5, 0.6, 1.75)),
    Actor(9, "person", -5.9, 24.0, -1.1, (0.5, 0.6, 1.7)),
    Actor(10, "cone", -2.3, 52.0, 0.0, (0.3, 0.3, 0.7), motion="parked"),
]
TRAFFIC_LIGHT = (-4.3, 62.0, 3.85)  # lateral, arc length, housing height
SIGNS = [(20, "speed_limit", -4.6, 36.0), (21, "stop", -4.6, 80.0)]


def _light_state(t: float) -> str:
    return "green" if t < 0.6 else ("yellow" if t < 1.2 else "red")


def _road_point(s: float, lateral: float) -> tuple[np.ndarray, float]:
    """World position and heading of the point ``lateral`` m left of the ego lane centre
    at arc length ``s`` (world = ego frame at t = 0; the road turns left with RADIUS)."""
    th = s / RADIUS
    r = RADIUS - lateral
    return np.array([r * math.sin(th), RADIUS - r * math.cos(th), 0.0]), th


def _to_ego(p_world: np.ndarray, ego_xy: np.ndarray, ego_yaw: float) -> np.ndarray:
    c, s = math.cos(ego_yaw), math.sin(ego_yaw)
    d = np.asarray(p_world, dtype=np.float64)[..., :2] - ego_xy
    x = c * d[..., 0] + s * d[..., 1]
    y = -s * d[..., 0] + c * d[..., 1]
    z = np.asarray(p_world, dtype=np.float64)[..., 2]
    return np.stack([x, y, z], axis=-1)


def _actor_s(a: Actor, t: float) -> tuple[float, float]:
    """Arc length and speed of an actor at time t (constant deceleration once braking)."""
    if a.brake_after is None or t <= a.brake_after or a.decel <= 0:
        return a.s0 + a.speed * t, a.speed
    t0 = a.brake_after
    s0 = a.s0 + a.speed * t0
    tb = min(t - t0, a.speed / a.decel)
    return s0 + a.speed * tb - 0.5 * a.decel * tb * tb, max(0.0, a.speed - a.decel * (t - t0))


_STANDING = {"nose": (0.08, 0, 1.62), "left_eye": (0.07, 0.03, 1.66), "right_eye": (0.07, -0.03, 1.66),
             "left_ear": (0.0, 0.07, 1.63), "right_ear": (0.0, -0.07, 1.63),
             "left_shoulder": (0, 0.19, 1.42), "right_shoulder": (0, -0.19, 1.42),
             "left_elbow": (0.05, 0.24, 1.12), "right_elbow": (-0.05, -0.24, 1.12),
             "left_wrist": (0.12, 0.24, 0.86), "right_wrist": (-0.1, -0.25, 0.86),
             "left_hip": (0, 0.11, 0.92), "right_hip": (0, -0.11, 0.92),
             "left_knee": (0.12, 0.11, 0.5), "right_knee": (-0.08, -0.11, 0.5),
             "left_ankle": (0.08, 0.11, 0.08), "right_ankle": (-0.15, -0.11, 0.08)}


def _standing_keypoints(h: float) -> dict[str, tuple[float, float, float]]:
    """COCO keypoints of a person ``h`` m tall standing at the origin facing +x."""
    k = h / 1.75
    return {n: (x * k, y * k, z * k) for n, (x, y, z) in _STANDING.items()}


def sample_frames(frames: int = 20):
    """The sample scene as (Frame, rendered BGR image, debug images) per frame."""
    from twin.geometry import Camera, Intrinsics
    from twin.schema import Frame

    k = Intrinsics(fx=480.0, fy=480.0, cx=319.5, cy=179.5, width=WIDTH, height=HEIGHT)
    cam = Camera.mounted(k, height=1.5, pitch=0.04)
    cam_doc = {"intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width,
                              "height": k.height, "dist": []},
               "T_ego_cam": np.round(cam.T_ego_cam, 12).tolist(), "baseline": None}
    out = []
    for i in range(frames):
        t = i / FPS
        s_ego = EGO_SPEED * t
        ego_p, ego_yaw = _road_point(s_ego, 0.0)
        ego_xy = ego_p[:2]
        lanes = []
        for lid, (lat, col, style) in enumerate(LANE_LINES):
            ss = s_ego + np.arange(-6.0, 70.0, 2.0)
            pts = np.array([_road_point(s, lat)[0] for s in ss])
            pe = _to_ego(pts, ego_xy, ego_yaw)
            side = "ego_left" if lat == 1.75 else ("ego_right" if lat == -1.75 else "other")
            lanes.append({"id": lid, "points": np.round(pe, 3).tolist(), "color": col, "style": style,
                          "side": side, "confidence": 0.9})
        objects = []
        for a in ACTORS:
            s, v = _actor_s(a, t)
            wp, heading = _road_point(s, a.lateral)
            if a.speed < 0:
                heading += math.pi
            c = _to_ego(wp, ego_xy, ego_yaw)
            if not (-12.0 < c[0] < 90.0):
                continue
            yaw = (heading - ego_yaw + math.pi) % (2 * math.pi) - math.pi
            L, W, H = a.size
            center = [float(c[0]), float(c[1]), H / 2]
            sp = abs(v)
            vel = [sp * math.cos(yaw), sp * math.sin(yaw), 0.0]
            obj = {"track_id": a.track_id, "cls": a.cls, "subclass": a.subclass, "score": 0.9,
                   "center": np.round(center, 3).tolist(), "size": list(a.size), "yaw": round(yaw, 4),
                   "velocity": np.round(vel, 3).tolist(), "speed": round(sp, 3),
                   "motion": a.motion if sp < 0.05 else "moving",
                   "brake": "unknown" if a.cls in ("person", "cone", "bicycle") else
                   ("on" if a.brake_after is not None and t > a.brake_after else "off"),
                   "indicator": a.indicator if a.cls in MOTOR_VEHICLES else "unknown",
                   "confidence": 0.8}
            if a.cls == "person":
                R = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
                kps = []
                for name, kp in _standing_keypoints(H).items():
                    xyz = R @ np.array(kp) + [c[0], c[1], 0.0]
                    uv, ok = cam.project_ego(xyz)
                    if ok[0]:
                        kps.append({"name": name, "uv": np.round(uv[0], 2).tolist(), "score": 0.9,
                                    "xyz": np.round(xyz, 3).tolist()})
                obj["keypoints"] = kps
            objects.append(obj)
        lights = []
        lat, s_l, h = TRAFFIC_LIGHT
        pe = _to_ego(_road_point(s_l, lat)[0], ego_xy, ego_yaw)
        lights.append({"track_id": 30, "score": 0.95, "position": [float(pe[0]), float(pe[1]), h],
                       "state": _light_state(t), "arrow": "none", "facing": "front"})
        signs = []
        for tid, kind, lat, s_s in SIGNS:
            pe = _to_ego(_road_point(s_s, lat)[0], ego_xy, ego_yaw)
            signs.append({"track_id": tid, "kind": kind, "value": 50.0 if kind == "speed_limit" else None,
                          "unit": "km/h" if kind == "speed_limit" else "unknown",
                          "text": "50" if kind == "speed_limit" else "STOP", "score": 0.9,
                          "position": [float(pe[0]), float(pe[1]), 1.825]})
        events = []
        if t > 0.3:
            events.append({"kind": "lead_vehicle_braking", "message": "car #1 ahead is braking",
                           "distance": round(objects[0]["center"][0], 2), "track_id": 1})
        doc = {"index": i, "timestamp": round(t, 6), "image": f"images/{i:06d}.jpg", "camera": cam_doc,
               "ego": {"speed": EGO_SPEED, "yaw_rate": EGO_SPEED / RADIUS, "source": "synthetic"},
               "lanes": lanes, "objects": objects, "traffic_lights": lights, "signs": signs, "events": events,
               "debug": {"lanes/bev": f"debug/lanes/bev/{i:06d}.png"}, "stages": ["sample"]}
        frame = Frame.model_validate(doc)
        image, boxes = _render(frame, cam, s_ego)
        for o, b in zip(frame.objects, boxes["objects"]):
            o.box = b
            o.truncated = b is not None and (b.x1 <= 0 or b.y1 <= 0 or b.x2 >= WIDTH - 1 or b.y2 >= HEIGHT - 1)
        for tl, b in zip(frame.traffic_lights, boxes["lights"]):
            tl.box = b
        for sg, b in zip(frame.signs, boxes["signs"]):
            sg.box = b
        out.append((frame, image, {"lanes/bev": _bev(frame, s_ego)}))
    return out


def sample_run(out: str | Path, frames: int = 20) -> Path:
    """Write the sample scene as a run folder (frames/, images/, debug/, run.json)."""
    from twin.io import write_image, write_json

    out = Path(out)
    if (out / "frames").is_dir():
        shutil.rmtree(out / "frames")
    for frame, image, debug in sample_frames(frames):
        write_image(out / frame.image, image)
        for name, img in debug.items():
            write_image(out / frame.debug[name], img)
        write_json(out / "frames" / f"{frame.index:06d}.json", frame.model_dump(mode="json"))
    write_json(out / "run.json", {"status": "done", "frames": frames,
                                  "config": {"source": {"kind": "viewer-sample"}, "stages": []}})
    return out


# -- a tiny rasteriser for the sample's camera images ------------------------------------
def _clip_near(poly: np.ndarray, near: float = 0.3) -> np.ndarray:
    """Clip a camera-frame polygon against z = near (Sutherland-Hodgman)."""
    out = []
    n = len(poly)
    for j in range(n):
        a, b = poly[j], poly[(j + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            u = (near - a[2]) / (b[2] - a[2])
            out.append(a + u * (b - a))
    return np.array(out)


def _fill(img, cam, poly_ego, color, shade=1.0):
    pc = _clip_near(cam.ego_to_cam(np.asarray(poly_ego, dtype=np.float64)))
    if len(pc) < 3:
        return None
    uv, _ = cam.project(pc)
    c = tuple(int(min(255, v * shade)) for v in palette.to_bgr(color))
    cv2.fillPoly(img, [np.round(uv * 8).astype(np.int32)], c, lineType=cv2.LINE_AA, shift=3)
    return uv


def _box_faces(center, size, yaw):
    from .run_folder import box_corners

    C = box_corners(center, size, yaw)  # index = 4*ix + 2*iy + iz
    faces = {"back": [0, 2, 3, 1], "front": [4, 5, 7, 6], "right": [0, 1, 5, 4], "left": [2, 6, 7, 3],
             "top": [1, 3, 7, 5]}
    return C, {k: C[v] for k, v in faces.items()}


def _render(frame, cam, s_ego):
    """A flat-shaded picture of the scene from the camera, and each item's 2D box."""
    from twin.schema import Box2D

    img = np.empty((HEIGHT, WIDTH, 3), np.uint8)
    hv = int(np.clip(cam.horizon_v(), 0, HEIGHT))
    for v in range(HEIGHT):  # sky and ground
        if v < hv:
            a = v / max(1, hv)
            img[v] = (int(235 - 50 * a), int(200 - 20 * a), int(150 + 10 * a))
        else:
            img[v] = palette.to_bgr(palette.GROUND)
    lanes = frame.lanes
    left = np.asarray(lanes[0].points)
    right = np.asarray(lanes[-1].points)
    road = np.vstack([left + [0, 0.4, 0], right[::-1] - [0, 0.4, 0]])
    _fill(img, cam, road, palette.ROAD)
    for lane in lanes:
        for strip in lane_strips(lane, s_ego):
            for a, b in zip(strip[:-1], strip[1:]):
                d = np.array([-(b - a)[1], (b - a)[0], 0.0])
                d = 0.07 * d / (np.linalg.norm(d) or 1)
                _fill(img, cam, [a + d, b + d, b - d, a - d], palette.lane_color(lane.color))

    def project_box(center, size, yaw):
        C, _ = _box_faces(center, size, yaw)
        pc = cam.ego_to_cam(C)
        if (pc[:, 2] > 0.3).sum() < 1:
            return None
        uv, _ = cam.project(pc[pc[:, 2] > 0.3])
        x1, y1 = np.clip(uv.min(axis=0), 0, [WIDTH - 1, HEIGHT - 1])
        x2, y2 = np.clip(uv.max(axis=0), 0, [WIDTH - 1, HEIGHT - 1])
        if x2 - x1 < 1 or y2 - y1 < 1:
            return None
        return Box2D(x1=round(float(x1), 1), y1=round(float(y1), 1), x2=round(float(x2), 1), y2=round(float(y2), 1))

    items = []  # (distance, draw function)
    boxes = {"objects": [], "lights": [], "signs": []}
    for o in frame.objects:
        boxes["objects"].append(project_box(o.center, o.size, o.yaw))

        def draw(o=o):
            if o.cls == "person" and o.keypoints:
                segs = skeleton_segments(o.keypoints, "uv")
                col = palette.to_bgr(palette.class_color("person"))
                for a, b in segs:
                    cv2.line(img, tuple(np.round(a).astype(int)), tuple(np.round(b).astype(int)), col, 3, cv2.LINE_AA)
                return
            _, faces = _box_faces(o.center, o.size, o.yaw)
            cam_pos = cam.t
            base = palette.class_color(o.cls)
            for name, quad in faces.items():
                normal = np.cross(quad[1] - quad[0], quad[3] - quad[0])
                if np.dot(normal, cam_pos - quad.mean(axis=0)) <= 0:
                    continue
                shade = {"top": 1.1, "back": 0.8, "front": 0.8}.get(name, 0.62)
                _fill(img, cam, quad, base, shade)
            if o.brake == "on":
                from twin.geometry import rot_z

                from .run_folder import lamp_offsets

                for slot in ("brake_left", "brake_right"):
                    p = rot_z(o.yaw) @ np.array(lamp_offsets(tuple(o.size))[slot]) + o.center
                    uv, ok = cam.project_ego(p)
                    if ok[0]:
                        cv2.circle(img, tuple(np.round(uv[0]).astype(int)), 4, (40, 40, 255), -1, cv2.LINE_AA)
        items.append((float(np.hypot(o.center[0], o.center[1])), draw))
    for tl in frame.traffic_lights:
        p = np.array(tl.position)
        boxes["lights"].append(project_box(p, (0.3, 0.4, 1.1), 0.0))

        def draw(p=p, state=tl.state):
            _fill(img, cam, [[p[0], p[1] + 0.06, 0], [p[0], p[1] - 0.06, 0], [p[0], p[1] - 0.06, p[2]],
                             [p[0], p[1] + 0.06, p[2]]], (110, 110, 115))
            _fill(img, cam, [[p[0] - 0.1, p[1] + 0.2, p[2] - 0.55], [p[0] - 0.1, p[1] - 0.2, p[2] - 0.55],
                             [p[0] - 0.1, p[1] - 0.2, p[2] + 0.55], [p[0] - 0.1, p[1] + 0.2, p[2] + 0.55]], (30, 30, 32))
            for dz, st in ((0.37, "red"), (0.0, "yellow"), (-0.37, "green")):
                uv, ok = cam.project_ego([p[0] - 0.12, p[1], p[2] + dz])
                c = palette.light_color(st) if st == state else (60, 60, 60)
                if ok[0]:
                    cv2.circle(img, tuple(np.round(uv[0]).astype(int)), 3, palette.to_bgr(c), -1, cv2.LINE_AA)
        items.append((float(np.hypot(p[0], p[1])), draw))
    for sg in frame.signs:
        p = np.array(sg.position)
        boxes["signs"].append(project_box(p, (0.05, 0.7, 0.7), 0.0))

        def draw(p=p, kind=sg.kind):
            _fill(img, cam, [[p[0], p[1] + 0.03, 0], [p[0], p[1] - 0.03, 0], [p[0], p[1] - 0.03, p[2]],
                             [p[0], p[1] + 0.03, p[2]]], (110, 110, 115))
            _fill(img, cam, [[p[0] - 0.05, p[1] + 0.35, p[2] - 0.35], [p[0] - 0.05, p[1] - 0.35, p[2] - 0.35],
                             [p[0] - 0.05, p[1] - 0.35, p[2] + 0.35], [p[0] - 0.05, p[1] + 0.35, p[2] + 0.35]],
                  palette.sign_color(kind))
        items.append((float(np.hypot(p[0], p[1])), draw))
    for _, draw in sorted(items, key=lambda it: -it[0]):
        draw()
    return img, boxes


def _bev(frame, s_ego, scale: float = 4.0) -> np.ndarray:
    """A bird's-eye debug image (x up, y left): lanes and object footprints."""
    from .run_folder import box_corners

    h, w = int(80 * scale), int(30 * scale)
    img = np.full((h, w, 3), 40, np.uint8)

    def px(p):
        return np.column_stack([w / 2 - p[:, 1] * scale, h - (p[:, 0] + 10) * scale])

    for lane in frame.lanes:
        for strip in lane_strips(lane, s_ego):
            cv2.polylines(img, [np.round(px(strip) * 8).astype(np.int32)], False,
                          palette.to_bgr(palette.lane_color(lane.color)), 2, cv2.LINE_AA, shift=3)
    for o in frame.objects:
        C = box_corners(o.center, o.size, o.yaw)[[0, 4, 6, 2]]
        cv2.fillPoly(img, [np.round(px(C) * 8).astype(np.int32)], palette.to_bgr(palette.class_color(o.cls)),
                     cv2.LINE_AA, shift=3)
    return img


# ============================================================================ browser ==
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--no-first-run", "--hide-scrollbars", "--mute-audio", "--disable-dev-shm-usage")


def chromium_paths() -> tuple[str | None, str | None]:
    browser = os.environ.get("TWIN_CHROMIUM") or next(
        (p for p in (shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome")) if p), None)
    driver = os.environ.get("TWIN_CHROMEDRIVER") or shutil.which("chromedriver")
    return browser, driver


def browser_unavailable() -> str | None:
    """Why headless-browser screenshots cannot be taken here, or None when they can."""
    browser, driver = chromium_paths()
    if browser is None:
        return "chromium is not installed (apt-get install -y chromium chromium-driver)"
    if driver is None:
        return "chromedriver is not installed (apt-get install -y chromium-driver)"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (pip install -e '.[test]')"
    return None


class Browser:
    """Headless Chromium (software WebGL through SwiftShader) with a fixed viewport and a
    fresh profile, driven through selenium and the system chromedriver."""

    def __init__(self, width: int = 1280, height: int = 720) -> None:
        reason = browser_unavailable()
        if reason:
            raise RuntimeError(reason)
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service

        browser, driver = chromium_paths()
        self.width, self.height = width, height
        self.profile = tempfile.mkdtemp(prefix="twin-chromium-")
        opts = webdriver.ChromeOptions()
        opts.binary_location = browser
        for flag in CHROMIUM_FLAGS:
            opts.add_argument(flag)
        opts.add_argument(f"--window-size={width},{height}")
        opts.add_argument(f"--user-data-dir={self.profile}")
        self.driver = webdriver.Chrome(service=Service(driver), options=opts)
        self.driver.set_page_load_timeout(60)
        self.driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride",
                                    {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False})

    def open(self, url: str) -> None:
        self.driver.get(url)

    def add_css(self, css: str) -> None:
        self.driver.execute_script(
            "const s = document.createElement('style'); s.textContent = arguments[0];"
            "document.head.appendChild(s);", css)

    def grab(self, tries: int = 4) -> np.ndarray:
        """The viewport as an RGB image (a software-rendering page can keep the renderer
        busy past chromedriver's patience, so a few tries)."""
        import base64

        from selenium.common.exceptions import TimeoutException, WebDriverException

        for attempt in range(tries):
            try:
                shot = self.driver.execute_cdp_cmd("Page.captureScreenshot", {"format": "png"})
                break
            except (TimeoutException, WebDriverException):
                if attempt == tries - 1:
                    raise
                time.sleep(2.0)
        png = base64.b64decode(shot["data"])
        img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
        if img.shape[:2] != (self.height, self.width):
            img = cv2.resize(img, (self.width, self.height), interpolation=cv2.INTER_AREA)
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def settle(self, *, min_wait: float = 4.0, timeout: float = 90.0, interval: float = 2.0,
               tol: float = 0.3) -> np.ndarray:
        """Screenshots until two in a row agree (mean abs difference below ``tol``)."""
        time.sleep(min_wait)
        prev = self.grab()
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            time.sleep(interval)
            cur = self.grab()
            if np.abs(cur.astype(np.int16) - prev).mean() < tol:
                return cur
            prev = cur
        return prev

    def console(self) -> list[str]:
        try:
            return [e.get("message", "") for e in self.driver.get_log("browser")]
        except Exception:  # noqa: BLE001 - logs are a debugging aid only
            return []

    def close(self) -> None:
        try:
            self.driver.quit()
        finally:
            shutil.rmtree(self.profile, ignore_errors=True)

    def __enter__(self) -> "Browser":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def stop_process(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    """Stop a server started with ``start_new_session=True``: its whole process group."""
    import signal

    if proc.poll() is not None:
        return
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            proc.send_signal(sig)
        try:
            proc.wait(timeout)
            return
        except subprocess.TimeoutExpired:
            continue


@contextlib.contextmanager
def rerun_web_server(rrd: str | Path, host: str = "127.0.0.1"):
    """``rerun --serve-web RRD`` on free loopback ports; yields the viewer URL, stops it after."""
    from .rerun_view import rerun_command

    web, grpc = free_port(host), free_port(host)
    env = dict(os.environ, RERUN_ANALYTICS="0")
    log = tempfile.TemporaryFile()
    proc = subprocess.Popen(rerun_command() + ["--serve-web", str(rrd), "--bind", host, "--web-viewer-port", str(web),
                                               "--port", str(grpc)], stdout=log, stderr=subprocess.STDOUT, env=env,
                            start_new_session=True)
    try:
        if not (wait_for_port(web, host) and wait_for_port(grpc, host)):
            log.seek(0)
            raise RuntimeError(f"rerun --serve-web did not start: {log.read().decode(errors='replace')[-2000:]}")
        from urllib.parse import quote

        yield f"http://{host}:{web}/?url={quote(f'rerun+http://{host}:{grpc}/proxy', safe='')}"
    finally:
        stop_process(proc)
        log.close()


def screenshot_rerun(rrd: str | Path, size: tuple[int, int] = (1280, 720), browser: Browser | None = None) -> np.ndarray:
    """The Rerun web viewer showing a recording (its last frame), as RGB."""
    own = browser is None
    browser = browser or Browser(*size)
    try:
        with rerun_web_server(rrd) as url:
            browser.open(url)
            return browser.settle(min_wait=8.0, timeout=120.0, interval=3.0)
    finally:
        if own:
            browser.close()


# viser's notice about software WebGL covers part of the scene in headless Chromium
VISER_CSS = ".mantine-Notifications-root { display: none !important; }"


def screenshot_viser(run_dir: str | Path, *, frame: int | None = None, size: tuple[int, int] = (1280, 720),
                     browser: Browser | None = None, frames_dir: str | None = None) -> np.ndarray:
    """The Viser page of a run at ``frame`` (default: the last), as RGB."""
    from .viser_view import ViserTwin

    twin = ViserTwin(run_dir, port=free_port(), frames_dir=frames_dir)
    own = browser is None
    try:
        twin.show(len(twin.frames) - 1 if frame is None else frame)
        browser = browser or Browser(*size)
        browser.open(twin.url)
        end = time.monotonic() + 60
        while not twin.server.get_clients() and time.monotonic() < end:
            time.sleep(0.2)
        browser.add_css(VISER_CSS)
        # a loaded machine can deliver the page's own initial camera after the one set on
        # connect: place the eye again once the page is up
        time.sleep(2.0)
        twin.reset_cameras()
        return browser.settle(min_wait=6.0, timeout=150.0, interval=3.0)
    finally:
        if own and browser is not None:
            browser.close()
        twin.stop()


# ============================================================================== main ==
def synthetic_run(out: Path, source: str = "auto", frames: int = 40) -> tuple[Path, str | None]:
    """A synthetic run folder for the screenshots: ``(run folder, frames_dir)``."""
    if source in ("auto", "synth"):
        try:
            from twin.synth import synthesize
        except ImportError:
            if source == "synth":
                raise
        else:
            data = synthesize(out / "synth", frames=frames, seed=0, preset="small", progress=False)
            return Path(data), "truth"
    return sample_run(out / "sample", frames), "frames"


def showcase_frame(run_dir: str | Path, frames_dir: str | None = None) -> int:
    """The frame that shows the most of the twin: a lit brake lamp near ahead, a lit
    traffic light, blinking indicators, many classes, lanes."""
    from .run_folder import RunFolder, indicator_lit

    run = RunFolder(run_dir, frames_dir)
    best, best_score = len(run) - 1, -1.0
    for i, f in enumerate(run.frames()):
        score = 2.0 * (len(f.lanes) >= 2) + len({o.cls for o in f.objects})
        braking = [o.center[0] for o in f.objects if o.brake == "on" and o.center is not None and o.center[0] > 3]
        if braking:
            score += 4.0 + 2.0 * max(0.0, 1.0 - min(braking) / 40.0)
        if any(t.state in ("red", "yellow", "green") and t.position is not None and t.position[0] < 60
               for t in f.traffic_lights):
            score += 3.0
        if indicator_lit(f.timestamp) and any(o.indicator in ("left", "right", "hazard") for o in f.objects):
            score += 1.0
        if score > best_score:
            best, best_score = i, score
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m twin.viewer.screenshots", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="docs", help="folder for rerun.png and viser.png (default: %(default)s)")
    ap.add_argument("--source", choices=("auto", "synth", "sample"), default="auto",
                    help="synthetic data: the twin synthesiser, the built-in sample scene, or auto (default)")
    ap.add_argument("--frames", type=int, default=60,
                    help="frames in the run; the one showing the most is picked (default: %(default)s)")
    ap.add_argument("--size", default="1280x720", help="viewport WIDTHxHEIGHT (default: %(default)s)")
    ap.add_argument("--only", choices=("rerun", "viser"), help="take one of the two screenshots")
    ap.add_argument("--run", help="a finished run folder (e.g. of real footage) instead of a synthetic run")
    ap.add_argument("--frame", type=int, help="frame to show (default: the one that shows the most)")
    ap.add_argument("--prefix", default="", help="file name prefix: PREFIXrerun.png, PREFIXviser.png")
    args = ap.parse_args(argv)
    reason = browser_unavailable()
    if reason:
        print(f"screenshots: {reason}", file=sys.stderr)
        return 2
    w, h = (int(v) for v in args.size.lower().split("x"))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from .rerun_view import record_run

    with tempfile.TemporaryDirectory(prefix="twin-shots-") as tmp:
        if args.run:
            run, frames_dir = Path(args.run), None
            if not (run / "frames").is_dir():
                print(f"screenshots: {run} holds no frames/ (not a twin run folder)", file=sys.stderr)
                return 2
        else:
            run, frames_dir = synthetic_run(Path(tmp), args.source, args.frames)
        k = showcase_frame(run, frames_dir) if args.frame is None else args.frame
        print(f"showing frame {k} of {run}")
        if args.only in (None, "rerun"):
            rrd = Path(tmp) / "twin.rrd"
            record_run(run, rrd, frames_dir=frames_dir, play_state="following", limit=k + 1)
            img = screenshot_rerun(rrd, (w, h))
            cv2.imwrite(str(out / f"{args.prefix}rerun.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            print(f"wrote {out / f'{args.prefix}rerun.png'}")
        if args.only in (None, "viser"):
            img = screenshot_viser(run, frame=k, size=(w, h), frames_dir=frames_dir)
            cv2.imwrite(str(out / f"{args.prefix}viser.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            print(f"wrote {out / f'{args.prefix}viser.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
