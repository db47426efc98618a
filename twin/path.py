"""The ego path: where the ego will drive, for the lead and the events stages.

Convention: ego frame (x forward, y left, metres). The path is the ego lane where the lane
stage found both its lines: a point is in it when it lies between them at its distance.
Elsewhere (no lanes, or one line) it is a corridor ``half_width`` either side of the arc
the ego drives (curvature = yaw rate / speed, straight on without an ego motion).
"""

from __future__ import annotations

import numpy as np


def lane_y(points: list, x: np.ndarray) -> np.ndarray:
    """A lane line's y at ``x`` (its polyline, straight on along its ends' headings)."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    p = p[np.argsort(p[:, 0], kind="stable")]
    if len(p) < 2:
        return np.full(len(x), p[0, 1] if len(p) else np.nan)
    y = np.interp(x, p[:, 0], p[:, 1])
    k0 = (p[1, 1] - p[0, 1]) / max(p[1, 0] - p[0, 0], 1e-6)
    k1 = (p[-1, 1] - p[-2, 1]) / max(p[-1, 0] - p[-2, 0], 1e-6)
    y = np.where(x < p[0, 0], p[0, 1] + k0 * (x - p[0, 0]), y)
    return np.where(x > p[-1, 0], p[-1, 1] + k1 * (x - p[-1, 0]), y)


def in_path(xy: np.ndarray, lanes: list[dict], ego: dict, half_width: float) -> np.ndarray:
    """``(N,)`` bool: object centres ``(N, 2)`` inside the ego path (module docstring)."""
    side = {ln.get("side"): ln for ln in lanes if len(ln.get("points") or []) >= 2}
    x, y = xy[:, 0], xy[:, 1]
    if "ego_left" in side and "ego_right" in side:
        return (y <= lane_y(side["ego_left"]["points"], x)) & (y >= lane_y(side["ego_right"]["points"], x))
    speed, yaw_rate = ego.get("speed"), ego.get("yaw_rate")
    kappa = yaw_rate / speed if speed and yaw_rate is not None and speed > 1.0 else 0.0
    return np.abs(y - kappa * x * x / 2) <= half_width
