"""Lead stage: the nearest road user in the ego's path, with its gap, closing speed and
time to collision.

Convention: ego frame (x forward, y left, metres), speeds m/s, times s.

The ego path is :func:`twin.path.in_path`'s: the ego lane where the lane stage found both
its lines, else a corridor ``half_width`` either side of the arc the ego drives. The lead is the road object (vehicles,
two-wheelers, people) in the path with the smallest gap: its centre's x less half its
length, the distance from the ego origin (on the ground below the camera) to its rear.
Its closing speed is the ego speed less the object's world velocity along x (positive
when the gap shrinks; unknown without both), and its time to collision the gap over that
speed when it closes faster than ``min_closing``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twin.path import in_path
from twin.stage import Context, Stage, StageConfig, option
from twin.vocab import ROAD_CLASSES


@dataclass
class LeadConfig(StageConfig):
    half_width: float = option(1.5, gt=0)  # m either side of the driven arc where no ego lane is seen
    max_range: float = option(80.0, gt=0)  # m: objects farther ahead are not the lead
    min_closing: float = option(0.3, 0)  # m/s: slower closing has no time to collision


def lead_object(rows: list[dict], lanes: list[dict], ego: dict, c: LeadConfig) -> dict | None:
    """The lead (a ``twin.schema.Lead`` document) among the scene's object rows, or None."""
    cand = [r for r in rows if r.get("cls") in ROAD_CLASSES and r.get("center") and r.get("size")]
    if not cand:
        return None
    xy = np.array([r["center"][:2] for r in cand], np.float64)
    gap = xy[:, 0] - np.array([r["size"][0] for r in cand]) / 2
    ok = in_path(xy, lanes, ego, c.half_width) & (gap > 0) & (xy[:, 0] <= c.max_range)
    if not ok.any():
        return None
    i = int(np.flatnonzero(ok)[np.argmin(gap[ok])])
    r = cand[i]
    closing = None
    if ego.get("speed") is not None and r.get("velocity") is not None:
        closing = float(ego["speed"] - r["velocity"][0])
    ttc = float(gap[i] / closing) if closing is not None and closing > c.min_closing else None
    return {"object": int(r["key"]), "track_id": r.get("track_id"), "cls": r["cls"],
            "distance": round(float(gap[i]), 3), "lateral": round(float(xy[i, 1]), 3),
            "closing_speed": None if closing is None else round(closing, 3),
            "ttc": None if ttc is None else round(ttc, 3)}


class Lead(Stage):
    """The lead: nearest road user in the ego lane (or the driven arc), its gap, closing speed and time to collision."""

    name = "lead"
    Config = LeadConfig
    uses = ("objects.center", "objects.size", "objects.velocity", "objects.track_id", "lanes", "ego")
    provides = ("lead",)

    @property
    def needs_image(self) -> bool:
        return False

    def process(self, ctx: Context) -> dict:
        ego = ctx.get("ego") or ctx.frame.ego or {}
        return {"lead": lead_object(ctx.get("objects") or [], ctx.get("lanes") or [], ego, self.config)}
