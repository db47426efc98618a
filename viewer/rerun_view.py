"""The 3D twin as a Rerun recording, built from a run folder's scene JSON alone.

Entity tree (Z-up world = the ego frame of the first frame; timelines ``frame`` and
``time`` from the frames' index and timestamp)::

    world                                   ViewCoordinates RIGHT_HAND_Z_UP (static)
    world/ego_path                          the ego's integrated path (static)
    world/ego                               Transform3D per frame (odometry)
    world/ego/vehicle                       ego car mesh (static)
    world/ego/camera                        Transform3D = T_ego_cam
    world/ego/camera/image                  Pinhole (intrinsics) + EncodedImage (decoded, re-encoded)
    world/ego/camera/image/objects          Boxes2D of the objects' pixel boxes
    world/ego/camera/image/{traffic_lights,signs,skeletons}
    world/ego/road                          road surface between the outer lane lines
    world/ego/ego_lane                      the ego's lane (between ego_left and ego_right)
    world/ego/lanes                         LineStrips3D, lane colours, dashes cut out
    world/ego/markings                      LineStrips3D, outlines of the road paint (arrows labelled)
    world/ego/objects/CLASS                 Boxes3D (yaw; label: class, track id, speed)
    world/ego/objects/CLASS/labels          the labels, shown above the boxes
    world/ego/meshes/CLASS                  class mesh (static) + InstancePoses3D per frame
    world/ego/meshes/traffic_light_STATE    traffic-light mesh lit in STATE, + poses
    world/ego/meshes/sign_KIND              sign meshes, + poses
    world/ego/velocity                      Arrows3D of moving objects (where they are in 1 s)
    world/ego/lamps                         lit brake lamps / blinking indicators (cubes)
    world/ego/skeletons/K                   pedestrian K's 3D keypoints (the annotation context at
                                            world/ego draws the COCO bones between them)
    world/ego/points/NAME                   point clouds the stages left in ``Frame.files`` (PLY)
    world/ego/traffic_lights[/lamp]         housings coloured by state with labels, the lit lamp
    world/ego/signs                         sign plates with their value
    debug/STAGE/NAME                        per-stage debug images (decoded, re-encoded like the camera)
    events                                  TextLog of the frame's events
    plots/ego_speed                         Scalars (in the --units chosen, m/s by default)
    plots/lead_gap                          Scalars (the lead's distance, m)

Static assets (meshes, annotation, view coordinates) are logged once; per frame only
poses and the frame's own data. Entities that had data on the previous frame and have
none now get an empty batch, so nothing lingers.

Images are decoded and encoded again, never copied into the recording as file bytes, and
read only from inside the run folder (or the source folder, see
:class:`~.run_folder.RunFolder`): a file that is not an image is simply not shown.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict, deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from twin import palette
from twin.errors import InputError
from twin.io import temp_beside
from twin.units import DEFAULT_UNITS, check_units, to_units
from twin.vocab import COCO_KEYPOINTS, COCO_SKELETON, WARNING_EVENTS

from .run_folder import (FOLLOW_EYE, LABEL_LIFT, MESH_FOR_SIGN, MeshLibrary, Odometry, RunFolder, bind_address,
                         check_port, confident_keypoints, ego_lane_surface, fixture_placement, lamp_cubes, lamp_size,
                         lane_strips, light_label, marking_label, marking_polygons, mat_to_quat_xyzw, mesh_for,
                         object_label, object_placement, object_size, port_open, posed, read_image, road_surface,
                         server_port, sign_label, url_host, velocity_arrow, yaw_quat_xyzw)

APP_ID = "twin"
EGO_MESH_OFFSET = (-0.9, 0.0, 0.0)  # the ego car's centre behind the camera, m
LIGHT_HOUSING_HALF = (0.16, 0.21, 0.56)
LIGHT_LAMP_OFFSET = {"red": 0.37, "yellow": 0.0, "green": -0.37}  # above the housing centre, m
SIGN_HALF = (0.03, 0.36, 0.36)
IMAGE_FORMATS = ("jpeg", "keep", "none")  # JPEG, lossless PNG of the decoded pixels, no camera images
WEB_VIEWER_PORT = 9090
GRPC_PORT = 9876  # rerun's default; replaced by a free port when busy


def _rr():
    import rerun as rr

    return rr


@dataclass
class RecordingStats:
    path: Path
    frames: int
    seconds: float  # the whole write: static assets, frames, flush
    frame_seconds: float  # logging the frames alone (with their share of flushes)
    bytes: int

    @property
    def ms_per_frame(self) -> float:
        return 1e3 * self.frame_seconds / max(1, self.frames)

    @property
    def kib_per_frame(self) -> float:
        return self.bytes / 1024 / max(1, self.frames)


def encode_image(path: Path, image_format: str = "jpeg", quality: int = 85) -> tuple[bytes, str] | None:
    """Bytes and media type of an image for the recording, encoded from its decoded pixels
    (file bytes are never copied: metadata and trailing data stay out, and a file that is
    not an image gives None): JPEG at ``quality`` (``jpeg``; images deeper than 8 bits as
    PNG, lossless), PNG (``keep``: lossless, 16-bit depth kept), None for ``none``."""
    if image_format == "none":
        return None
    import cv2

    img = read_image(path)
    if img is None or img.size == 0:
        return None
    try:
        if image_format == "jpeg" and img.dtype == np.uint8:
            if img.ndim == 3 and img.shape[2] == 4:
                img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
            return (buf.tobytes(), "image/jpeg") if ok else None
        ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    except cv2.error:  # pixel types PNG cannot hold (float TIFF, ...)
        return None
    return (buf.tobytes(), "image/png") if ok else None


# --------------------------------------------------------------------------- blueprint --
def blueprint(debug_names: list[str] = (), *, play_state: str | None = None, panels: str = "collapsed",
              fps: float | None = None):
    """The 3D twin beside the camera view; debug images, events and the ego speed with
    the lead's gap in tabs below the camera. ``panels`` is the state of the side panels."""
    import rerun.blueprint as rrb

    # the view's origin is the ego, so the eye rides along with it (eye in ego coordinates)
    eye = rrb.EyeControls3D(position=FOLLOW_EYE[0], look_target=FOLLOW_EYE[1], eye_up=(0.0, 0.0, 1.0))
    twin3d = rrb.Spatial3DView(name="3D twin", origin="world/ego", eye_controls=eye,
                               background=(236, 239, 243),
                               contents=["+ /world/**", "- /world/ego/camera/image/objects",
                                         "- /world/ego/camera/image/traffic_lights",
                                         "- /world/ego/camera/image/signs",
                                         "- /world/ego/camera/image/skeletons/**"])
    camera = rrb.Spatial2DView(name="camera", origin="world/ego/camera/image",
                               contents=["$origin/**", "/world/ego/lanes", "/world/ego/markings",
                                         "/world/ego/objects/**", "/world/ego/traffic_lights", "/world/ego/signs"])
    below = [rrb.Spatial2DView(name=n, origin=f"debug/{n}") for n in debug_names]
    below += [rrb.TimeSeriesView(name="ego speed, lead gap", origin="plots"), rrb.TextLogView(name="events", origin="events")]
    right = rrb.Vertical(camera, rrb.Tabs(*below), row_shares=[3, 2])
    return rrb.Blueprint(
        rrb.Horizontal(twin3d, right, column_shares=[3, 2]),
        rrb.BlueprintPanel(state=panels), rrb.SelectionPanel(state=panels),
        rrb.TimePanel(state="collapsed" if panels != "expanded" else "expanded", timeline="frame",
                      play_state=play_state, fps=fps),
    )


