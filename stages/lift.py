"""Lifting stage: 2D boxes to 3D positions on the ground plane.

The midpoint of a box's bottom edge is where the object meets the road; its ray meets
the ground plane (the road plane the ego stage measured this frame where it ran, else the
calibrated camera height and pitch). That point is the object's
*near* side, so the centre lies further along the viewing direction by the distance from
a box's surface to its centre along that ray (class size priors, object aligned with the
road). Traffic lights and signs hang at a mounting height instead of standing on the road.

Convention: ego frame (x forward, y left, z up, m); ``size`` = (length, width, height).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from twin.lifting import height_sigmas, lift_ground, lift_mounted, plane_pitch_sigma, size_priors
from twin.objects import rows
from twin.stage import Context, Stage, StageConfig, option
from twin.vocab import MOUNTING, VEHICLES, sign_height

from .draw import bev_view, draw_boxes


@dataclass
class LiftConfig(StageConfig):
    horizon_margin: float = option(4.0, 0)  # px below the horizon where ground projection starts to count
    pitch_sigma: float = option(0.015, 0)  # rad, road pitch relative to the calibrated plane (1-sigma)
    # vehicles share the frame's road pitch that their bottom edges and heights agree on (on
    # unrelated stills the calibrated plane is off by the body's pitch and the slope ahead);
    # people are left out: they stand on kerbs and pavements off the road's plane, and the
    # detector's person boxes disagree with their height prior (KITTI object: given the
    # vehicles' pitch, labelled people's range error grew 0.050 -> 0.055; pooled among
    # themselves, detected people's 0.107 -> 0.112)
    # only on unrelated stills: in a video the ego stage measures the road plane (smoothed
    # over frames) or the calibrated one holds still, while a pitch pooled from one frame's
    # few vehicles jitters their positions from frame to frame, which motion and tracking
    # read as speed (KITTI tracking motion --boxes gt: 0.918 with it, 0.937 without;
    # synthetic mono motion seed 3: 0.881 / 0.949)
    frame_pitch: bool = True
    pitch_spread: float = option(0.005, 0)  # rad, pitch scatter from one object's ground to the next's
    refine_size: bool = True  # scale the class prior's height/width from the box at its range
    light_height: float = option(MOUNTING["traffic_light"][0], gt=0)  # m above the road
    sign_height: float = option(MOUNTING["sign"][0], gt=0)


def _vec(a: np.ndarray) -> list[float]:
    return [round(float(x), 4) for x in a]


class Lift(Stage):
    """Ground-plane lifting of detections to 3D (bottom-edge midpoint, class size priors)."""

    name = "lift"
    Config = LiftConfig
    consumes = ("objects.box", "objects.cls")
    uses = ("objects.truncated", "traffic_lights.box", "signs.box", "signs.kind", "signs.unit", "ground")  # ground: the measured road plane
    provides = ("objects.center", "objects.size", "objects.confidence", "lifted",
                "traffic_lights.position", "signs.position")

    @property
    def needs_image(self) -> bool:
        return False  # only debug drawings look at it

    def process(self, ctx: Context) -> dict:
        c = self.config
        ground = ctx.product("ground")
        cam = ground.camera if ground is not None else ctx.calib.camera
        objs = ctx.objects
        objs = objs[objs.has("box")]
        pitch_sigma = plane_pitch_sigma(ground.pitch_sigma if ground is not None else None, c.pitch_sigma,
                                        c.pitch_spread)
        res = lift_ground(cam, objs.xyxy, size_priors(objs.cls), objs.flag("truncated"), c.horizon_margin,
                          c.refine_size, pitch_sigma, height_sigmas(objs.cls),
                          on_road=np.isin(objs.cls, list(VEHICLES)) if c.frame_pitch and ctx.frame.still else None,
                          pitch_spread=c.pitch_spread)
        centre, size = [_vec(x) for x in res["center"]], [_vec(x) for x in res["size"]]
        conf = [round(float(x), 3) for x in res["confidence"]]
        ctx.provide("lifted", replace(objs, fields=objs.fields | dict(
            center=centre, size=size, confidence=conf, near_depth=list(res["near_depth"]),
            near_sigma=list(res["near_sigma"]), ground_depth=list(res["ground_depth"]),
            ground_sigma=list(res["ground_sigma"]))))
        out = {"objects": rows(objs.key, center=centre, size=size, confidence=conf)}
        for key, mount in (("traffic_lights", c.light_height), ("signs", c.sign_height)):
            items = ctx.table(key)
            items = items[items.has("box")]
            if key == "signs":  # each kind's plate height
                part = np.array([sign_height(k or "unknown", u or "unknown")
                                 for k, u in zip(items.column("kind"), items.column("unit"))])
            else:
                part = MOUNTING["traffic_light"][1]
            pos, _ = lift_mounted(cam, items.xyxy, mount, part)
            out[key] = rows(items.key, position=[_vec(p) for p in pos])
        def shown() -> list[dict]:  # the lifted rows, built only when a debug image is drawn
            return [r | {"center": ctr, "size": sz, "confidence": cf}
                    for r, ctr, sz, cf in zip(objs.to_rows(), centre, size, conf)]

        if ctx.frame.load_image is not None:
            rng = lambda o: f"{o['cls']} {np.hypot(*o['center'][:2]):.1f} m"  # noqa: E731
            ctx.debug("bottom_points", lambda: draw_boxes(ctx.frame.image, shown(), rng, bottom_points=True))
        ctx.debug("bev", lambda: bev_view(shown(), label=lambda o: o["cls"]))
        return out
