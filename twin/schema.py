"""The per-frame scene document: the contract between stages, viewers and evaluations.

Stages write fragments of a :class:`Frame`, the runner merges them into
``RUN_DIR/frames/NNNNNN.json``, viewers and evaluations only read it.

Convention: positions in the ego frame (x forward, y left, z up, metres, origin on the
ground below the camera, see :mod:`twin.geometry`); pixel boxes in the left/only camera
image; speeds m/s; angles rad; times s. Anything a stage cannot tell is the explicit
string ``"unknown"`` (categorical fields) or ``null`` (numbers), never a magic number.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

SCHEMA_VERSION = "1.6"
SCHEMA_FILE = Path(__file__).with_name("scene.schema.json")

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Size3 = Annotated[list[Annotated[float, Field(gt=0)]], Field(min_length=3, max_length=3)]


def _no_parent(path: str) -> str:
    if not path or ".." in path.replace("\\", "/").split("/"):
        raise ValueError("a path in a run may not be empty or lead up and out with '..'")
    return path


#: a path in a run: relative to the run folder (or absolute for an image source's own files), never up and out
RunPath = Annotated[str, AfterValidator(_no_parent)]
ObjectClass = Literal["car", "truck", "bus", "motorcycle", "bicycle", "person",
                      "traffic_light", "stop_sign", "cone", "other", "unknown"]
MotionState = Literal["parked", "moving", "stopped", "unknown"]
LightState = Literal["red", "yellow", "green", "off", "unknown"]
Arrow = Literal["left", "right", "straight", "none", "unknown"]
LampState = Literal["on", "off", "unknown"]
IndicatorState = Literal["none", "left", "right", "hazard", "unknown"]
LaneColor = Literal["white", "yellow", "unknown"]
LaneStyle = Literal["solid", "dashed", "double", "unknown"]
LaneSide = Literal["ego_left", "ego_right", "other", "unknown"]
MarkingKind = Literal["stop_line", "crosswalk", "arrow"]
ArrowKind = Literal["straight", "left", "right", "straight_left", "straight_right", "none", "unknown"]
CrosswalkStyle = Literal["bars", "lines", "none", "unknown"]
SignKind = Literal["stop", "speed_limit", "end_of_limit", "yield", "no_entry", "speed_bump", "warning", "other",
                   "unknown"]


class Model(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)  # unknown is null, never NaN


class IntrinsicsInfo(Model):
    fx: float = Field(gt=0, description="focal length along u, px")
    fy: float = Field(gt=0, description="focal length along v, px")
    cx: float = Field(description="principal point u, px")
    cy: float = Field(description="principal point v, px")
    width: int = Field(gt=0, description="image width, px")
    height: int = Field(gt=0, description="image height, px")
    dist: list[float] = Field(default_factory=list, description="OpenCV distortion k1 k2 p1 p2 [k3 ...]")


class CameraInfo(Model):
    intrinsics: IntrinsicsInfo
    T_ego_cam: list[list[float]] = Field(
        description="4x4 row-major transform from the OpenCV camera frame to the ego frame (m)")
    baseline: float | None = Field(None, description="stereo baseline to the right camera, m; null if mono")


class EgoState(Model):
    speed: float | None = Field(None, description="forward speed, m/s")
    yaw_rate: float | None = Field(None, description="yaw rate about ego z, rad/s, positive turning left")
    speed_sigma: float | None = Field(None, ge=0, description="1-sigma of speed, m/s (estimated ego motion)")
    yaw_rate_sigma: float | None = Field(None, ge=0, description="1-sigma of yaw_rate, rad/s")
    source: Literal["gps", "poses", "stereo", "mono", "synthetic", "unknown"] = Field(
        "unknown", description="gps / poses: the source's own; stereo / mono: estimated from the images")


class GroundInfo(Model):
    """The road plane under the ego this frame, as the camera's mounting on it."""

    pitch: float = Field(description="downward tilt of the optical axis to the road, rad")
    roll: float = Field(description="turn about the forward axis, rad")
    height: float = Field(gt=0, description="optical centre above the road, m")
    source: Literal["mono", "stereo", "calibration"] = Field(description="what measured it")
    pitch_sigma: float | None = Field(None, ge=0, description="error (1 sigma) of the pitch, rad (schema 1.5)")


class Box2D(Model):
    x1: float = Field(description="left edge, px")
    y1: float = Field(description="top edge, px")
    x2: float = Field(description="right edge, px")
    y2: float = Field(description="bottom edge, px")


class Keypoint(Model):
    name: str = Field(description="COCO keypoint name, e.g. left_shoulder")
    uv: list[float] = Field(min_length=2, max_length=2, description="pixel position, px")
    score: float = Field(ge=0, le=1)
    xyz: Vec3 | None = Field(None, description="ego-frame position, m")


class Object(Model):
    track_id: int | None = Field(None, description="stable id across frames; null before tracking")
    cls: ObjectClass = Field(description="object class")
    subclass: str = Field("unknown", description="finer class, e.g. sedan, suv, pickup")
    score: float = Field(ge=0, le=1, description="detection confidence")
    box: Box2D | None = Field(None, description="2D box in the camera image")
    truncated: bool = Field(False, description="box touches the image border")
    carried: int = Field(0, ge=0, description="frames since the detector last found it: its box was carried "
                                               "through the misses by the image's feature tracks; 0 = detected")
    center: Vec3 | None = Field(None, description="centre of the 3D box in the ego frame, m")
    size: Size3 | None = Field(None, description="length (x), width (y), height (z) of the 3D box, m")
    yaw: float | None = Field(None, description="heading about ego z, rad; 0 = facing +x (same as ego)")
    velocity: Vec3 | None = Field(None, description="world velocity expressed in the ego frame, m/s")
    speed: float | None = Field(None, ge=0, description="world speed, m/s")
    motion: MotionState = "unknown"
    brake: LampState = "unknown"
    indicator: IndicatorState = "unknown"
    confidence: float = Field(1.0, ge=0, le=1, description="confidence of the 3D estimate")
    keypoints: list[Keypoint] = Field(default_factory=list, description="pedestrian pose, COCO order")


