"""MCAP with Foxglove schemas (protobuf), which Foxglove and Lichtblick open as a 3D scene
with the camera view beside it. Written with ``foxglove-sdk`` (the ``export`` extra).

Topics, one message per frame each unless said:

- ``/scene/objects``, ``/scene/lanes``, ``/scene/signs``, ``/scene/traffic_lights``
  (``foxglove.SceneUpdate`` in frame ``ego``): each update first deletes the topic's
  entities and then adds the frame's: objects as cubes with a label, lanes as line
  strips in their colour, signs and lights as small cubes with their text. Entity ids
  are the track ids (``object/7``), so Foxglove follows a track.
- ``/tf`` (``foxglove.FrameTransform``, parent -> child): ``ego`` -> ``camera`` (the
  scene's ``T_ego_cam``) every frame, and ``world`` -> ``ego`` on each
  frame whose ego speed is known (the viewers' odometry: speed and yaw rate integrated
  from the first frame, whose ego frame is ``world``); a run without ego motion has none.
- ``/camera/image`` (``foxglove.CompressedImage``, JPEG, frame ``camera``): the frame's
  camera image where it names one that exists (decoded and re-encoded, never copied).
- ``/camera/calibration`` (``foxglove.CameraCalibration``): the pinhole intrinsics and
  OpenCV (plumb_bob) distortion of the frame's camera.

Convention: the scene's frames (ego: x forward, y left, z up; camera: OpenCV), metres,
radians; message times are the scene's frame times (s since the first frame) counted
from the Unix epoch, so Foxglove shows them in January 1970.
"""

from __future__ import annotations

import math
from typing import BinaryIO, Iterable

import cv2
import numpy as np

from twin import palette
from twin.errors import InputError
from twin.export import EXTRA
from twin.schema import Frame
from twin.viewer.run_folder import (Odometry, mat_to_quat_xyzw, object_label, object_size, read_image, sign_label,
                                    light_label, yaw_quat_xyzw)


TOPICS = ("/scene/objects", "/scene/lanes", "/scene/signs", "/scene/traffic_lights", "/tf", "/camera/image",
          "/camera/calibration")
SIGN_SIZE = (0.05, 0.7, 0.7)  # m: a plate facing the ego
LIGHT_SIZE = (0.3, 0.35, 1.0)  # m: a housing
LANE_WIDTH = 0.15  # m
FONT_SIZE = 14.0  # px: labels keep their size on screen


def _sdk():
    try:
        import foxglove
        from foxglove import channels, messages
    except ImportError:
        raise InputError(f"the mcap format needs the optional package foxglove-sdk: {EXTRA}") from None
    return foxglove, channels, messages