# ------------------------------------------------------------------------------ logger --
class _Column:
    """Rows of one entity, sent with ``send_columns`` (far cheaper than a ``log`` per frame)."""

    def __init__(self, kind: str, fields: dict, empty: dict | None = None) -> None:
        self.kind = kind
        self.frames: list[int] = []
        self.times: list[float] = []
        self.data: dict[str, list] = {name: [] for name in fields}
        self.empty = empty or {name: ([] if isinstance(v, list) else np.zeros((0,) + np.shape(v)[1:], np.asarray(v).dtype))
                               for name, v in fields.items()}

    def add(self, frame: int, t: float, fields: dict | None) -> None:
        self.frames.append(frame)
        self.times.append(t)
        src = fields if fields is not None else self.empty
        for name, rows in self.data.items():
            rows.append(src.get(name, self.empty[name]))

    def send(self, rr, rec, entity: str) -> None:
        if not self.frames:
            return
        arch = getattr(rr, self.kind)
        columns = []
        for name, rows in self.data.items():
            lengths = [len(r) for r in rows]
            if isinstance(rows[0], list):
                flat = [x for r in rows for x in r]
            else:
                flat = np.concatenate(rows)
            columns.extend(arch.columns(**{name: flat}).partition(lengths))
        rec.send_columns(entity, indexes=[rr.TimeColumn("frame", sequence=self.frames),
                                          rr.TimeColumn("time", duration=self.times)], columns=columns)
        self.frames, self.times = [], []
        self.data = {name: [] for name in self.data}


