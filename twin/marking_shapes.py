"""Road-surface markings: their shapes, written once.

The synthetic world paints these shapes, the markings stage matches its findings against
them, and the viewers draw them; so a stop line, a crosswalk or a turn arrow is the same
figure everywhere.

Convention: a marking's local frame has ``u`` along the road (the driver's forward
direction) and ``v`` to the left, in metres, origin at the footprint's anchor: the middle
of a stop line or a crosswalk, and for an arrow the middle of its shaft (the lane's
centre line). Shapes are lists of polygons ``(K, 2)`` of ``(u, v)``.
"""

from __future__ import annotations

import math

import numpy as np

STOP_LINE_DEPTH = 0.5  # m along the road (German stop lines are 0.5 m, US ones 0.3-0.6 m)
STRIPE_WIDTH = 0.5  # m across the road: a crosswalk's bars and the gaps between them
STRIPE_LENGTH = 3.0  # m along the road
LINE_DEPTH = 0.3  # m along the road: each of a US crosswalk's two lines across it ...
LINE_PITCH = 2.7  # ... and between their middles (crosswalks are 6-10 ft wide)
CROSSWALK_STYLES = ("bars", "lines")  # bars along the road (continental, Europe) or two lines across it (US)
ARROW_LENGTH = 5.0  # m, tail to tip
SHAFT_HALF = 0.1  # m, half the width of an arrow's shaft
ARROWS = ("straight", "left", "right", "straight_left", "straight_right")

_STRAIGHT = np.array([(-2.5, -SHAFT_HALF), (1.0, -SHAFT_HALF), (1.0, -0.4), (2.5, 0.0), (1.0, 0.4),
                      (1.0, SHAFT_HALF), (-2.5, SHAFT_HALF)])
_SHAFT = np.array([(-2.5, -SHAFT_HALF), (1.2, -SHAFT_HALF), (1.2, SHAFT_HALF), (-2.5, SHAFT_HALF)])
# a branch leaving the shaft to the left: an arm, then a head pointing left and a little ahead
_BRANCH = np.array([(0.2, SHAFT_HALF), (0.2, 0.45), (-0.2, 0.45), (0.65, 1.15), (1.5, 0.45), (0.6, 0.45),
                    (0.6, SHAFT_HALF)])


def _mirror(poly: np.ndarray) -> np.ndarray:
    return poly[::-1] * np.array([1.0, -1.0])


def arrow_shape(arrow: str) -> list[np.ndarray]:
    """The polygons of a lane arrow (:data:`ARROWS`)."""
    if arrow == "straight":
        return [_STRAIGHT]
    if arrow in ("left", "right"):
        return [_SHAFT, _BRANCH if arrow == "left" else _mirror(_BRANCH)]
    if arrow in ("straight_left", "straight_right"):
        branch = _BRANCH - np.array([1.2, 0.0])  # branching off lower down the shaft
        return [_STRAIGHT, branch if arrow == "straight_left" else _mirror(branch)]
    raise ValueError(f"unknown arrow {arrow!r}")


def crosswalk_shape(width: float, style: str = "bars") -> list[np.ndarray]:
    """A crosswalk ``width`` m across the road, centred on it: bars 0.5 m wide along the
    road with gaps of the same (``"bars"``), or two lines across it (``"lines"``)."""
    if style == "lines":
        h, w = LINE_DEPTH / 2, width / 2
        return [np.array([(u - h, -w), (u + h, -w), (u + h, w), (u - h, w)]) for u in (-LINE_PITCH / 2, LINE_PITCH / 2)]
    n = max(int((width + STRIPE_WIDTH) // (2 * STRIPE_WIDTH)), 1)
    v0 = -(2 * n - 1) * STRIPE_WIDTH / 2
    h = STRIPE_LENGTH / 2
    return [np.array([(-h, a), (h, a), (h, a + STRIPE_WIDTH), (-h, a + STRIPE_WIDTH)])
            for a in v0 + 2 * STRIPE_WIDTH * np.arange(n)]


def stop_line_shape(width: float) -> list[np.ndarray]:
    h, w = STOP_LINE_DEPTH / 2, width / 2
    return [np.array([(-h, -w), (h, -w), (h, w), (-h, w)])]


def shape(kind: str, arrow: str = "none", width: float = 3.5, style: str = "bars") -> list[np.ndarray]:
    """The polygons of a marking of ``kind`` (``width`` m across the road, for stop lines
    and crosswalks; a crosswalk's ``style`` of :data:`CROSSWALK_STYLES`, bars otherwise)."""
    if kind == "arrow":
        return arrow_shape(arrow)
    if kind == "crosswalk":
        return crosswalk_shape(width, "lines" if style == "lines" else "bars")
    if kind == "stop_line":
        return stop_line_shape(width)
    raise ValueError(f"unknown marking kind {kind!r}")


def footprint(kind: str, arrow: str = "none", width: float = 3.5, style: str = "bars") -> tuple[float, float]:
    """``length`` (along the road) and ``width`` (across, symmetric about the anchor) of a
    marking's footprint, m."""
    u0, u1, v0, v1 = extent(shape(kind, arrow, width, style))
    return u1 - u0, 2 * max(-v0, v1)


def extent(polys: list[np.ndarray]) -> tuple[float, float, float, float]:
    """``u_min, u_max, v_min, v_max`` of a shape."""
    pts = np.concatenate(polys)
    return float(pts[:, 0].min()), float(pts[:, 0].max()), float(pts[:, 1].min()), float(pts[:, 1].max())


def to_ego(polys: list[np.ndarray], position, heading: float) -> list[np.ndarray]:
    """The shape's polygons in the ego frame ``(K, 3)`` (on the road, z of ``position``)
    for a marking anchored at ``position`` whose road runs along ``heading`` (rad)."""
    c, s = math.cos(heading), math.sin(heading)
    R = np.array([[c, -s], [s, c]])
    x, y, z = (float(a) for a in position)
    return [np.column_stack((p @ R.T + (x, y), np.full(len(p), z))) for p in polys]


def raster(polys: list[np.ndarray], resolution: float, pad: float = 0.0) -> tuple[np.ndarray, float, float]:
    """A mask (rows along ``u``, columns along ``v``, float32 in 0..1) of the shape at
    ``resolution`` m per cell, and the ``(u, v)`` of cell ``[0, 0]``'s corner."""
    import cv2

    u0, u1, v0, v1 = extent(polys)
    u0, v0 = u0 - pad, v0 - pad
    rows, cols = int(math.ceil((u1 + pad - u0) / resolution)), int(math.ceil((v1 + pad - v0) / resolution))
    mask = np.zeros((rows, cols), np.uint8)
    pts = [np.round(((p - (u0, v0)) / resolution)[:, ::-1] * 16 - 8).astype(np.int32) for p in polys]
    cv2.fillPoly(mask, pts, 255, lineType=cv2.LINE_AA, shift=4)
    return mask.astype(np.float32) / 255.0, u0, v0
