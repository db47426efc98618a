"""ASAM OpenLABEL 1.0 JSON: the run's objects, lanes, signs and traffic lights as OpenLABEL
objects with per-frame data, the ego's odometry and the camera's calibration.

Convention: coordinate systems ``odom`` (the ego frame of the first frame: x forward, y
left, z up, as ISO 8855), ``ego`` (the ego frame, child of odom; each frame with a known
ego speed carries the transform ``ego_to_odom``, the viewers' odometry integrated from
the ego's speed and yaw rate; frames without one carry none: their pose is unknown) and
``camera`` (OpenCV axes, child of ego, ``pose_wrt_parent`` = the scene's ``T_ego_cam``);
stream ``camera`` holds the pinhole intrinsics (``camera_matrix`` 3x4 row-major,
``distortion_coeffs`` OpenCV's k1 k2 p1 p2 k3..., zero-padded to the standard's minimum
of five). A frame whose camera differs from the first one's says so in its own
``frame_properties`` (stream properties, transform ``camera_to_ego``). Metres, seconds,
radians, m/s; ``frame_properties.timestamp`` is the scene's time since the first frame.

Elements (uids numbered in order of appearance; ``type`` is the scene's class):

- objects (``type`` car, truck, person, ...): cuboid ``box`` ``[x, y, z, 0, 0, yaw, length,
  width, height]`` in ``ego`` where centre, size and heading are known (else point3d
  ``center``), bbox ``image_box`` ``[centre u, centre v, width, height]`` px in ``camera``,
  vec ``velocity``, num ``speed`` ``score`` ``confidence``, text ``subclass`` ``motion``
  ``brake`` ``indicator``, boolean ``truncated``. A track is one element over its frames;
  an untracked object is one element in one frame.
- lanes (``type`` lane_line): poly3d ``line`` in ``ego``, text ``color`` ``style`` ``side``,
  num ``confidence``, vec ``coeffs`` (y = c0 + c1 x + c2 x^2).
- signs (``type`` traffic_sign): point3d ``position``, bbox ``image_box``, text ``kind``
  ``unit`` ``text``, num ``value`` (as printed, in ``unit``) ``score``.
- traffic lights (``type`` traffic_light): point3d ``position``, bbox ``image_box``, text
  ``state`` ``arrow`` ``facing``, boolean ``flashing``, num ``score``.

Unknown numbers are left out (OpenLABEL has no null data); categorical text keeps the
scene's ``unknown``. The frame's ego state is in ``frame_properties.ego`` as in the scene.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import BinaryIO, Iterable

from twin import __version__
from twin.schema import SCHEMA_VERSION, Box2D, CameraInfo, Frame
from twin.viewer.run_folder import Odometry, yaw_quat_xyzw



def intervals(frames: set[int]) -> list[dict]:
    """Runs of consecutive frame numbers as OpenLABEL frame intervals."""
    out: list[dict] = []
    for f in sorted(frames):
        if out and out[-1]["frame_end"] == f - 1:
            out[-1]["frame_end"] = f
        else:
            out.append({"frame_start": f, "frame_end": f})
    return out


def pinhole(info: CameraInfo) -> dict:
    k = info.intrinsics
    dist = list(k.dist) + [0.0] * max(0, 5 - len(k.dist))  # absent coefficients are zero: no distortion
    return {"intrinsics_pinhole": {"width_px": k.width, "height_px": k.height,
                                   "camera_matrix": [k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
                                   "distortion_coeffs": dist}}


def matrix(info: CameraInfo) -> dict:
    return {"matrix4x4": [v for r in info.T_ego_cam for v in r]}


def bbox(box: Box2D) -> dict:
    return {"name": "image_box", "coordinate_system": "camera",
            "val": [(box.x1 + box.x2) / 2, (box.y1 + box.y2) / 2, box.x2 - box.x1, box.y2 - box.y1]}


def placed(position, box: Box2D | None) -> dict[str, list[dict]]:
    """The ego-frame position and the image box of a sign or light, each where known."""
    return {"point3d": [{"name": "position", "coordinate_system": "ego", "val": list(position)}]
            if position is not None else [],
            "bbox": [bbox(box)] if box is not None else []}


@dataclass
class Element:
    uid: int
    name: str
    type: str
    frames: set[int] = field(default_factory=set)
    pointers: dict[str, tuple[str, set[int]]] = field(default_factory=dict)  # data name -> (type, frames)


class Document:
    """An OpenLABEL document built frame by frame."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.elements: dict[tuple, Element] = {}
        self.frames: dict[str, dict] = {}
        self.first_camera: CameraInfo | None = None
        self.odometry = Odometry()

    def _element(self, key: tuple, name: str, type_: str) -> Element:
        e = self.elements.get(key)
        if e is None:
            e = self.elements[key] = Element(len(self.elements), name, type_)
        return e

    def _data(self, e: Element, index: int, data: dict[str, list[dict]], into: dict) -> None:
        e.frames.add(index)
        for kind, entries in data.items():
            for d in entries:
                e.pointers.setdefault(d["name"], (kind, set()))[1].add(index)
        into[str(e.uid)] = {"object_data": {k: v for k, v in data.items() if v}}

    def _tracked(self, kind: str, track_id: int | None, index: int, n: int, label: str, type_: str) -> Element:
        """The element of the ``n``-th item of a frame: one per track, an untracked item its own."""
        key = (kind, track_id) if track_id is not None else (kind, None, index, n)
        return self._element(key, f"{label} {track_id if track_id is not None else '?'}", type_)

    def add(self, frame: Frame) -> None:
        i = frame.index
        objects: dict[str, dict] = {}
        for n, o in enumerate(frame.objects):
            e = self._tracked("object", o.track_id, i, n, o.cls, o.cls)
            d: dict[str, list[dict]] = {"cuboid": [], "point3d": [], "bbox": [], "vec": [], "num": [], "text": [],
                                        "boolean": [{"name": "truncated", "val": o.truncated}]}
            if o.center is not None and o.size is not None and o.yaw is not None:
                d["cuboid"].append({"name": "box", "coordinate_system": "ego",
                                    "val": [*o.center, 0.0, 0.0, o.yaw, *o.size]})
            elif o.center is not None:
                d["point3d"].append({"name": "center", "coordinate_system": "ego", "val": list(o.center)})
            if o.box is not None:
                d["bbox"].append(bbox(o.box))
            if o.velocity is not None:
                d["vec"].append({"name": "velocity", "coordinate_system": "ego", "val": list(o.velocity)})
            d["num"] += [{"name": k, "val": v} for k, v in
                         (("speed", o.speed), ("score", o.score), ("confidence", o.confidence)) if v is not None]
            d["text"] += [{"name": k, "val": v} for k, v in
                          (("subclass", o.subclass), ("motion", o.motion), ("brake", o.brake),
                           ("indicator", o.indicator))]
            self._data(e, i, d, objects)
        for lane in frame.lanes:
            e = self._element(("lane", lane.id), f"lane {lane.id}", "lane_line")
            d = {"poly3d": [{"name": "line", "coordinate_system": "ego", "closed": False,
                             "val": [v for p in lane.points for v in p]}],
                 "text": [{"name": k, "val": v} for k, v in
                          (("color", lane.color), ("style", lane.style), ("side", lane.side))],
                 "num": [{"name": "confidence", "val": lane.confidence}],
                 "vec": [{"name": "coeffs", "val": list(lane.coeffs)}] if lane.coeffs is not None else []}
            self._data(e, i, d, objects)
        for n, s in enumerate(frame.signs):
            e = self._tracked("sign", s.track_id, i, n, "sign", "traffic_sign")
            d = placed(s.position, s.box) | {
                "text": [{"name": "kind", "val": s.kind}, {"name": "unit", "val": s.unit}]
                + ([{"name": "text", "val": s.text}] if s.text else []),
                "num": [{"name": "score", "val": s.score}]
                + ([{"name": "value", "val": s.value}] if s.value is not None else [])}
            self._data(e, i, d, objects)
        for n, t in enumerate(frame.traffic_lights):
            e = self._tracked("light", t.track_id, i, n, "traffic light", "traffic_light")
            d = placed(t.position, t.box) | {
                "text": [{"name": k, "val": v} for k, v in
                         (("state", t.state), ("arrow", t.arrow), ("facing", t.facing))],
                "boolean": [{"name": "flashing", "val": t.flashing}],
                "num": [{"name": "score", "val": t.score}]}
            self._data(e, i, d, objects)

        props: dict = {"timestamp": frame.timestamp, "ego": frame.ego.model_dump(mode="json")}
        stream: dict = {"uri": frame.image} if frame.image else {}
        transforms: dict = {}
        pose = self.odometry.step(frame)
        if frame.ego.speed is not None:
            transforms["ego_to_odom"] = {"src": "ego", "dst": "odom", "transform_src_to_dst": {
                "quaternion": list(yaw_quat_xyzw(pose.yaw)), "translation": list(pose.translation)}}
        if self.first_camera is None:
            self.first_camera = frame.camera
        else:  # the calibration is the first frame's; a frame with another says so itself
            if frame.camera.intrinsics != self.first_camera.intrinsics:
                stream["stream_properties"] = pinhole(frame.camera)
            if frame.camera.T_ego_cam != self.first_camera.T_ego_cam:
                transforms["camera_to_ego"] = {"src": "camera", "dst": "ego",
                                               "transform_src_to_dst": matrix(frame.camera)}
        if stream:
            props["streams"] = {"camera": stream}
        if transforms:
            props["transforms"] = transforms
        self.frames[str(i)] = {"frame_properties": props} | ({"objects": objects} if objects else {})

    def finish(self) -> dict:
        cam = self.first_camera
        objects = {str(e.uid): {"name": e.name, "type": e.type, "frame_intervals": intervals(e.frames),
                                "object_data_pointers": {name: {"type": kind, "frame_intervals": intervals(fs)}
                                                         for name, (kind, fs) in e.pointers.items()}}
                   for e in self.elements.values()}
        return {"openlabel": {
            "metadata": {"schema_version": "1.0.0", "name": self.name, "annotator": f"twin {__version__}",
                         "comment": f"twin scene JSON {SCHEMA_VERSION} exported: ego frame x forward, y left, "
                                    "z up; camera frame OpenCV; m, s, rad, m/s"},
            "coordinate_systems": {
                "odom": {"type": "scene_cs", "parent": "", "children": ["ego"]},
                "ego": {"type": "local_cs", "parent": "odom", "children": ["camera"]},
                "camera": {"type": "sensor_cs", "parent": "ego", "children": [], "pose_wrt_parent": matrix(cam)}},
            "streams": {"camera": {"type": "camera", "description": "the run's left (or only) camera, rectified",
                                   "stream_properties": pinhole(cam)}},
            "frame_intervals": intervals({int(k) for k in self.frames}),
            "frames": self.frames,
            "objects": objects}}


def write(run, out: BinaryIO, frames: Iterable[Frame]) -> dict:
    doc = Document(run.name)
    for frame in frames:
        doc.add(frame)
    out.write(json.dumps(doc.finish(), allow_nan=False, separators=(",", ":")).encode())
    kinds: dict[str, int] = {}
    for key in doc.elements:
        kinds[key[0]] = kinds.get(key[0], 0) + 1
    return {"frames": len(doc.frames), "objects": kinds.get("object", 0), "lanes": kinds.get("lane", 0),
            "signs": kinds.get("sign", 0), "traffic lights": kinds.get("light", 0)}
