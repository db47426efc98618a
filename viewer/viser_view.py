"""The 3D twin in the browser with Viser, driven by a run folder's scene JSON alone.

    twin view RUN_DIR --viser [--host 127.0.0.1] [--port 8080]

Scene: a world grid and ground, the ego (integrated odometry) carrying the road surface
and lane lines as flat ribbons (dashes cut out of dashed lines) and the outlines of the
road markings (stop lines, crosswalks, arrows), one node per object track with its class
mesh from ``assets/meshes`` (stretched to the object's box, tinted by class), a label,
lamp cubes lit by brake / blinking indicator state; traffic lights with the lamp of their
state lit, signs with their value, velocity arrows, pedestrian skeletons. GUI:
play/pause, frame slider, playback speed, follow-ego camera, per-layer toggles, the
camera image, and an info panel for the object last clicked.

Updates are differential: each track keeps its scene nodes and gets only what changed
(pose, size, label text, lamp visibility); batched layers (lanes, markings, arrows,
skeletons) send one array each. The server binds 127.0.0.1 unless told otherwise; a port
outside 1..65535 or a host that does not resolve is an InputError, a busy port is
replaced by a free one (said on stderr), and :attr:`ViserTwin.url` is the address really
served.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from twin import palette
from twin.units import DEFAULT_UNITS, check_units, speed_text
from twin.vocab import MOTOR_VEHICLES, WARNING_EVENTS

from .run_folder import (FOLLOW_EYE, LABEL_LIFT, LAMP_SLOTS, MESH_FOR_CLASS, MESH_FOR_SIGN, EgoPose, MeshLibrary,
                         Odometry, RunFolder, bind_address, check_port, ego_lane_surface, fixture_placement,
                         lamp_offsets, lamp_size, lamps_lit, lane_strips, lead_label, light_label, marking_polygons,
                         mat_to_quat_xyzw, object_info, object_label, object_size, read_image, ribbon, road_surface,
                         server_port, posed, sign_label, skeleton_segments, url_host, velocity_arrow, yaw_quat_wxyz)

LAYERS = ("road & lanes", "objects", "labels", "velocity", "lamps", "traffic lights", "signs", "markings",
          "skeletons", "point clouds", "camera image")
LAYERS_OFF = ("point clouds",)  # heavy (every point, every frame): on demand
EGO_MESH_OFFSET = (-0.9, 0.0, 0.0)
LANE_WIDTH = 0.15  # m, painted line
EYE_FOV = math.radians(55.0)  # vertical field of view of the browser's eye


def _xyzw_to_wxyz(q) -> tuple[float, float, float, float]:
    return (q[3], q[0], q[1], q[2])


def _ego_apply(pose: EgoPose, p) -> np.ndarray:
    c, s = math.cos(pose.yaw), math.sin(pose.yaw)
    return np.array([pose.x + c * p[0] - s * p[1], pose.y + s * p[0] + c * p[1], p[2]])


def _ego_inverse(pose: EgoPose, p) -> np.ndarray:
    c, s = math.cos(pose.yaw), math.sin(pose.yaw)
    dx, dy = p[0] - pose.x, p[1] - pose.y
    return np.array([c * dx + s * dy, -s * dx + c * dy, p[2]])


def _close(a, b, tol: float = 1e-3) -> bool:
    return a is not None and b is not None and len(a) == len(b) and all(abs(x - y) <= tol for x, y in zip(a, b))


@dataclass
class _Node:
    """A scene node and the last values sent for it."""

    handle: object
    sent: dict = field(default_factory=dict)

    def set(self, name: str, value, tol: float = 1e-3) -> bool:
        old = self.sent.get(name)
        if isinstance(value, (tuple, list, np.ndarray)):
            value = tuple(float(v) for v in value)
            if _close(old, value, tol):
                return False
        elif old == value:
            return False
        setattr(self.handle, name, value)
        self.sent[name] = value
        return True


@dataclass
class _Track:
    key: str
    kind: str  # object class, "light" or "sign:KIND"
    frame: _Node
    body: _Node | None = None
    label: _Node | None = None
    lamps: dict[str, _Node] = field(default_factory=dict)
    variants: dict[str, _Node] = field(default_factory=dict)  # traffic-light meshes by state
    glow: _Node | None = None
    item: object = None  # the scene item shown now (for the info panel)


class ViserTwin:
    """A Viser server showing a run folder; :meth:`show` moves the scene to a frame."""

    def __init__(self, run: RunFolder | str | Path, *, host: str = "127.0.0.1", port: int = 8080,
                 frames_dir: str | None = None, meshes: MeshLibrary | None = None, verbose: bool = False,
                 camera_image: bool = True, units: str = DEFAULT_UNITS, live: bool = False) -> None:
        import viser

        self.units = check_units(units)  # of the speeds in labels and panels

        check_port(port)  # viser's server thread would die on it and leave the caller waiting
        ip = bind_address(host)  # likewise for a host that does not resolve
        self.run = run if isinstance(run, RunFolder) else RunFolder(run, frames_dir)
        self.frames = list(self.run)
        self._odometry = Odometry()
        self.poses = [self._odometry.step(f) for f in self.frames]
        self.meshes = meshes if meshes is not None else MeshLibrary()
        port = server_port(ip, port, "Viser port")  # a busy port: a free one, said so
        self.server = viser.ViserServer(host=ip, port=port, label="twin", verbose=verbose)
        self.scene = self.server.scene
        self._glb: dict[tuple, bytes] = {}
        self._tracks: dict[str, _Track] = {}
        self._visible_tracks: set[str] = set()
        self._batched: dict[str, _Node] = {}
        self.current = -1
        self.updates = 0  # scene messages queued (for the benchmark)
        self.selected: str | None = None
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._syncing = False
        try:
            self._build_scene()
            self._build_gui(camera_image, live)
            self.show(0)
        except BaseException:
            self.server.stop()
            raise
        self.server.on_client_connect(self._on_connect)

    # -- setup -----------------------------------------------------------------------
    @property
    def url(self) -> str:
        return f"http://{url_host(self.server.get_host())}:{self.server.get_port()}"

    def _glb_for(self, mesh_name: str, tint=None, signal: str | None = None) -> bytes | None:
        key = (mesh_name, tint, signal)
        if key not in self._glb:
            mesh = self.meshes.get(mesh_name)
            if mesh is None:
                self._glb[key] = None
            else:
                if tint is not None:
                    mesh = mesh.tinted(tint)
                if signal is not None:
                    mesh = mesh.signal(signal)
                self._glb[key] = mesh.to_glb()
        return self._glb[key]

    def _build_scene(self) -> None:
        sc = self.scene
        sc.set_up_direction("+z")
        # shadows cost a lot in software WebGL and add little to a road scene
        sc.configure_default_lights(enabled=True, cast_shadow=False)
        sc.add_grid("/ground", width=2000.0, height=2000.0, plane="xy", cell_size=5.0, section_size=25.0,
                    cell_color=(205, 210, 200), section_color=(170, 178, 165), plane_color=palette.GROUND,
                    plane_opacity=0.35, fade_distance=250.0, position=(0.0, 0.0, -0.02))
        self.ego = _Node(sc.add_frame("/ego", show_axes=False))
        glb = self._glb_for("car", tint=palette.EGO)
        if glb is not None:
            sc.add_glb("/ego/vehicle", glb, position=EGO_MESH_OFFSET)
        else:
            sc.add_box("/ego/vehicle", color=palette.EGO, dimensions=(4.5, 1.8, 1.5),
                       position=(EGO_MESH_OFFSET[0], 0.0, 0.75))
        self.groups = {name: _Node(sc.add_frame(f"/ego/{name}", show_axes=False))
                       for name in ("road", "lanes", "markings", "objects", "velocity", "skeletons", "lights", "signs",
                                    "points")}
        f0 = self.frames[0]
        T = np.asarray(f0.camera.T_ego_cam)
        k = f0.camera.intrinsics
        self.camera_node = sc.add_camera_frustum(
            "/ego/camera", fov=2 * math.atan2(k.height / 2, k.fy), aspect=k.width / k.height, scale=0.6,
            color=(40, 40, 40), position=T[:3, 3], wxyz=_xyzw_to_wxyz(mat_to_quat_xyzw(T[:3, :3])))
        ego0 = self.poses[0]
        self.server.initial_camera.position = tuple(_ego_apply(ego0, FOLLOW_EYE[0]))
        self.server.initial_camera.look_at = tuple(_ego_apply(ego0, FOLLOW_EYE[1]))
        self.server.initial_camera.fov = EYE_FOV

    def _build_gui(self, camera_image: bool, live: bool) -> None:
        gui = self.server.gui
        n = len(self.frames)
        self.banner = gui.add_markdown("")  # the frame's warnings, above everything
        with gui.add_folder("Playback"):
            self.play_button = gui.add_button("Play", icon=None)
            self.slider = gui.add_slider("Frame", min=0, max=max(0, n - 1), step=1, initial_value=0)
            self.speed = gui.add_slider("Speed", min=0.1, max=8.0, step=0.1, initial_value=1.0)
            self.loop = gui.add_checkbox("Loop", initial_value=True)
            self.follow = gui.add_checkbox("Follow ego", initial_value=True)
            # a live run (twin run --view viser): the newest frame is shown as it comes,
            # until the slider or Play takes over
            self.newest = gui.add_checkbox("Newest frame", initial_value=live, visible=live)
        with gui.add_folder("Layers", expand_by_default=False):
            self.layers = {name: gui.add_checkbox(name, initial_value=name not in LAYERS_OFF and
                                                  (name != "camera image" or camera_image)) for name in LAYERS}
        with gui.add_folder("Info"):
            self.info = gui.add_markdown("")
            self.picked = gui.add_markdown("*click an object for its details*")
        with gui.add_folder("Camera", expand_by_default=camera_image):
            k = self.frames[0].camera.intrinsics
            self.image = gui.add_image(np.zeros((max(1, k.height // 2), max(1, k.width // 2), 3), np.uint8),
                                       format="jpeg", jpeg_quality=80)

        @self.play_button.on_click
        def _(_event) -> None:
            self.newest.value = False
            self.set_playing(not self.playing)

        @self.slider.on_update
        def _(event) -> None:
            if event.client is not None and not self._syncing:  # moved in a browser, not by show()
                self.newest.value = False
                self.show(int(self.slider.value))

        for name, box in self.layers.items():
            box.on_update(lambda _e, name=name: self._apply_layer(name))
        self.playing = False

    def reset_cameras(self) -> None:
        """Put every client's eye at the follow-ego viewpoint of the current frame."""
        for client in self.server.get_clients().values():
            self._on_connect(client)

    def _on_connect(self, client) -> None:
        if self.current >= 0:
            pose = self.poses[self.current]
            with client.atomic():
                client.camera.position = tuple(_ego_apply(pose, FOLLOW_EYE[0]))
                client.camera.look_at = tuple(_ego_apply(pose, FOLLOW_EYE[1]))
                client.camera.fov = EYE_FOV

    # -- layers ------------------------------------------------------------------------
    def layer(self, name: str) -> bool:
        return bool(self.layers[name].value)

    def _apply_layer(self, name: str) -> None:
        with self._lock:
            on = self.layer(name)
            group = {"road & lanes": ("road", "lanes"), "objects": ("objects",), "velocity": ("velocity",),
                     "skeletons": ("skeletons",), "traffic lights": ("lights",), "signs": ("signs",),
                     "markings": ("markings",), "point clouds": ("points",)}.get(name, ())
            for g in group:
                self.groups[g].set("visible", on)
            if name == "labels":
                for t in self._tracks.values():
                    if t.label is not None:
                        t.label.set("visible", on)
            if name in ("lamps", "point clouds"):
                idx = self.current
                self.current = -1
                self.show(idx)
            if name == "camera image":
                self.image.visible = on
                if on:
                    self._update_image(self.frames[self.current])

    # -- playback --------------------------------------------------------------------
    def set_playing(self, playing: bool) -> None:
        self.playing = playing
        self.play_button.label = "Pause" if playing else "Play"
        if playing and (self._thread is None or not self._thread.is_alive()):
            self._stop.clear()
            self._thread = threading.Thread(target=self._play_loop, name="twin-viser-playback", daemon=True)
            self._thread.start()

    def _play_loop(self) -> None:
        n = len(self.frames)
        next_t = time.perf_counter()
        while not self._stop.is_set() and self.playing:
            i = self.current + 1
            if i >= n:
                if not self.loop.value:
                    self.set_playing(False)
                    break
                i = 0
            dt = self.frames[i].timestamp - self.frames[self.current].timestamp if 0 < i < n else 0.1
            if not 0 < dt < 5:
                dt = 0.1
            self.show(i)
            next_t += dt / max(0.05, float(self.speed.value))
            delay = next_t - time.perf_counter()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.perf_counter()

    def stop(self) -> None:
        self._stop.set()
        self.playing = False
        if self._thread is not None:
            self._thread.join(timeout=5)
        self.server.stop()

    # -- frames ------------------------------------------------------------------------
    def append(self, frame) -> None:
        """A frame made after the server started (a live run): on the slider, and shown
        while "Newest frame" is on."""
        with self._lock:
            self.frames.append(frame)
            self.poses.append(self._odometry.step(frame))
            self.slider.max = len(self.frames) - 1
            if self.newest.value:
                self.show(len(self.frames) - 1)

    def show(self, i: int) -> None:
        """Move the scene to frame ``i``, sending only what changed since the last one."""
        i = int(np.clip(i, 0, len(self.frames) - 1))
        with self._lock:
            if i == self.current:
                return
            prev = self.poses[self.current] if self.current >= 0 else None
            frame = self.frames[i]
            pose = self.poses[i]
            with self.server.atomic():
                self._set(self.ego, "position", pose.translation)
                self._set(self.ego, "wxyz", yaw_quat_wxyz(pose.yaw))
                self._camera(frame)
                self._lanes(frame, pose)
                self._markings(frame)
                seen: set[str] = set()
                self._objects(frame, seen)
                self._lights(frame, seen)
                self._signs(frame, seen)
                self._points(frame)
                for key in self._visible_tracks - seen:
                    self._set(self._tracks[key].frame, "visible", False)
                self._visible_tracks = seen
                self._info(i, frame)
                self._syncing = True
                try:
                    if int(self.slider.value) != i:
                        self.slider.value = i
                finally:
                    self._syncing = False
            if self.layer("camera image"):
                self._update_image(frame)
            if prev is not None and self.follow.value:
                self._follow(prev, pose)
            self.current = i

    def _set(self, node: _Node, name: str, value, tol: float = 1e-3) -> None:
        if node.set(name, value, tol):
            self.updates += 1

    def _camera(self, frame) -> None:
        T = np.asarray(frame.camera.T_ego_cam)
        node = self._batched.setdefault("camera", _Node(self.camera_node))
        self._set(node, "position", T[:3, 3])
        self._set(node, "wxyz", _xyzw_to_wxyz(mat_to_quat_xyzw(T[:3, :3])), 1e-5)

    def _update_image(self, frame) -> None:
        path = self.run.image_path(frame)
        if path is None:
            return
        import cv2

        img = read_image(path, cv2.IMREAD_REDUCED_COLOR_2)  # decoded pixels only: not an image, not shown
        if img is not None and img.size:
            self.image.image = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
            self.updates += 1

    def _follow(self, prev: EgoPose, pose: EgoPose) -> None:
        """Carry every client's eye along with the ego (keeping the user's own viewpoint)."""
        for client in self.server.get_clients().values():
            cam = client.camera
            try:
                p = _ego_apply(pose, _ego_inverse(prev, cam.position))
                t = _ego_apply(pose, _ego_inverse(prev, cam.look_at))
            except Exception:  # noqa: BLE001 - a client that has not reported its camera yet
                continue
            with client.atomic():
                cam.position = tuple(p)
                cam.look_at = tuple(t)

    def _mesh_batch(self, key: str, parent: str, strips_by_color: dict) -> None:
        """Flat ribbons of one colour as one mesh (created once, then its arrays updated)."""
        for color_name, strips in strips_by_color.items():
            name = f"{key}:{color_name}"
            if strips:
                vs, fs, base = [], [], 0
                for s in strips:
                    v, f = ribbon(s, LANE_WIDTH, z=0.03)
                    vs.append(v)
                    fs.append(f + base)
                    base += len(v)
                v, f = np.vstack(vs), np.vstack(fs)
            else:
                v, f = np.zeros((3, 3), np.float32), np.array([[0, 1, 2]], np.uint32)
            node = self._batched.get(name)
            if node is None:
                node = self._batched[name] = _Node(self.scene.add_mesh_simple(
                    f"/ego/{parent}/{color_name}", v, f, color=palette.lane_color(color_name), flat_shading=True,
                    side="double", cast_shadow=False, receive_shadow=False))
                node.sent["v"] = v
                self.updates += 1
                continue
            old = node.sent.get("v")
            if old is not None and old.shape == v.shape and np.allclose(old, v, atol=1e-3):
                continue
            with self.server.atomic():
                node.handle.vertices = v
                node.handle.faces = f
            node.sent["v"] = v
            self.updates += 2

    def _lanes(self, frame, pose: EgoPose) -> None:
        by_color: dict[str, list] = {"white": [], "yellow": [], "unknown": []}
        for lane in frame.lanes:
            by_color.setdefault(lane.color, []).extend(lane_strips(lane, pose.odometer))
        self._mesh_batch("lanes", "lanes", by_color)
        self._surface("road", "/ego/road/surface", road_surface(frame.lanes), palette.ROAD)
        self._surface("ego_lane", "/ego/road/ego_lane", ego_lane_surface(frame.lanes), palette.EGO_LANE)

    def _markings(self, frame) -> None:
        """Every marking's outline as line segments, a little above the road surface."""
        segs = [np.stack([p, np.roll(p, -1, axis=0)], axis=1) for m in frame.markings for p in marking_polygons(m)]
        points = np.concatenate(segs) + [0.0, 0.0, 0.02] if segs else np.zeros((0, 2, 3))
        self._batch_lines("markings", "lines", points.astype(np.float32), palette.MARKING)

    def _surface(self, key: str, path: str, mesh, colour) -> None:
        """A flat road mesh, its vertices sent only when they changed (an empty triangle
        where there is none this frame)."""
        v, f = mesh if mesh is not None else (np.zeros((3, 3), np.float32), np.array([[0, 1, 2]], np.uint32))
        node = self._batched.get(key)
        if node is None:
            self._batched[key] = _Node(self.scene.add_mesh_simple(
                path, v, f, color=colour, side="double", cast_shadow=False, receive_shadow=True), {"v": v})
            self.updates += 1
        elif not (node.sent["v"].shape == v.shape and np.allclose(node.sent["v"], v, atol=1e-3)):
            node.handle.vertices = v
            node.handle.faces = f
            node.sent["v"] = v
            self.updates += 2

    def _batch_lines(self, key: str, kind: str, points: np.ndarray, color) -> None:
        """Arrows or line segments ``(N, 2, 3)`` of a layer as one node."""
        node = self._batched.get(key)
        empty = len(points) == 0
        if empty:
            points = np.zeros((1, 2, 3), np.float32)
        if node is None:
            if kind == "arrows":
                h = self.scene.add_arrows(f"/ego/{key}/all", points, color, shaft_radius=0.07, head_radius=0.18,
                                          head_length=0.45)
            else:
                h = self.scene.add_line_segments(f"/ego/{key}/all", points, color, thickness=0.05)
            node = self._batched[key] = _Node(h, {"p": points})
            self.updates += 1
        elif not (node.sent["p"].shape == points.shape and np.allclose(node.sent["p"], points, atol=1e-3)):
            node.handle.points = points
            node.sent["p"] = points
            self.updates += 1
        self._set(node, "visible", not empty)

    def _track(self, key: str, kind: str) -> _Track:
        t = self._tracks.get(key)
        if t is not None and t.kind == kind:
            return t
        if t is not None:  # same key, other kind: start afresh
            t.frame.handle.remove()
        group = {"light": "lights"}.get(kind, "signs" if kind.startswith("sign:") else "objects")
        name = f"/ego/{group}/{key}"
        t = _Track(key, kind, _Node(self.scene.add_frame(name, show_axes=False)))
        self.updates += 1
        if kind == "light":
            for state in ("red", "yellow", "green", "off"):
                glb = self._glb_for("traffic_light", signal=state)
                if glb is not None:
                    t.variants[state] = _Node(self.scene.add_glb(f"{name}/{state}", glb, visible=False))
            t.glow = _Node(self.scene.add_icosphere(f"{name}/glow", radius=0.2, color=palette.LIGHT_COLORS["red"],
                                                    cast_shadow=False))
            if not t.variants:
                t.body = _Node(self.scene.add_box(f"{name}/body", dimensions=(0.32, 0.42, 1.1),
                                                  color=palette.LIGHT_COLORS["off"]))
        elif kind.startswith("sign:"):
            sign_kind = kind.split(":", 1)[1]
            glb = self._glb_for(MESH_FOR_SIGN[sign_kind]) if sign_kind in MESH_FOR_SIGN else None
            if glb is not None:
                t.body = _Node(self.scene.add_glb(f"{name}/body", glb))
            else:
                t.body = _Node(self.scene.add_box(f"{name}/body", dimensions=(0.06, 0.7, 0.7),
                                                  color=palette.sign_color(sign_kind)))
        else:
            mesh = MESH_FOR_CLASS.get(kind)
            glb = self._glb_for(mesh, tint=palette.class_color(kind)) if mesh else None
            if glb is not None:
                t.body = _Node(self.scene.add_glb(f"{name}/body", glb))
            else:
                t.body = _Node(self.scene.add_box(f"{name}/body", dimensions=(1.0, 1.0, 1.0),
                                                  color=palette.class_color(kind)))
            if kind in MOTOR_VEHICLES:
                s = lamp_size(kind)
                for slot in LAMP_SLOTS:
                    col = palette.BRAKE_LIT if slot.startswith("brake") else palette.INDICATOR_LIT
                    t.lamps[slot] = _Node(self.scene.add_box(f"{name}/lamp_{slot}", dimensions=(s, s, s), color=col,
                                                             visible=False, cast_shadow=False))
        if t.body is not None:
            t.body.handle.on_click(lambda _e, key=key: self._pick(key))
        for v in t.variants.values():
            v.handle.on_click(lambda _e, key=key: self._pick(key))
        t.label = _Node(self.scene.add_label(f"{name}/label", "", font_screen_scale=0.8, anchor="bottom-center",
                                             visible=self.layer("labels")))
        self._tracks[key] = t
        return t

    def _objects(self, frame, seen: set[str]) -> None:
        arrows, bones = [], []
        untracked: dict[str, int] = {}
        lamps_on = self.layer("lamps")
        for o in frame.objects:
            if o.keypoints:
                b = skeleton_segments(o.keypoints, "xyz")
                if len(b):
                    bones.append(b)
            if o.center is None:
                continue
            if o.track_id is not None:
                key = f"t{o.track_id}"
            else:
                k = untracked.get(o.cls, 0)
                untracked[o.cls] = k + 1
                key = f"{o.cls}_{k}"
            t = self._track(key, o.cls)
            t.item = o
            seen.add(key)
            mesh = MESH_FOR_CLASS.get(o.cls)
            nominal = self.meshes.nominal_size(mesh) if mesh else None
            L, W, H = object_size(o, nominal)
            self._set(t.frame, "visible", True)
            self._set(t.frame, "position", o.center)
            self._set(t.frame, "wxyz", yaw_quat_wxyz(o.yaw or 0.0), 1e-4)
            self._set(t.body, "visible", not posed(o))  # a known pose is drawn as its skeleton instead
            if nominal is not None and self._glb_for(mesh, tint=palette.class_color(o.cls)) is not None:
                self._set(t.body, "position", (0.0, 0.0, -H / 2))
                self._set(t.body, "scale", (L / nominal[0], W / nominal[1], H / nominal[2]), 1e-3)
            else:
                self._set(t.body, "scale", (L, W, H))
            self._set(t.label, "position", (0.0, 0.0, H / 2 + LABEL_LIFT))
            self._set(t.label, "text", object_label(o, self.units))
            if t.lamps:
                lit = lamps_lit(o, frame.timestamp)
                offs = lamp_offsets((L, W, H))
                for slot, node in t.lamps.items():
                    self._set(node, "visible", bool(lit[slot] and lamps_on))
                    if lit[slot]:
                        self._set(node, "position", offs[slot])
            a = velocity_arrow(o)
            if a is not None:
                arrows.append((a[0], a[0] + a[1]))
        self._batch_lines("velocity", "arrows", np.array(arrows, np.float32).reshape(-1, 2, 3), palette.VELOCITY)
        self._batch_lines("skeletons", "lines",
                          np.concatenate(bones).astype(np.float32) if bones else np.zeros((0, 2, 3), np.float32),
                          palette.SKELETON)

    def _lights(self, frame, seen: set[str]) -> None:
        for j, tl in enumerate(frame.traffic_lights):
            if tl.position is None:
                continue
            key = f"l{tl.track_id}" if tl.track_id is not None else f"light_{j}"
            t = self._track(key, "light")
            t.item = tl
            seen.add(key)
            self._set(t.frame, "visible", True)
            self._set(t.frame, "position", tl.position)
            place = fixture_placement("traffic_light", tl.position)
            lit_state = tl.state if tl.state in ("red", "yellow", "green") else "off"
            for state, node in t.variants.items():
                self._set(node, "visible", state == lit_state)
                if state == lit_state:
                    self._set(node, "position", np.subtract(place.translation, tl.position))
                    self._set(node, "scale", place.scale)
            dz = {"red": 0.37, "yellow": 0.0, "green": -0.37}.get(tl.state)
            self._set(t.glow, "visible", dz is not None)
            if dz is not None:
                self._set(t.glow, "position", (-0.2, 0.0, dz))
                self._set(t.glow, "color", palette.light_color(tl.state))
            self._set(t.label, "position", (0.0, 0.0, 0.9))
            self._set(t.label, "text", light_label(tl))

    def _signs(self, frame, seen: set[str]) -> None:
        for j, sg in enumerate(frame.signs):
            if sg.position is None:
                continue
            key = f"s{sg.track_id}" if sg.track_id is not None else f"sign_{j}"
            t = self._track(key, f"sign:{sg.kind}")
            t.item = sg
            seen.add(key)
            self._set(t.frame, "visible", True)
            self._set(t.frame, "position", sg.position)
            mesh = MESH_FOR_SIGN.get(sg.kind)
            if mesh and self._glb_for(mesh) is not None:
                place = fixture_placement(mesh, sg.position)
                self._set(t.body, "position", np.subtract(place.translation, sg.position))
                self._set(t.body, "scale", place.scale)
            self._set(t.label, "position", (0.0, 0.0, 0.55))
            self._set(t.label, "text", sign_label(sg))

    def _points(self, frame) -> None:
        """Point clouds of ``Frame.files`` (PLY), while their layer is on."""
        if not self.layer("point clouds"):
            return
        for name, xyz, rgb in self.run.point_clouds(frame):
            rgb = rgb if rgb is not None else np.full((len(xyz), 3), 200, np.uint8)
            key = f"points:{name}"
            node = self._batched.get(key)
            if node is None:
                self._batched[key] = _Node(self.scene.add_point_cloud(
                    f"/ego/points/{name.replace('/', '_')}", xyz, rgb, point_size=0.06, point_shape="rounded"))
            else:
                node.handle.points = xyz
                node.handle.colors = rgb
            self.updates += 1

    def _pick(self, key: str) -> None:
        self.selected = key
        self._show_pick()

    def _show_pick(self) -> None:
        t = self._tracks.get(self.selected) if self.selected else None
        if t is None or t.item is None or self.selected not in self._visible_tracks:
            return
        item = t.item
        if hasattr(item, "cls"):
            text = f"**{object_label(item, self.units)}**\n\n" + object_info(item, self.units)
        elif hasattr(item, "state"):
            text = f"**{light_label(item)}**\n\n- **position**: {item.position}\n- **arrow**: {item.arrow}"
        else:
            text = f"**{sign_label(item)}**\n\n- **position**: {item.position}\n- **text**: {item.text or '–'}"
        self.picked.content = text

    def _info(self, i: int, frame) -> None:
        events = "".join(f"\n- {e.kind}: {e.message}" for e in frame.events)
        self.banner.content = "  \n".join(f"**⚠ {e.message}**" for e in frame.events if e.kind in WARNING_EVENTS)
        self.info.content = (f"**frame {frame.index}** ({i + 1}/{len(self.frames)}) · t = {frame.timestamp:.2f} s  \n"
                             f"ego {speed_text(frame.ego.speed, self.units)} · {len(frame.objects)} objects · "
                             f"{len(frame.lanes)} lanes · "
                             f"{len(frame.traffic_lights)} lights · {len(frame.signs)} signs · "
                             f"{len(frame.markings)} markings  \n"
                             f"{lead_label(frame.lead, self.units)}{events}"
                             + (f"  \n*{self.run.timing_note}*" if self.run.timing_note else ""))
        if self.selected:
            self._show_pick()