class Recorder:
    """The channels of one export, in a context of their own (nothing leaks into the SDK's
    global one), and the messages built from the scene."""

    def __init__(self) -> None:
        self.fox, ch, self.m = _sdk()
        self.context = self.fox.Context()
        c = self.context
        self.scene = {t: ch.SceneUpdateChannel(t, context=c) for t in TOPICS[:4]}
        self.tf = ch.FrameTransformChannel("/tf", context=c)
        self.image = ch.CompressedImageChannel("/camera/image", context=c)
        self.calibration = ch.CameraCalibrationChannel("/camera/calibration", context=c)
        self.odometry = Odometry()

    # -- message pieces ------------------------------------------------------------------
    def stamp(self, t: float):
        sec = math.floor(t)
        return self.m.Timestamp(sec=sec, nsec=min(999_999_999, round((t - sec) * 1e9)))

    def color(self, rgb: palette.RGB, a: float = 1.0):
        return self.m.Color(r=rgb[0] / 255, g=rgb[1] / 255, b=rgb[2] / 255, a=a)

    def pose(self, xyz, quat=(0.0, 0.0, 0.0, 1.0)):
        m = self.m
        return m.Pose(position=m.Vector3(x=xyz[0], y=xyz[1], z=xyz[2]),
                      orientation=m.Quaternion(x=quat[0], y=quat[1], z=quat[2], w=quat[3]))

    def cube(self, xyz, size, rgb: palette.RGB, yaw: float = 0.0, a: float = 0.6):
        return self.m.CubePrimitive(pose=self.pose(xyz, yaw_quat_xyzw(yaw)),
                                    size=self.m.Vector3(x=size[0], y=size[1], z=size[2]), color=self.color(rgb, a))

    def text(self, xyz, s: str):
        return self.m.TextPrimitive(pose=self.pose(xyz), billboard=True, font_size=FONT_SIZE, scale_invariant=True,
                                    color=self.color(palette.HIGHLIGHT), text=s)

    def entity(self, t: float, id_: str, **primitives):
        return self.m.SceneEntity(timestamp=self.stamp(t), frame_id="ego", id=id_, **primitives)

    # -- one frame -----------------------------------------------------------------------
    def entities(self, f: Frame) -> dict[str, list]:
        t, out = f.timestamp, {topic: [] for topic in TOPICS[:4]}
        for n, o in enumerate(f.objects):
            if o.center is None:
                continue
            size = object_size(o, None)
            top = (o.center[0], o.center[1], o.center[2] + size[2] / 2 + 0.5)
            key = o.track_id if o.track_id is not None else f"untracked-{n}"
            out["/scene/objects"].append(self.entity(
                t, f"object/{key}", cubes=[self.cube(o.center, size, palette.class_color(o.cls), o.yaw or 0.0)],
                texts=[self.text(top, object_label(o))]))
        m = self.m
        for lane in f.lanes:
            out["/scene/lanes"].append(self.entity(t, f"lane/{lane.id}", lines=[m.LinePrimitive(
                type=m.LinePrimitiveLineType.LineStrip, thickness=LANE_WIDTH,
                points=[m.Point3(x=p[0], y=p[1], z=p[2]) for p in lane.points],
                color=self.color(palette.lane_color(lane.color)))]))
        for topic, items, size, color, label in (
                ("/scene/signs", f.signs, SIGN_SIZE, lambda s: palette.sign_color(s.kind), sign_label),
                ("/scene/traffic_lights", f.traffic_lights, LIGHT_SIZE, lambda s: palette.light_color(s.state),
                 light_label)):
            kind = topic.rsplit("/", 1)[1]
            for n, s in enumerate(items):
                if s.position is None:
                    continue
                key = s.track_id if s.track_id is not None else f"untracked-{n}"
                above = (s.position[0], s.position[1], s.position[2] + size[2] / 2 + 0.3)
                out[topic].append(self.entity(t, f"{kind}/{key}", cubes=[self.cube(s.position, size, color(s), a=0.9)],
                                              texts=[self.text(above, label(s))]))
        return out

    def transform(self, t: float, parent: str, child: str, xyz, quat):
        m = self.m
        return m.FrameTransform(timestamp=self.stamp(t), parent_frame_id=parent, child_frame_id=child,
                                translation=m.Vector3(x=xyz[0], y=xyz[1], z=xyz[2]),
                                rotation=m.Quaternion(x=quat[0], y=quat[1], z=quat[2], w=quat[3]))

    def log(self, f: Frame, image: np.ndarray | None) -> dict[str, int]:
        """Log frame ``f`` (and its decoded camera image, if any); the messages per topic."""
        t, m = f.timestamp, self.m
        ns = round(t * 1e9)
        sent = dict.fromkeys(TOPICS, 0)
        for topic, entities in self.entities(f).items():
            self.scene[topic].log(m.SceneUpdate(
                deletions=[m.SceneEntityDeletion(timestamp=self.stamp(t), type=m.SceneEntityDeletionType.All)],
                entities=entities), log_time=ns)
            sent[topic] += 1
        T = np.asarray(f.camera.T_ego_cam, dtype=np.float64)
        self.tf.log(self.transform(t, "ego", "camera", T[:3, 3], mat_to_quat_xyzw(T[:3, :3])), log_time=ns)
        sent["/tf"] += 1
        pose = self.odometry.step(f)
        if f.ego.speed is not None:
            self.tf.log(self.transform(t, "world", "ego", pose.translation, yaw_quat_xyzw(pose.yaw)), log_time=ns)
            sent["/tf"] += 1
        k = f.camera.intrinsics
        self.calibration.log(m.CameraCalibration(
            timestamp=self.stamp(t), frame_id="camera", width=k.width, height=k.height, distortion_model="plumb_bob",
            D=list(k.dist), K=[k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
            R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            P=[k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0]), log_time=ns)
        sent["/camera/calibration"] += 1
        if image is not None:
            ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])
            if ok:
                self.image.log(m.CompressedImage(timestamp=self.stamp(t), frame_id="camera", data=jpeg.tobytes(),
                                                 format="jpeg"), log_time=ns)
                sent["/camera/image"] += 1
        return sent


def write(run, out: BinaryIO, frames: Iterable[Frame]) -> dict:
    rec = Recorder()
    totals = dict.fromkeys(TOPICS, 0)
    n_frames = 0
    with rec.fox.open_mcap(out, context=rec.context):
        for frame in frames:
            n_frames += 1
            path = run.image_path(frame)
            image = read_image(path, cv2.IMREAD_COLOR) if path is not None else None
            for topic, n in rec.log(frame, image).items():
                totals[topic] += n
    return {"frames": n_frames, "images": totals["/camera/image"], "transforms": totals["/tf"],
            "messages": sum(totals.values())}
