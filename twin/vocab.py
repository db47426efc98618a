"""The shared vocabulary, written once: class sets, per-class priors, the palette, the lane
dash pattern and the COCO names the bundled models speak.

Stages, viewers, the synthetic world and the evaluations all take these from here, so a
"vehicle" or a "dashed line" means the same thing everywhere.

Convention: class names are those of :data:`twin.schema.ObjectClass`; sizes are
(length, width, height) in metres; colours are RGB ``uint8`` tuples (:func:`to_bgr`
converts for OpenCV drawing).
"""

from __future__ import annotations

# ----------------------------------------------------------------------------- class sets

#: four-wheeled road vehicles: what has brake lamps and indicators, what the detector's
#: class-agnostic NMS merges, what a person inside a box can be a part of
VEHICLES: frozenset[str] = frozenset({"car", "truck", "bus"})
#: motorised vehicles including motorcycles: what a heading and "parked" apply to
MOTOR_VEHICLES: frozenset[str] = VEHICLES | {"motorcycle"}
#: vulnerable road users that stand or walk: at rest they are "stopped", never "parked"
SLOW_ROAD_USERS: frozenset[str] = frozenset({"person", "bicycle"})
#: classes a detector mistakes for parts of a vehicle (tail lights, headrests, mirrors)
PART_PRONE: frozenset[str] = frozenset({"person", "bicycle", "motorcycle"})
#: objects standing on the road (lifted by their box bottom)
ROAD_CLASSES: tuple[str, ...] = ("car", "truck", "bus", "motorcycle", "bicycle", "person")


def same_kind(a: str, b: str) -> bool:
    """Whether two detector classes may be one object seen twice (vehicle kinds swap)."""
    return a == b or (a in VEHICLES and b in VEHICLES)


# ----------------------------------------------------------------------------- priors

#: length, width, height (m): KITTI class means where KITTI has the class
SIZE_PRIORS: dict[str, tuple[float, float, float]] = {
    "car": (3.9, 1.6, 1.53), "truck": (7.5, 2.5, 3.2), "bus": (11.0, 2.6, 3.2),
    "motorcycle": (2.0, 0.8, 1.5), "bicycle": (1.76, 0.6, 1.74), "person": (0.8, 0.6, 1.75),
    "cone": (0.3, 0.3, 0.7), "other": (1.0, 1.0, 1.0), "unknown": (1.0, 1.0, 1.0),
}
#: relative spread of real heights within a class (trucks run from vans to box trucks)
HEIGHT_SIGMA: dict[str, float] = {"car": 0.08, "truck": 0.25, "bus": 0.1, "motorcycle": 0.15, "bicycle": 0.1,
                                  "person": 0.1, "cone": 0.1, "other": 0.4, "unknown": 0.4}
#: centre height above the road (m) and the real height of the part seen (m) of things
#: mounted on posts
MOUNTING: dict[str, tuple[float, float]] = {"traffic_light": (5.0, 1.0), "sign": (2.4, 0.7)}
#: real height (m) of a sign's plate by kind, against which its box height gives the range:
#: 600 mm rings, 750-900 mm stop octagons, 900 mm triangles (0.78 m tall) and US diamonds
#: (30 in side, 1.07 m tall) between them; a US "SPEED LIMIT" plate (mph) is 30 in tall
SIGN_HEIGHTS: dict[str, float] = {"stop": 0.8, "speed_limit": 0.6, "end_of_limit": 0.6, "no_entry": 0.6,
                                  "yield": 0.78, "warning": 0.85, "speed_bump": 0.85, "other": 0.6, "unknown": 0.7}
US_LIMIT_HEIGHT = 0.76


def size_prior(cls: str) -> tuple[float, float, float]:
    return SIZE_PRIORS.get(cls, SIZE_PRIORS["other"])


def sign_height(kind: str, unit: str = "unknown") -> float:
    return US_LIMIT_HEIGHT if kind == "speed_limit" and unit == "mph" else SIGN_HEIGHTS.get(kind, SIGN_HEIGHTS["unknown"])


def height_sigma(cls: str) -> float:
    return HEIGHT_SIGMA.get(cls, HEIGHT_SIGMA["other"])


# ----------------------------------------------------------------------------- events

#: event kinds that ask the driver to act (the viewers show them as warnings); the others
#: (speed_limit in force) only inform
WARNING_EVENTS: frozenset[str] = frozenset({"stop_sign_ahead", "speed_bump_ahead", "red_light_ahead", "crosswalk_ahead",
                                            "over_speed_limit", "pedestrian_in_path", "lead_vehicle_braking",
                                            "forward_collision_warning"})

# ----------------------------------------------------------------------------- lanes

#: painted dash of a dashed lane line and the period of dash plus gap (m), as on most
#: European and US roads (3 m paint, 9 m gap); the synthetic world paints it, the viewers draw it
DASH_LENGTH = 3.0
DASH_PERIOD = 12.0

# ----------------------------------------------------------------------------- COCO

#: the 80 COCO class names in the output order of the bundled detectors
COCO80: tuple[str, ...] = (
    "person", "bicycle", "car", "motorcycle", "airplane", "bus", "train", "truck",
    "boat", "traffic light", "fire hydrant", "stop sign", "parking meter", "bench",
    "bird", "cat", "dog", "horse", "sheep", "cow", "elephant", "bear", "zebra",
    "giraffe", "backpack", "umbrella", "handbag", "tie", "suitcase", "frisbee",
    "skis", "snowboard", "sports ball", "kite", "baseball bat", "baseball glove",
    "skateboard", "surfboard", "tennis racket", "bottle", "wine glass", "cup",
    "fork", "knife", "spoon", "bowl", "banana", "apple", "sandwich", "orange",
    "broccoli", "carrot", "hot dog", "pizza", "donut", "cake", "chair", "couch",
    "potted plant", "bed", "dining table", "toilet", "tv", "laptop", "mouse",
    "remote", "keyboard", "cell phone", "microwave", "oven", "toaster", "sink",
    "refrigerator", "book", "clock", "vase", "scissors", "teddy bear",
    "hair drier", "toothbrush",
)
#: COCO name -> twin class; every other COCO class becomes "other"
COCO_TO_TWIN: dict[str, str] = {"person": "person", "bicycle": "bicycle", "car": "car", "motorcycle": "motorcycle",
                                "bus": "bus", "truck": "truck", "traffic light": "traffic_light",
                                "stop sign": "stop_sign"}
#: the 17 COCO person keypoints in the order of the COCO keypoint annotations
COCO_KEYPOINTS: tuple[str, ...] = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hip", "right_hip", "left_knee",
    "right_knee", "left_ankle", "right_ankle",
)
#: bones of the COCO skeleton as pairs of indices into :data:`COCO_KEYPOINTS`
COCO_SKELETON: tuple[tuple[int, int], ...] = (
    (15, 13), (13, 11), (16, 14), (14, 12), (11, 12), (5, 11), (6, 12), (5, 6), (5, 7), (6, 8),
    (7, 9), (8, 10), (1, 2), (0, 1), (0, 2), (1, 3), (2, 4), (3, 5), (4, 6),
)