class TrafficLight(Model):
    track_id: int | None = None
    score: float = Field(ge=0, le=1)
    box: Box2D | None = None
    position: Vec3 | None = Field(None, description="housing centre in the ego frame, m")
    state: LightState = "unknown"
    arrow: Arrow = "unknown"
    facing: Literal["front", "back", "unknown"] = "unknown"
    flashing: bool = False


class Sign(Model):
    track_id: int | None = None
    kind: SignKind
    value: float | None = Field(None, description="the speed limit as printed (in unit), for speed_limit signs")
    unit: Literal["km/h", "mph", "unknown"] = "unknown"
    text: str = Field("", description="text read on the sign")
    score: float = Field(1.0, ge=0, le=1)
    box: Box2D | None = None
    position: Vec3 | None = Field(None, description="plate centre in the ego frame, m")


class Marking(Model):
    """A marking painted on the road (schema 1.6): a stop line across a lane, a crosswalk's
    stripes, or a lane arrow. Its footprint is a rectangle on the road: ``length`` along
    ``heading`` (the road's direction where it lies), ``width`` across it."""

    track_id: int | None = None
    kind: MarkingKind
    arrow: ArrowKind = Field("none", description="where an arrow points (as the driver reads it); none for other kinds")
    style: CrosswalkStyle = Field("none", description="a crosswalk's paint: bars along the road (continental) or two "
                                                      "lines across it (US); none for other kinds")
    position: Vec3 = Field(description="footprint centre on the road in the ego frame, m")
    length: float = Field(gt=0, description="extent along the road, m")
    width: float = Field(gt=0, description="extent across the road, m")
    heading: float = Field(0.0, description="the road's direction at the marking, rad, ego frame (0: along x)")
    score: float = Field(1.0, ge=0, le=1)


class Lane(Model):
    id: int = Field(description="lane-line id, stable across frames where tracked")
    points: list[Vec3] = Field(description="polyline on the ground in the ego frame, m, near to far")
    color: LaneColor = "unknown"
    style: LaneStyle = "unknown"
    side: LaneSide = "unknown"
    confidence: float = Field(ge=0, le=1)
    coeffs: list[float] | None = Field(None, description="y = c0 + c1·x + c2·x² in the ego frame, m")


class Event(Model):
    kind: str = Field(description="e.g. stop_sign_ahead, speed_limit, speed_bump_ahead")
    message: str
    distance: float | None = Field(None, description="distance to the cause, m")
    track_id: int | None = None


class Lead(Model):
    """The nearest road user in the ego's path (the lead stage)."""

    object: int = Field(ge=0, description="its position in this frame's objects")
    track_id: int | None = None
    cls: ObjectClass
    distance: float = Field(description="gap from the ego origin to its rear along x, m")
    lateral: float = Field(description="its centre's y, m")
    closing_speed: float | None = Field(None, description="how fast the gap shrinks, m/s (negative: it grows)")
    ttc: float | None = Field(None, ge=0, description="time to collision at that closing speed, s")
    expansion: float | None = Field(None, description="how fast its image grows, d ln(scale)/dt, 1/s: the inverse "
                                                      "of the time to contact from the image alone; null before its "
                                                      "track has two frames")


class Frame(Model):
    """One frame of the scene."""

    schema_version: str = SCHEMA_VERSION
    index: int = Field(ge=0, description="frame index in the source")
    timestamp: float = Field(description="time since the first frame, s")
    image: RunPath | None = Field(None, description="path of the camera image, relative to the run folder or absolute")
    camera: CameraInfo
    ego: EgoState = Field(default_factory=EgoState)
    ground: GroundInfo | None = Field(None, description="the measured road plane (absent: the calibrated one)")
    lanes: list[Lane] = Field(default_factory=list)
    objects: list[Object] = Field(default_factory=list)
    traffic_lights: list[TrafficLight] = Field(default_factory=list)
    signs: list[Sign] = Field(default_factory=list)
    markings: list[Marking] = Field(default_factory=list, description="road-surface markings (schema 1.6)")
    events: list[Event] = Field(default_factory=list)
    lead: Lead | None = Field(None, description="the lead object, where one is in the ego's path")
    debug: dict[str, RunPath] = Field(default_factory=dict, description="debug image name -> path relative to the run folder")
    files: dict[str, RunPath] = Field(default_factory=dict, description="side file name -> path relative to the run "
                                  "folder; 'stereo/points': binary PLY point cloud (x y z float32 in the ego "
                                  "frame, m; red green blue uint8)")
    stages: list[str] = Field(default_factory=list, description="stages that produced this frame")


def json_schema() -> dict:
    schema = Frame.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["$id"] = f"https://twin.dev/scene/{SCHEMA_VERSION}"
    return schema


def schema_text() -> str:
    return json.dumps(json_schema(), indent=2, sort_keys=True) + "\n"


def load_frame(path: str | Path) -> Frame:
    return Frame.model_validate_json(Path(path).read_bytes())
