"""The one palette: the viewers (Rerun, Viser, the screenshots) and the stages' debug
drawings take every class, lane, marking, light and sign colour from here, so they agree.

All colours are RGB ``uint8`` tuples; :func:`rgba` adds an alpha channel and
:func:`to_bgr` converts for OpenCV drawing.
"""

from __future__ import annotations

RGB = tuple[int, int, int]

# object classes of twin.schema.ObjectClass (and the mesh names of assets/meshes)
CLASS_COLORS: dict[str, RGB] = {
    "car": (66, 135, 245),
    "truck": (245, 130, 48),
    "bus": (250, 200, 40),
    "motorcycle": (170, 90, 230),
    "bicycle": (40, 190, 170),
    "person": (235, 70, 120),
    "pedestrian": (235, 70, 120),
    "traffic_light": (60, 60, 64),
    "stop_sign": (200, 16, 30),
    "speed_limit_sign": (235, 235, 235),
    "cone": (255, 105, 0),
    "other": (150, 150, 150),
    "unknown": (120, 120, 120),
}
EGO = (30, 30, 34)
EGO_PATH = (90, 90, 100)

# lane lines (twin.schema.LaneColor)
LANE_COLORS: dict[str, RGB] = {"white": (245, 245, 245), "yellow": (250, 190, 20), "unknown": (150, 160, 170)}
ROAD = (72, 74, 80)
EGO_LANE = (58, 84, 128)  # the lane the ego drives in, drawn over the road
GROUND = (120, 138, 112)
MARKING = (235, 235, 235)  # road paint (twin.marking_shapes): a shade under the lane lines, so both read

# traffic-light lamp (twin.schema.LightState); "off" is the dark housing colour
LIGHT_COLORS: dict[str, RGB] = {"red": (255, 30, 30), "yellow": (255, 185, 0), "green": (30, 230, 90),
                                "off": (45, 45, 48), "unknown": (150, 150, 150)}

SIGN_COLORS: dict[str, RGB] = {"stop": (200, 16, 30), "speed_limit": (240, 240, 240), "speed_bump": (250, 200, 40),
                               "end_of_limit": (190, 190, 190), "yield": (230, 60, 60), "no_entry": (170, 0, 20),
                               "warning": (255, 140, 0), "other": (80, 140, 220), "unknown": (150, 150, 150)}

BRAKE_LIT = (255, 20, 20)
INDICATOR_LIT = (255, 160, 0)
VELOCITY = (0, 200, 255)
SKELETON = (255, 230, 60)
HIGHLIGHT = (255, 255, 255)
WARNING = (205, 35, 35)  # banner of the events that ask the driver to act (twin.vocab.WARNING_EVENTS)
NOTICE = (40, 70, 125)  # banner of the events that only inform

# the neutral grey that assets/make_meshes.py paints tintable body panels with
MESH_BODY_GREY = (205, 205, 205)


def class_color(cls: str) -> RGB:
    return CLASS_COLORS.get(cls, CLASS_COLORS["unknown"])


def lane_color(color: str) -> RGB:
    return LANE_COLORS.get(color, LANE_COLORS["unknown"])


def light_color(state: str) -> RGB:
    return LIGHT_COLORS.get(state, LIGHT_COLORS["unknown"])


def sign_color(kind: str) -> RGB:
    return SIGN_COLORS.get(kind, SIGN_COLORS["unknown"])


def rgba(c: RGB, a: int = 255) -> tuple[int, int, int, int]:
    return (c[0], c[1], c[2], a)


def to_bgr(c: RGB) -> tuple[int, int, int]:
    """For OpenCV drawing."""
    return (c[2], c[1], c[0])
