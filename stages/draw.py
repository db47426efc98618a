"""Debug drawings shared by the object stages: labelled boxes and a bird's-eye view.

Convention: images BGR uint8, class colours from :mod:`twin.palette`; the bird's-eye view
uses :class:`twin.geometry.BevGrid` (far edge at the top, ego at the bottom centre, left of
the ego on the left).
"""

from __future__ import annotations

import cv2
import numpy as np

from twin.geometry import BevGrid
from twin.palette import class_color, to_bgr

FONT = cv2.FONT_HERSHEY_SIMPLEX


def box_xyxy(obj: dict) -> tuple[int, int, int, int]:
    b = obj["box"]
    return int(round(b["x1"])), int(round(b["y1"])), int(round(b["x2"])), int(round(b["y2"]))


def draw_boxes(image: np.ndarray, objects: list[dict], label, bottom_points: bool = False) -> np.ndarray:
    """Boxes coloured by class with ``label(obj)`` text; optionally the bottom-edge midpoint."""
    out = image.copy()
    for o in objects:
        if not o.get("box"):
            continue
        x1, y1, x2, y2 = box_xyxy(o)
        color = to_bgr(class_color(o.get("cls", "unknown")))
        cv2.rectangle(out, (x1, y1), (x2, y2), color, 2)
        cv2.putText(out, label(o), (x1, max(y1 - 4, 10)), FONT, 0.4, color, 1, cv2.LINE_AA)
        if bottom_points:
            cv2.circle(out, ((x1 + x2) // 2, y2), 4, (255, 255, 255), -1, cv2.LINE_AA)
            cv2.circle(out, ((x1 + x2) // 2, y2), 4, color, 1, cv2.LINE_AA)
    return out


def bev_view(objects: list[dict], grid: BevGrid = BevGrid(0.0, 60.0, -15.0, 15.0, 0.1),
             label=None) -> np.ndarray:
    """Top view of objects with a centre and size: yawed rectangles, 10 m range rings."""
    h, w = grid.shape
    img = np.full((h, w, 3), 28, np.uint8)
    for r in range(10, int(grid.x_max) + 1, 10):
        c = grid.to_bev(np.array([[r, grid.y_max]]))[0]
        row = int(round(c[1]))
        cv2.line(img, (0, row), (w - 1, row), (60, 60, 60), 1)
        cv2.putText(img, f"{r} m", (4, row - 3), FONT, 0.35, (120, 120, 120), 1, cv2.LINE_AA)
    ego = grid.to_bev(np.array([[0.0, 0.0]]))[0]
    cv2.drawMarker(img, (int(ego[0]), int(ego[1]) - 4), (255, 255, 255), cv2.MARKER_TRIANGLE_UP, 14, 2)
    for o in objects:
        if o.get("center") is None:
            continue
        cx, cy = o["center"][:2]
        length, width = (o.get("size") or [1.0, 1.0, 1.0])[:2]
        yaw = o.get("yaw") or 0.0
        c, s = np.cos(yaw), np.sin(yaw)
        corners = np.array([[cx + c * dx - s * dy, cy + s * dx + c * dy]
                            for dx, dy in ((length / 2, width / 2), (length / 2, -width / 2),
                                           (-length / 2, -width / 2), (-length / 2, width / 2))])
        pts = grid.to_bev(corners).round().astype(np.int32)
        color = to_bgr(class_color(o.get("cls", "unknown")))
        cv2.fillConvexPoly(img, pts, color, cv2.LINE_AA)
        v = o.get("velocity")
        if v is not None:
            tip = grid.to_bev(np.array([[cx + v[0], cy + v[1]]]))[0]
            base = grid.to_bev(np.array([[cx, cy]]))[0]
            cv2.arrowedLine(img, tuple(base.round().astype(int)), tuple(tip.round().astype(int)),
                            (255, 255, 255), 1, cv2.LINE_AA, tipLength=0.2)
        if label is not None:
            p = pts.max(axis=0)
            cv2.putText(img, label(o), (int(p[0]) + 3, int(p[1])), FONT, 0.35, color, 1, cv2.LINE_AA)
    return img