class HeadlessClient:
    """A websocket client that reads everything a Viser server sends (benchmarks, tests):
    the server then really serialises and transmits each update."""

    def __init__(self, url: str) -> None:
        import viser
        from websockets.sync.client import connect

        self.ws = connect(url.replace("http://", "ws://"), subprotocols=[f"viser-v{viser.__version__}"],
                          max_size=None, open_timeout=20)
        self.messages = 0
        self.bytes = 0
        self._thread = threading.Thread(target=self._read, name="twin-viser-sink", daemon=True)
        self._thread.start()
        self.send_camera()

    def send_camera(self, position=(-10.0, 6.0, 8.0), look_at=(10.0, 0.0, 0.0), size=(1280, 720)) -> None:
        """Report a camera, as a browser does on connecting (viser counts a client from then)."""
        import msgspec
        from viser import _messages

        msg = _messages.ViewerCameraMessage(wxyz=(1.0, 0.0, 0.0, 0.0), position=tuple(position), fov=1.2, near=0.01,
                                            far=1000.0, image_height=size[1], image_width=size[0],
                                            look_at=tuple(look_at), up_direction=(0.0, 0.0, 1.0))
        self.ws.send(msgspec.msgpack.encode(msg.as_serializable_dict()))

    def _read(self) -> None:
        try:
            for msg in self.ws:
                self.messages += 1
                self.bytes += len(msg)
        except Exception:  # noqa: BLE001 - closed by either side
            pass

    def wait_quiet(self, quiet: float = 0.3, timeout: float = 30.0) -> None:
        """Wait until nothing has arrived for ``quiet`` seconds."""
        end = time.monotonic() + timeout
        last = (-1, time.monotonic())
        while time.monotonic() < end:
            time.sleep(0.05)
            if self.messages != last[0]:
                last = (self.messages, time.monotonic())
            elif time.monotonic() - last[1] >= quiet:
                return

    def close(self) -> None:
        try:
            self.ws.close()
        finally:
            self._thread.join(timeout=5)


def serve(run_dir: str | Path, *, host: str = "127.0.0.1", port: int = 8080, frames_dir: str | None = None,
          play: bool = False, units: str = DEFAULT_UNITS) -> None:
    """Serve a run folder until interrupted; speeds shown in ``units`` (:mod:`twin.units`)."""
    twin = ViserTwin(run_dir, host=host, port=port, frames_dir=frames_dir, verbose=False, units=units)
    print(f"twin viser: {len(twin.frames)} frames of {twin.run.root} at {twin.url}  (Ctrl-C to stop)", flush=True)
    if play:
        twin.set_playing(True)
    import signal
    import sys

    previous = signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # stop cleanly on SIGTERM too
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        twin.stop()
