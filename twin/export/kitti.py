"""KITTI tracking results: one text file for the run (a KITTI sequence), one line per
tracked object per frame, which KITTI's tracking devkit (and TrackEval's KITTI reader) score.

``frame track_id type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y score``

Convention (KITTI's): ``location`` x y z is the bottom centre of the 3D box in the run's
camera frame (the rectified left camera of its calibration, OpenCV axes: x right, y down,
z forward, m); ``dims`` are height, width, length (m); ``rotation_y`` is the heading about
the camera's y axis (0 = facing camera +x, -pi/2 = driving away from the camera), ``alpha``
the observation angle ``rotation_y - atan2(x, z)``, both in [-pi, pi]; the box is in
pixels of the camera image. ``frame`` is the scene's frame index.

Classes: car -> Car, truck -> Truck, person -> Pedestrian, bicycle -> Cyclist; bus,
motorcycle and other -> Misc (KITTI has no such class; the devkit ignores Misc). Not
written: traffic_light, stop_sign, cone and unknown (KITTI labels none of them), objects
without a track id (the devkit needs one) and objects with neither a 2D box nor a 3D box
in front of the camera. Unknown values take KITTI's own placeholders: truncated 0 or 1
(the box touches the image border), occluded 3 (unknown), dims -1, location -1000 and
rotation_y / alpha -10 when the object has no 3D box or heading.
"""

from __future__ import annotations

import io
import math
from typing import BinaryIO, Iterable

import numpy as np

from twin.geometry import Camera, Intrinsics
from twin.schema import CameraInfo, Frame, Object
from twin.viewer.run_folder import box_corners


TYPES = {"car": "Car", "truck": "Truck", "person": "Pedestrian", "bicycle": "Cyclist",
         "bus": "Misc", "motorcycle": "Misc", "other": "Misc"}
UNKNOWN_ANGLE = -10.0
UNKNOWN_DIMS = (-1.0, -1.0, -1.0)
UNKNOWN_LOCATION = (-1000.0, -1000.0, -1000.0)
OCCLUSION_UNKNOWN = 3


def camera(info: CameraInfo) -> Camera:
    k = info.intrinsics
    return Camera(Intrinsics(fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy, width=k.width, height=k.height, dist=tuple(k.dist)),
                  np.asarray(info.T_ego_cam, dtype=np.float64))


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def image_box(obj: Object, cam: Camera) -> tuple[float, float, float, float] | None:
    """The object's 2D box, else its 3D box projected and clipped to the image; None when
    neither lies in the image."""
    if obj.box is not None:
        return obj.box.x1, obj.box.y1, obj.box.x2, obj.box.y2
    if obj.center is None or obj.size is None:
        return None
    # an unknown heading is taken as the ego's: the box only bounds the projection
    corners = cam.ego_to_cam(box_corners(obj.center, obj.size, obj.yaw or 0.0))
    if (corners[:, 2] < 0.1).any():  # partly behind the camera: a projection is no box
        return None
    uv, ok = cam.project(corners)
    if not ok.all():  # beyond the radius the lens distortion maps one to one
        return None
    k = cam.intrinsics
    x1, y1 = max(0.0, float(uv[:, 0].min())), max(0.0, float(uv[:, 1].min()))
    x2, y2 = min(k.width - 1.0, float(uv[:, 0].max())), min(k.height - 1.0, float(uv[:, 1].max()))
    return (x1, y1, x2, y2) if x2 > x1 and y2 > y1 else None


def pose(obj: Object, cam: Camera) -> tuple[tuple[float, float, float], tuple[float, float, float], float, float]:
    """``(dims h w l, location x y z, rotation_y, alpha)`` in KITTI's camera frame, with
    KITTI's placeholders where the scene does not know them."""
    if obj.center is None or obj.size is None:
        return UNKNOWN_DIMS, UNKNOWN_LOCATION, UNKNOWN_ANGLE, UNKNOWN_ANGLE
    l, w, h = obj.size
    bottom = np.array([obj.center[0], obj.center[1], obj.center[2] - h / 2])
    x, y, z = (float(v) for v in cam.ego_to_cam(bottom)[0])
    if obj.yaw is None:
        return (h, w, l), (x, y, z), UNKNOWN_ANGLE, UNKNOWN_ANGLE
    d = cam.R.T @ np.array([math.cos(obj.yaw), math.sin(obj.yaw), 0.0])  # heading in the camera frame
    ry = wrap(math.atan2(-d[2], d[0]))
    return (h, w, l), (x, y, z), ry, wrap(ry - math.atan2(x, z))


def line(frame: Frame, obj: Object, cam: Camera) -> str | None:
    """The result line of one object, None when it is not written (see the module doc)."""
    kind = TYPES.get(obj.cls)
    box = image_box(obj, cam)
    if kind is None or obj.track_id is None or box is None:
        return None
    dims, loc, ry, alpha = pose(obj, cam)
    return (f"{frame.index} {obj.track_id} {kind} {int(obj.truncated)} {OCCLUSION_UNKNOWN} {alpha:.6f} "
            + " ".join(f"{v:.2f}" for v in box) + " " + " ".join(f"{v:.6f}" for v in (*dims, *loc, ry))
            + f" {obj.score:.6f}")


def write(run, out: BinaryIO, frames: Iterable[Frame]) -> dict:
    text = io.TextIOWrapper(out, encoding="ascii", newline="\n")
    n_frames = n_lines = skipped = 0
    for frame in frames:
        n_frames += 1
        cam = camera(frame.camera)
        for obj in frame.objects:
            s = line(frame, obj, cam)
            if s is None:
                skipped += 1
                continue
            text.write(s + "\n")
            n_lines += 1
    text.flush()
    text.detach()  # the caller closes the file
    return {"frames": n_frames, "lines": n_lines, "objects not written": skipped}