class RecordingWriter:
    """Logs frames of a run folder into a Rerun recording stream.

    Batches (boxes, poses, lanes, ...) are buffered per entity and sent as columns every
    ``flush_every`` frames and at :meth:`finish`; the camera image, ego pose and other
    one-per-frame items are logged directly."""

    def __init__(self, rec, run: RunFolder, *, meshes: MeshLibrary | None = None,
                 image_format: str = "jpeg", jpeg_quality: int = 85, flush_every: int = 100,
                 units: str = DEFAULT_UNITS) -> None:
        if image_format not in IMAGE_FORMATS:
            raise ValueError(f"image_format must be one of {IMAGE_FORMATS}, got {image_format!r}")
        self.units = check_units(units)  # of the speeds in labels and the ego speed plot
        self.rr = _rr()
        self.rec = rec
        self.run = run
        self.meshes = meshes if meshes is not None else MeshLibrary()
        self.image_format = image_format
        self.jpeg_quality = jpeg_quality
        self.flush_every = flush_every
        self.odo = Odometry()
        self.path: list[tuple[float, float, float]] = []
        self._cols: dict[str, _Column] = {}
        self._live: set[str] = set()
        self._static_meshes: set[str] = set()
        self._camera_key = None
        self._pinhole_key = None
        self._now = (0, 0.0)
        self._events: set[tuple] = set()  # (kind, track id) of the last frame's events
        self.frames = 0

    # static ---------------------------------------------------------------------------
    def log_static(self) -> None:
        rr = self.rr
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.rec.log("world/ego", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        # a pedestrian's joints are keypoints of the class "person": Rerun draws the bones
        self.rec.log("world/ego", rr.AnnotationContext([rr.ClassDescription(
            info=rr.AnnotationInfo(id=0, label="person", color=palette.SKELETON),
            keypoint_annotations=[rr.AnnotationInfo(id=i, label=n) for i, n in enumerate(COCO_KEYPOINTS)],
            keypoint_connections=list(COCO_SKELETON))]), static=True)
        if self.run.timing_note:  # beside the events, for the whole recording
            self.rec.log("events/timing", rr.TextLog(self.run.timing_note, level="WARN"), static=True)
        ego = self.meshes.get("car")
        if ego is not None:
            self.rec.log("world/ego/vehicle", rr.Transform3D(translation=EGO_MESH_OFFSET), static=True)
            self._log_mesh("world/ego/vehicle", ego.tinted(palette.EGO))
        else:
            self.rec.log("world/ego/vehicle", rr.Boxes3D(centers=[EGO_MESH_OFFSET[:2] + (0.75,)],
                                                         half_sizes=[(2.25, 0.9, 0.75)], colors=[palette.EGO],
                                                         fill_mode="solid"), static=True)

    def _log_mesh(self, entity: str, mesh) -> None:
        rr = self.rr
        self.rec.log(entity, rr.Mesh3D(vertex_positions=mesh.vertices, triangle_indices=mesh.faces,
                                       vertex_normals=mesh.normals, vertex_colors=mesh.colors), static=True)
        self._static_meshes.add(entity)

    def _mesh_entity(self, entity: str, mesh_name: str, variant=None) -> bool:
        """Log the class mesh at ``entity`` once; False when no mesh is available."""
        if entity in self._static_meshes:
            return True
        mesh = self.meshes.get(mesh_name)
        if mesh is None:
            return False
        self._log_mesh(entity, variant(mesh) if variant else mesh)
        return True

    # rows -----------------------------------------------------------------------------
    def _row(self, entity: str, kind: str, style: dict | None = None, empty: dict | None = None, **fields) -> None:
        """One frame of an entity's batch: ``fields`` are per-instance components, ``style``
        components are logged once, statically, when the entity first appears."""
        col = self._cols.get(entity)
        if col is None:
            col = self._cols[entity] = _Column(kind, fields, empty)
            if style:
                self.rec.log(entity, getattr(self.rr, kind).from_fields(**style), static=True)
        col.add(*self._now, fields)
        self._live.add(entity)

    def _end_frame(self) -> None:
        for entity, col in self._cols.items():  # entities with data before and none now
            if entity not in self._live:
                col.add(*self._now, None)
        self._live = set()
        if self.flush_every and self.frames % self.flush_every == 0:
            self.flush()

    def flush(self) -> None:
        for entity, col in self._cols.items():
            col.send(self.rr, self.rec, entity)

    def _poses(self, entity: str, placements) -> None:
        f32 = np.float32
        # no instance at all: one pose with zero scale hides the static mesh
        empty = {"translations": np.array([[0.0, 0.0, -100.0]], f32), "scales": np.zeros((1, 3), f32),
                 "quaternions": np.array([[0.0, 0.0, 0.0, 1.0]], f32)}
        fields = empty if not placements else {
            "translations": np.array([p.translation for p in placements], f32),
            "quaternions": np.array([yaw_quat_xyzw(p.yaw) for p in placements], f32),
            "scales": np.array([p.scale for p in placements], f32)}
        self._row(entity, "InstancePoses3D", empty=empty, **fields)

    # per frame ------------------------------------------------------------------------
    def log_frame(self, frame) -> None:
        rr = self.rr
        rec = self.rec
        self._now = (frame.index, frame.timestamp)
        rec.set_time("frame", sequence=frame.index)
        rec.set_time("time", duration=frame.timestamp)
        pose = self.odo.step(frame)
        self.path.append(pose.translation)
        rec.log("world/ego", rr.Transform3D(translation=pose.translation,
                                            quaternion=rr.Quaternion(xyzw=yaw_quat_xyzw(pose.yaw))))
        if frame.ego.speed is not None:
            rec.log("plots/ego_speed", rr.Scalars(to_units(frame.ego.speed, self.units)))
        if frame.lead is not None:
            rec.log("plots/lead_gap", rr.Scalars(frame.lead.distance))
        self._camera(frame)
        self._lanes(frame, pose.odometer)
        self._markings(frame)
        self._objects(frame)
        self._traffic_lights(frame)
        self._signs(frame)
        self._debug(frame)
        self._points(frame)
        now = set()
        for ev in frame.events:  # logged when it starts, so the log reads as a timeline of events
            key = (ev.kind, ev.track_id)
            now.add(key)
            if key not in self._events:
                level = "WARN" if ev.kind in WARNING_EVENTS else "INFO"
                rec.log("events", rr.TextLog(f"{ev.kind}: {ev.message}", level=level))
        self._events = now
        self.frames += 1
        self._end_frame()

    def _camera(self, frame) -> None:
        rr = self.rr
        cam = frame.camera
        T = np.asarray(cam.T_ego_cam, dtype=np.float64)
        key = tuple(np.round(T, 9).ravel())
        if key != self._camera_key:
            self.rec.log("world/ego/camera", rr.Transform3D(
                translation=T[:3, 3], quaternion=rr.Quaternion(xyzw=mat_to_quat_xyzw(T[:3, :3]))))
            self._camera_key = key
        k = cam.intrinsics
        pkey = (k.fx, k.fy, k.cx, k.cy, k.width, k.height)
        if pkey != self._pinhole_key:
            self.rec.log("world/ego/camera/image", rr.Pinhole(
                image_from_camera=[[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1]], resolution=[k.width, k.height],
                camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=1.0))
            self._pinhole_key = pkey
        path = self.run.image_path(frame)
        if path is not None:
            enc = encode_image(path, self.image_format, self.jpeg_quality)
            if enc is not None:
                self.rec.log("world/ego/camera/image", rr.EncodedImage(contents=enc[0], media_type=enc[1]))

    def _lanes(self, frame, odometer: float) -> None:
        strips, cols = [], []
        for lane in frame.lanes:
            c = palette.lane_color(lane.color)
            for s in lane_strips(lane, odometer):
                strips.append((s + [0.0, 0.0, 0.03]).astype(np.float32))
                cols.append(c)
        if strips:
            self._row("world/ego/lanes", "LineStrips3D", style={"radii": [0.07]},
                      strips=strips, colors=np.array(cols, np.uint8))
        for path, mesh, colour in (("world/ego/road", road_surface(frame.lanes), palette.ROAD),
                                   ("world/ego/ego_lane", ego_lane_surface(frame.lanes), palette.EGO_LANE)):
            if mesh is not None:
                self._row(path, "Mesh3D", style={"albedo_factor": palette.rgba(colour)},
                          vertex_positions=mesh[0], triangle_indices=mesh[1])

    def _markings(self, frame) -> None:
        strips, labels = [], []
        for m in frame.markings:
            for k, p in enumerate(marking_polygons(m)):
                strips.append((np.vstack([p, p[:1]]) + [0.0, 0.0, 0.02]).astype(np.float32))  # closed, on the road
                labels.append(marking_label(m) if k == 0 else "")  # one label a marking; empty ones are not drawn
        if strips:
            # labels shown however many strips: a crosswalk alone has several bars
            self._row("world/ego/markings", "LineStrips3D",
                      style={"radii": [0.04], "colors": [palette.MARKING], "show_labels": True},
                      strips=strips, labels=labels)

    def _objects(self, frame) -> None:
        f32 = np.float32
        by_cls: dict[str, list] = defaultdict(list)
        for o in frame.objects:
            by_cls[o.cls].append(o)
        lamps, lamp_cols, lamp_half, lamp_rot = [], [], [], []
        arrow_o, arrow_v = [], []
        posed_people = []
        box2d, box2d_cols, box2d_labels = [], [], []
        for cls, objs in sorted(by_cls.items()):
            base = f"world/ego/objects/{cls}"
            color = palette.class_color(cls)
            mesh_name = mesh_for(objs[0])
            nominal = self.meshes.nominal_size(mesh_name) if mesh_name else None
            has_mesh = mesh_name is not None and self._mesh_entity(
                f"world/ego/meshes/{cls}", mesh_name, lambda m, c=color: m.tinted(c))
            in3d = [o for o in objs if o.center is not None]
            labels = [object_label(o, self.units) for o in objs]
            if in3d:
                centers = np.array([o.center for o in in3d], f32)
                sizes = np.array([object_size(o, nominal) for o in in3d], f32)
                lab = [object_label(o, self.units) for o in in3d]
                self._row(base, "Boxes3D",
                          # the labels are drawn above the boxes (below), not over the meshes
                          style={"colors": [color], "show_labels": False, "radii": [0.025],
                                 "fill_mode": "majorwireframe" if has_mesh else "solid"},
                          centers=centers, half_sizes=sizes / 2,
                          quaternions=np.array([yaw_quat_xyzw(o.yaw or 0.0) for o in in3d], f32), labels=lab)
                tops = centers + np.column_stack([np.zeros((len(in3d), 2), f32), sizes[:, 2:] / 2 + LABEL_LIFT])
                self._row(f"{base}/labels", "Points3D", style={"colors": [color], "radii": [0.02], "show_labels": True},
                          positions=tops, labels=lab)
                if has_mesh:
                    # a person whose pose is known is drawn as its skeleton instead
                    self._poses(f"world/ego/meshes/{cls}", [object_placement(o, nominal) for o in in3d
                                                            if not posed(o)])
                for o in in3d:
                    arrow = velocity_arrow(o)
                    if arrow is not None:
                        arrow_o.append(arrow[0])
                        arrow_v.append(arrow[1])
                    for c, col in lamp_cubes(o, frame.timestamp, nominal):
                        lamps.append(c)
                        lamp_cols.append(col)
                        lamp_half.append(lamp_size(o.cls) / 2)
                        lamp_rot.append(yaw_quat_xyzw(o.yaw or 0.0))
            for o, label in zip(objs, labels):
                if o.box is not None:
                    box2d.append((o.box.x1, o.box.y1, o.box.x2 - o.box.x1, o.box.y2 - o.box.y1))
                    box2d_cols.append(color)
                    box2d_labels.append(label)
                if o.keypoints:
                    posed_people.append(o)
        if arrow_o:
            self._row("world/ego/velocity", "Arrows3D", style={"colors": [palette.VELOCITY], "radii": [0.07]},
                      origins=np.array(arrow_o, f32), vectors=np.array(arrow_v, f32))
        if lamps:
            half = np.repeat(np.array(lamp_half, f32)[:, None], 3, axis=1)
            self._row("world/ego/lamps", "Boxes3D", style={"fill_mode": "solid"},
                      centers=np.array(lamps, f32), half_sizes=half, quaternions=np.array(lamp_rot, f32),
                      colors=np.array(lamp_cols, np.uint8))
        if box2d:
            b = np.array(box2d, f32)
            self._row("world/ego/camera/image/objects", "Boxes2D", style={"radii": [1.5], "show_labels": False},
                      half_sizes=b[:, 2:] / 2, centers=b[:, :2] + b[:, 2:] / 2,
                      colors=np.array(box2d_cols, np.uint8), labels=box2d_labels)
        for k, o in enumerate(posed_people):  # one entity a person: keypoints connect within an entity
            for entity, kind, space, radius in ((f"world/ego/skeletons/{k}", "Points3D", "xyz", 0.05),
                                                (f"world/ego/camera/image/skeletons/{k}", "Points2D", "uv", 2.5)):
                sure = confident_keypoints(o.keypoints, space)
                if sure:
                    self._row(entity, kind, style={"radii": [radius], "show_labels": False},
                              positions=np.array(list(sure.values()), f32),
                              keypoint_ids=np.array(list(sure), np.uint16), class_ids=np.zeros(len(sure), np.uint16))

    def _boxes2d(self, entity: str, items, color_of, label_of) -> None:
        boxed = [it for it in items if it.box is not None]
        if boxed:
            b = np.array([(it.box.x1, it.box.y1, it.box.x2, it.box.y2) for it in boxed], np.float32)
            self._row(entity, "Boxes2D", style={"radii": [1.5], "show_labels": False},
                      half_sizes=(b[:, 2:] - b[:, :2]) / 2, centers=(b[:, 2:] + b[:, :2]) / 2,
                      colors=np.array([color_of(it) for it in boxed], np.uint8),
                      labels=[label_of(it) for it in boxed])

    def _traffic_lights(self, frame) -> None:
        f32 = np.float32
        lights = [tl for tl in frame.traffic_lights if tl.position is not None]
        if lights:
            self._row("world/ego/traffic_lights", "Boxes3D",
                      style={"show_labels": True, "fill_mode": "majorwireframe", "radii": [0.02]},
                      centers=np.array([tl.position for tl in lights], f32),
                      half_sizes=np.array([LIGHT_HOUSING_HALF] * len(lights), f32),
                      colors=np.array([palette.light_color(tl.state) for tl in lights], np.uint8),
                      labels=[light_label(tl) for tl in lights])
            lit = [tl for tl in lights if tl.state in LIGHT_LAMP_OFFSET]
            if lit:
                self._row("world/ego/traffic_lights/lamp", "Ellipsoids3D", style={"fill_mode": "solid"},
                          centers=np.array([np.add(tl.position, (-0.2, 0.0, LIGHT_LAMP_OFFSET[tl.state]))
                                            for tl in lit], f32),
                          half_sizes=np.array([(0.14, 0.22, 0.22)] * len(lit), f32),
                          colors=np.array([palette.light_color(tl.state) for tl in lit], np.uint8))
            by_state = defaultdict(list)
            for tl in lights:
                by_state[tl.state].append(tl)
            for state, group in by_state.items():
                entity = f"world/ego/meshes/traffic_light_{state}"
                if self._mesh_entity(entity, "traffic_light", lambda m, s=state: m.signal(s)):
                    self._poses(entity, [fixture_placement("traffic_light", tl.position) for tl in group])
        self._boxes2d("world/ego/camera/image/traffic_lights", frame.traffic_lights,
                      lambda t: palette.light_color(t.state), light_label)

    def _signs(self, frame) -> None:
        f32 = np.float32
        signs = [s for s in frame.signs if s.position is not None]
        if signs:
            self._row("world/ego/signs", "Boxes3D",
                      style={"show_labels": True, "fill_mode": "majorwireframe", "radii": [0.02]},
                      centers=np.array([s.position for s in signs], f32),
                      half_sizes=np.array([SIGN_HALF] * len(signs), f32),
                      colors=np.array([palette.sign_color(s.kind) for s in signs], np.uint8),
                      labels=[sign_label(s) for s in signs])
            by_kind = defaultdict(list)
            for s in signs:
                by_kind[s.kind].append(s)
            for kind, group in by_kind.items():
                mesh = MESH_FOR_SIGN.get(kind)
                entity = f"world/ego/meshes/sign_{kind}"
                if mesh and self._mesh_entity(entity, mesh):
                    self._poses(entity, [fixture_placement(mesh, s.position) for s in group])
        self._boxes2d("world/ego/camera/image/signs", frame.signs, lambda s: palette.sign_color(s.kind), sign_label)

    def _points(self, frame) -> None:
        for name, xyz, rgb in self.run.point_clouds(frame):
            fields = {"positions": xyz}
            if rgb is not None:
                fields["colors"] = rgb
            self._row(f"world/ego/points/{name}", "Points3D", style={"radii": [0.04]}, **fields)

    def _debug(self, frame) -> None:
        rr = self.rr
        for name, path in self.run.debug_paths(frame).items():
            enc = encode_image(path, self.image_format)  # JPEG by default: a debug run's recording stays a few MB a frame
            if enc is not None:
                self.rec.log(f"debug/{name}", rr.EncodedImage(contents=enc[0], media_type=enc[1]))

    def finish(self) -> None:
        self.flush()
        if len(self.path) >= 2:
            self.rec.log("world/ego_path", self.rr.LineStrips3D([self.path], colors=[palette.EGO_PATH], radii=0.05),
                         static=True)


def debug_names(run: RunFolder, sample: int = 5) -> list[str]:
    """Debug image names in the first frames (for the blueprint's tabs)."""
    names: list[str] = []
    for i in range(min(sample, len(run))):
        for n in run[i].debug:
            if n not in names:
                names.append(n)
    return names


def record_run(run_dir: str | Path, out_rrd: str | Path, *, frames_dir: str | None = None,
               image_format: str = "jpeg", limit: int | None = None, play_state: str | None = None,
               panels: str = "collapsed", recording_id: str | None = None,
               units: str = DEFAULT_UNITS) -> RecordingStats:
    """Write a run folder as a ``.rrd`` recording with its blueprint; returns sizes and times.
    Speeds are shown in ``units`` (:mod:`twin.units`; the scene keeps m/s).
    The file is written under a fresh temporary name beside ``out_rrd`` and renamed into
    place; an output that cannot be written is an InputError."""
    rr = _rr()
    run = RunFolder(run_dir, frames_dir)
    out = Path(out_rrd)
    tmp = temp_beside(out, "the recording")
    done = False
    t0 = time.perf_counter()
    try:
        rec = rr.RecordingStream(APP_ID, recording_id=recording_id or f"twin-{run.name}", send_properties=False)
        rec.save(tmp, default_blueprint=blueprint(debug_names(run), play_state=play_state, panels=panels,
                                                  fps=run.frame_rate()))
        w = RecordingWriter(rec, run, image_format=image_format, units=units)
        w.log_static()
        n = len(run) if limit is None else min(limit, len(run))
        t1 = time.perf_counter()
        for i, frame in enumerate(run.frames()):
            if i >= n:
                break
            w.log_frame(frame)
        w.finish()
        t_frames = time.perf_counter() - t1
        rec.flush()
        rec.disconnect()
        del rec
        try:
            os.replace(tmp, out)
        except OSError as e:
            raise InputError(f"cannot write the recording {out}: {e.strerror or e}") from None
        done = True
    finally:
        if not done:
            tmp.unlink(missing_ok=True)
    seconds = time.perf_counter() - t0
    return RecordingStats(out, w.frames, seconds, t_frames, out.stat().st_size)


def write_recording(run_dir: str | Path, out_rrd: str | Path | None = None, **kwargs) -> Path:
    """Write ``run_dir`` as a Rerun recording (default ``RUN_DIR/twin.rrd``); returns its path.
    Keyword arguments as for :func:`record_run`."""
    out = Path(out_rrd) if out_rrd is not None else Path(run_dir) / "twin.rrd"
    return record_run(run_dir, out, **kwargs).path


def open_commands(rrd: str | Path, run_dir: str | Path | None = None) -> list[str]:
    """The commands that open a recording natively, in the browser, and the run in Viser."""
    lines = [f"rerun {rrd}", f"rerun --serve-web {rrd}"]
    if run_dir is not None:
        lines.append(f"twin view {run_dir} --viser")
    return lines


def rerun_command() -> list[str]:
    """The rerun viewer binary of the installed wheel (not a wrapper script, so that
    stopping the process stops the server)."""
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin:
        exe = Path(spec.origin).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
        if exe.is_file():
            return [str(exe)]
    exe = shutil.which("rerun")
    return [exe] if exe else [sys.executable, "-m", "rerun"]


def web_viewer_url(host: str, web_port: int, grpc_port: int) -> str:
    """The address that opens the web viewer on the recording of ``rerun --serve-web``."""
    from urllib.parse import quote

    h = url_host(host)
    return f"http://{h}:{web_port}/?url={quote(f'rerun+http://{h}:{grpc_port}/proxy', safe='')}"


_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_LOG_PREFIX = re.compile(r"^\S+Z\s+(?:INFO|WARN|ERROR|DEBUG)\s+\S+:\s*")


class _Output(threading.Thread):
    """Reads a child's output: keeps the last lines (for an error message) and, once
    ``echo`` is set, passes new lines on to stderr."""

    def __init__(self, stream) -> None:
        super().__init__(name="twin-rerun-output", daemon=True)
        self.stream = stream
        self.lines: deque[str] = deque(maxlen=20)
        self.echo = False

    def run(self) -> None:
        for raw in iter(self.stream.readline, b""):
            line = _ANSI.sub("", raw.decode(errors="replace")).rstrip()
            if line:
                self.lines.append(line)
                if self.echo:
                    print(line, file=sys.stderr, flush=True)

    def last(self) -> str:
        for line in reversed(self.lines):
            if not line.startswith("For more information"):
                return _LOG_PREFIX.sub("", line)
        return "no output"


def start_web_viewer(rrd: str | Path | None, *, host: str = "127.0.0.1", web_port: int = WEB_VIEWER_PORT,
                     grpc_port: int = GRPC_PORT, timeout: float = 60.0) -> subprocess.Popen:
    """Start ``rerun --serve-web`` on a recording, or (``rrd`` None) as the server a
    logging SDK streams to (``host`` an IP address), and return once both its ports
    listen; InputError (one line, the viewer stopped) if it ends first or does not come
    up within ``timeout`` s. A streaming server runs in a session of its own: Ctrl-C
    reaches only twin, which sends the last data before it stops the server."""
    cmd = rerun_command() + ["--serve-web", *([str(rrd)] if rrd is not None else []), "--bind", host,
                             "--web-viewer-port", str(web_port), "--port", str(grpc_port)]
    try:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                start_new_session=rrd is None)
    except OSError as e:
        raise InputError(f"cannot start the Rerun viewer {cmd[0]}: {e.strerror or e}") from None
    out = _Output(proc.stdout)
    out.start()
    end = time.monotonic() + timeout
    try:
        while True:
            if proc.poll() is not None:
                out.join(2)
                error = _PortTaken if any("in use" in line for line in out.lines) else InputError
                raise error(f"the Rerun web viewer did not start (exit status {proc.returncode}): {out.last()}")
            if port_open(grpc_port, host) and port_open(web_port, host):
                out.echo = True
                return proc
            if time.monotonic() > end:
                raise InputError(f"the Rerun web viewer did not listen on {url_host(host)}:{web_port} "
                                 f"within {timeout:.0f} s")
            time.sleep(0.1)
    except BaseException:
        stop_viewer(proc)
        raise


