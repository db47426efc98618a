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

The image says the same apart from any range: the lead's ``expansion``, how fast its image
grows (``d ln(scale) / dt``, 1/s), whose inverse is the time to contact. It is the scale
of the similarity of its own corners' tracks between the frames
(:func:`stages.box_carry.box_motion`), averaged over the last ``expansion_window`` s of
its track: a box edge that jumps (a bottom edge found lower, the range read 1.5 m nearer)
moves no corner, so a warning can ask both cues to agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twin.flowfield import grey
from twin.objects import box_array
from twin.path import in_path
from twin.stage import Context, Stage, StageConfig, option
from twin.vocab import ROAD_CLASSES

from .box_carry import box_motion, similarity_scale


@dataclass
class LeadConfig(StageConfig):
    half_width: float = option(1.5, gt=0)  # m either side of the driven arc where no ego lane is seen
    max_range: float = option(80.0, gt=0)  # m: objects farther ahead are not the lead
    min_closing: float = option(0.3, 0)  # m/s: slower closing has no time to collision
    expansion_window: float = option(0.5, gt=0)  # s of the lead's image growth averaged into its expansion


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
    uses = ("objects.center", "objects.size", "objects.velocity", "objects.track_id", "objects.box", "lanes", "ego")
    provides = ("lead",)
    needs_previous = True  # the lead's growth between the frames
    stateful = True  # ... averaged along its track

    def __init__(self, config: LeadConfig | None = None) -> None:
        super().__init__(config)
        self.track: int | None = None  # the last frame's lead track
        self.box: list | None = None  # ... its box
        self.rates: list = []  # (timestamp, d ln scale / dt) of that track

    def process(self, ctx: Context) -> dict:
        ego = ctx.get("ego") or ctx.frame.ego or {}
        rows = ctx.get("objects") or []
        lead = lead_object(rows, ctx.get("lanes") or [], ego, self.config)
        t = ctx.frame.timestamp
        tid = lead.get("track_id") if lead else None
        if tid is None or tid != self.track or ctx.previous is None:
            self.rates = []
        elif self.box is not None:
            M = box_motion(grey(ctx.previous.image), grey(ctx.frame.image), np.array(self.box))
            dt = t - ctx.previous.timestamp
            if M is not None and dt > 0:
                self.rates.append((t, float(np.log(similarity_scale(M))) / dt))
        self.rates = [(u, r) for u, r in self.rates if u > t - self.config.expansion_window - 1e-6]
        if lead is not None and self.rates:
            lead["expansion"] = round(float(np.mean([r for _, r in self.rates])), 4)
        box = next((r.get("box") for r in rows if lead is not None and r.get("key") == lead["object"]), None)
        self.track, self.box = tid, (box_array(box).tolist() if box and tid is not None else None)
        return {"lead": lead}

    def state_dict(self) -> dict:
        return {"track": self.track, "box": self.box, "rates": self.rates}

    def load_state(self, state: dict | None) -> None:
        state = state or {}
        self.track, self.box, self.rates = state.get("track"), state.get("box"), list(state.get("rates", []))