class _PortTaken(InputError):
    """Another server took a port between its check and the viewer's start."""


def stop_viewer(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def wait_web_viewer(proc: subprocess.Popen) -> subprocess.Popen:
    """Serve until the viewer ends, Ctrl-C or SIGTERM (which stop the viewer)."""
    import signal

    previous = signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # stop the server on SIGTERM too
    try:
        proc.wait()
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        stop_viewer(proc)
    return proc


def serve_web(rrd: str | Path, *, host: str = "127.0.0.1", web_port: int = WEB_VIEWER_PORT,
              grpc_port: int = GRPC_PORT, wait: bool = True) -> subprocess.Popen:
    """Serve a recording with the web viewer of the rerun wheel (``rerun --serve-web``) on
    ``host`` (a name or an address) and the given ports, or free ones where they are busy
    (said on stderr); with ``wait``, until interrupted. The process carries the ports used
    (``proc.ports``: web, gRPC) and the viewer's address (``proc.url``)."""
    check_port(web_port, "web viewer port")
    check_port(grpc_port, "Rerun gRPC port")
    ip = bind_address(host)
    proc = start_on_free_ports(rrd, ip, web_port, grpc_port)
    return wait_web_viewer(proc) if wait else proc


def start_on_free_ports(rrd: str | Path | None, ip: str, web_port: int, grpc_port: int = GRPC_PORT,
                         tries: int = 3) -> subprocess.Popen:
    """:func:`start_web_viewer` on ``web_port`` and ``grpc_port``, or free ones where
    they are busy (said on stderr), again when another server takes one meanwhile. The
    process carries ``ports`` (web, gRPC) and ``url``."""
    for attempt in range(tries):
        web = server_port(ip, web_port, "web viewer port")
        grpc = server_port(ip, grpc_port, "Rerun gRPC port", avoid=(web,))
        try:
            proc = start_web_viewer(rrd, host=ip, web_port=web, grpc_port=grpc)
        except _PortTaken:
            if attempt == tries - 1:
                raise
            continue
        proc.ports = (web, grpc)
        proc.url = web_viewer_url(ip, web, grpc)
        return proc
    raise AssertionError("unreachable")


def has_display() -> bool:
    return sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def write_recording_and_print(run_dir: str | Path, out_rrd: str | Path, **kwargs) -> Path:
    """Write the recording and print where it is and the commands that open it (the end
    of ``twin demo``)."""
    stats = record_run(run_dir, out_rrd, **kwargs)
    print(f"recording: {stats.path} ({stats.frames} frames, {stats.bytes / 2**20:.1f} MiB)")
    print("open it with:")
    for line in open_commands(stats.path, run_dir):
        print(f"  {line}")
    return stats.path


def _writable(folder: Path) -> bool:
    """Whether a file can be created in ``folder`` (tried: permission bits do not tell for
    root, nor for read-only mounts)."""
    try:
        fd, name = tempfile.mkstemp(dir=folder, prefix=".twin-write-test.", suffix=".tmp")
    except OSError:
        return False
    os.close(fd)
    Path(name).unlink(missing_ok=True)
    return True


def view(run_dir: str | Path, *, save: str | Path | None = None, serve: bool = False, host: str = "127.0.0.1",
         port: int | None = None, frames_dir: str | None = None, image_format: str = "jpeg",
         units: str = DEFAULT_UNITS) -> int:
    """``twin view RUN_DIR --rerun``: write the recording (``--save FILE`` or RUN_DIR/twin.rrd;
    a temporary folder when RUN_DIR is read-only), then serve it to the browser (``--serve``),
    open the native viewer (with a display), or print the commands that open it."""
    if serve:  # bad addresses fail before the recording is written
        check_port(port)
        ip = bind_address(host)
    run_dir = Path(run_dir)
    tmp_dir = None
    if save:
        out = Path(save)
    else:
        out = run_dir / "twin.rrd"
        if run_dir.is_dir() and not _writable(run_dir):
            tmp_dir = Path(tempfile.mkdtemp(prefix="twin-view-"))
            out = tmp_dir / "twin.rrd"
            print(f"{run_dir} is read-only: writing the recording to {out}", flush=True)
    try:
        stats = record_run(run_dir, out, frames_dir=frames_dir, image_format=image_format, units=units)
        print(f"wrote {out}: {stats.frames} frames, {stats.bytes / 2**20:.1f} MiB "
              f"({stats.kib_per_frame:.1f} KiB/frame), {stats.ms_per_frame:.1f} ms/frame", flush=True)
        if serve:
            proc = start_on_free_ports(out, ip, port if port is not None else WEB_VIEWER_PORT)
            print(f"serving the Rerun web viewer at {proc.url}  (Ctrl-C to stop)", flush=True)
            proc = wait_web_viewer(proc)
            return 0 if proc.returncode in (0, None, -15) else proc.returncode
        if save is None and has_display():
            return subprocess.call(rerun_command() + [str(out)])
        print("open it with:")
        for line in open_commands(out, run_dir):
            print(f"  {line}")
        tmp_dir = None  # the commands name it: keep it
        return 0
    finally:
        if tmp_dir is not None:
            shutil.rmtree(tmp_dir, ignore_errors=True)
