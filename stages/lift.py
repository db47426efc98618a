"""Lifting stage: 2D boxes to 3D positions on the ground plane.

The midpoint of a box's bottom edge is where the object meets the road; its ray meets
the ground plane (camera height and pitch from calibration). That point is the object's
*near* side, so the centre lies further along the viewing direction by the distance from
a box's surface to its centre along that ray (class size priors, object aligned with the
road). Traffic lights and signs hang at a mounting height instead of standing on the road.

Convention: ego frame (x forward, y left, z up, m); ``size`` = (length, width, height).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twin.geometry import Camera
from twin.stage import Context, Stage, StageConfig

from .draw import bev_view, draw_boxes

# length, width, height (m): KITTI class means where KITTI has the class
SIZE_PRIORS: dict[str, tuple[float, float, float]] = {
    "car": (3.9, 1.6, 1.53), "truck": (7.5, 2.5, 3.2), "bus": (11.0, 2.6, 3.2),
    "motorcycle": (2.0, 0.8, 1.5), "bicycle": (1.76, 0.6, 1.74), "person": (0.8, 0.6, 1.75),
    "cone": (0.3, 0.3, 0.7), "other": (1.0, 1.0, 1.0), "unknown": (1.0, 1.0, 1.0),
}
# relative spread of real heights within a class (trucks run from vans to box trucks)
HEIGHT_SIGMA: dict[str, float] = {"car": 0.08, "truck": 0.25, "bus": 0.1, "motorcycle": 0.15, "bicycle": 0.1,
                                  "person": 0.1, "cone": 0.1, "other": 0.4, "unknown": 0.4}
# centre height above the road (m) and the real height of the part seen (m)
MOUNTING = {"traffic_light": (5.0, 1.0), "sign": (2.2, 0.75)}


@dataclass
class LiftConfig(StageConfig):
    horizon_margin: float = 4.0  # px below the horizon where ground projection starts to count
    pitch_sigma: float = 0.015  # rad, road pitch relative to the calibrated plane (1-sigma)
    refine_size: bool = True  # scale the class prior's height/width from the box at its range
    light_height: float = MOUNTING["traffic_light"][0]
    sign_height: float = MOUNTING["sign"][0]


def height_sigmas(classes: list[str]) -> np.ndarray:
    return np.array([HEIGHT_SIGMA.get(c, HEIGHT_SIGMA["other"]) for c in classes])


def near_depth_from_height(box_h: np.ndarray, size: np.ndarray, fy: float, cam_height: float) -> np.ndarray:
    """Depth of a road-aligned box's near face from its 2D box height (pinhole).

    The box bottom is the near bottom edge; its top is the far top edge for objects lower
    than the camera (seen from above) and the near top edge for taller ones, so
    ``box_h = fy·(hc/Zn - (hc - H)/(Zn + L))`` or ``fy·H/Zn``; solved by fixed-point steps.
    """
    box_h = np.maximum(box_h, 1.0)
    length, height = size[:, 0], size[:, 2]
    z = fy * height / box_h
    low = height < cam_height
    for _ in range(4):
        z_low = fy * (cam_height - (cam_height - height) * z / (z + length)) / box_h
        z = np.where(low, z_low, fy * height / box_h)
    return z


def lift_ground(camera: Camera, boxes: np.ndarray, sizes: np.ndarray, truncated: np.ndarray,
                horizon_margin: float = 4.0, refine_size: bool = True, pitch_sigma: float = 0.015,
                height_sigma: float | np.ndarray = 0.08, border: float = 2.0, extra_z: np.ndarray | None = None,
                extra_sigma: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """3D centres ``(N, 3)``, sizes ``(N, 3)``, confidences ``(N,)``, the camera depth
    of the near face ``near_depth (N,)`` of road objects and its expected error
    ``near_sigma (N,)`` (m).

    Each object is a box of its class size aligned with the road. The depth of its near
    face comes from two cues fused by their expected errors: the bottom edge on the ground
    plane (a road-pitch error ``pitch_sigma`` rad moves it by about ``Z²·σ/h``) and the box
    height against the class height (relative error ``height_sigma``). A box cut by the
    image bottom or sitting at the horizon has no ground cue; one cut at the top no height
    cue. ``extra_z`` / ``extra_sigma`` add a measured near-face depth (e.g. stereo; NaN
    where missing) to the fusion. The lateral position comes from the box's left and right edges, which are the
    box's outermost corners (near or far, depending on the side), using only edges not cut
    by the image border. The centre is then half a length beyond the near face.
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    sizes = np.asarray(sizes, np.float64).reshape(-1, 3).copy()
    truncated = np.asarray(truncated, bool).reshape(-1)
    n = len(boxes)
    if n == 0:
        return {"center": np.zeros((0, 3)), "size": np.zeros((0, 3)), "confidence": np.zeros(0),
                "near_depth": np.zeros(0), "near_sigma": np.zeros(0)}
    k = camera.intrinsics
    hc = camera.height
    x1, y1, x2, y2 = boxes.T
    mid = (x1 + x2) / 2
    ground, hit = camera.pixel_to_ground(np.column_stack((mid, y2)))
    below = y2 - camera.horizon_v()
    use_ground = hit & (below > horizon_margin) & (y2 < k.height - border)
    use_height = y1 > border

    box_h = y2 - y1
    z_h = near_depth_from_height(box_h, sizes, k.fy, hc)
    z_g = camera.ego_to_cam(np.where(use_ground[:, None], ground, 0.0))[:, 2]
    var_g = (z_g**2 * pitch_sigma / hc) ** 2 + (0.02 * z_g) ** 2
    var_h = (height_sigma * z_h) ** 2
    w_g = np.where(use_ground, 1.0 / np.maximum(var_g, 1e-9), 0.0)
    w_h = np.where(use_height | ~use_ground, 1.0 / var_h, 0.0)
    z_sum, w_sum = np.where(use_ground, z_g, 0.0) * w_g + z_h * w_h, w_g + w_h
    if extra_z is not None:
        ok = np.isfinite(extra_z) & np.isfinite(extra_sigma) & (np.nan_to_num(extra_sigma) > 0)
        w_x = np.where(ok, 1.0 / np.where(ok, extra_sigma, 1.0) ** 2, 0.0)
        z_sum, w_sum = z_sum + np.where(ok, extra_z, 0.0) * w_x, w_sum + w_x
    z_near = z_sum / w_sum

    length, width = sizes[:, 0], sizes[:, 1]
    # tangent of the viewing angle of each box edge (undistorted), then the lateral position
    # of the box side that edge touches: the near corner if the side faces away from the axis
    tl = camera.pixel_to_ray(np.column_stack((x1, y2)))
    tr = camera.pixel_to_ray(np.column_stack((x2, y2)))
    tan_l, tan_r = tl[:, 0] / tl[:, 2], tr[:, 0] / tr[:, 2]
    z_far = z_near + length
    x_left = tan_l * np.where(tan_l < 0, z_near, z_far) + width / 2
    x_right = tan_r * np.where(tan_r > 0, z_near, z_far) - width / 2
    ok_l, ok_r = x1 > border, x2 < k.width - border
    x_c = np.where(ok_l & ok_r, (x_left + x_right) / 2, np.where(ok_l, x_left, np.where(ok_r, x_right,
                   tan_l * z_near / 2 + tan_r * z_near / 2)))
    z_c = z_near + length / 2
    # camera-frame height of the ground under (x_c, z_c): on the plane ego z = 0
    R = camera.R
    y_g = -(camera.t[2] + R[2, 0] * x_c + R[2, 2] * z_c) / R[2, 1]
    foot = camera.cam_to_ego(np.column_stack((x_c, y_g, z_c)))

    if refine_size:
        # box height at the fused depth gives the object's height, within reason
        h_obs = box_h * z_near / k.fy
        sizes[:, 2] = np.where(use_ground & use_height,
                               np.clip(h_obs, 0.75 * sizes[:, 2], 1.35 * sizes[:, 2]), sizes[:, 2])
    centre = np.column_stack((foot[:, :2], sizes[:, 2] / 2))
    near_sigma = 1.0 / np.sqrt(w_sum)
    conf = np.clip(1.0 - near_sigma / z_near / 0.25, 0.05, 1.0) * np.where(truncated, 0.6, 1.0)
    return {"center": centre, "size": sizes, "confidence": conf, "near_depth": z_near, "near_sigma": near_sigma}


def lift_mounted(camera: Camera, boxes: np.ndarray, mount_height: float, part_height: float) -> tuple[np.ndarray, np.ndarray]:
    """Centres ``(N, 3)`` and confidences of lights/signs: the box centre's ray meets the
    plane ``z = mount_height``; where that is ill-conditioned (the ray runs nearly level
    with the plane) the range comes from the part's real height instead."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    if len(boxes) == 0:
        return np.zeros((0, 3)), np.zeros(0)
    k = camera.intrinsics
    centre_px = np.column_stack(((boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2))
    pts, hit = camera.pixel_to_ground(centre_px, z=mount_height)
    rays = camera.pixel_to_ray(centre_px)
    depth_size = k.fy * part_height / np.maximum(boxes[:, 3] - boxes[:, 1], 1.0)
    by_size = camera.cam_to_ego(rays / rays[:, 2:3] * depth_size[:, None])
    rng_plane = np.linalg.norm(np.where(hit[:, None], pts, 0.0)[:, :2] - camera.t[:2], axis=1)
    # trust the plane while it gives no more than twice the size-based range
    rng_size = np.linalg.norm(by_size[:, :2] - camera.t[:2], axis=1)
    good = hit & (rng_plane < 2.0 * rng_size) & (rng_plane > 0.5 * rng_size)
    return np.where(good[:, None], pts, by_size), np.where(good, 0.8, 0.3)


def _vec(a: np.ndarray) -> list[float]:
    return [round(float(x), 4) for x in a]


class Lift(Stage):
    """Ground-plane lifting of detections to 3D (bottom-edge midpoint, class size priors)."""

    name = "lift"
    Config = LiftConfig
    requires = ("detect",)

    @property
    def needs_image(self) -> bool:
        return False  # only debug drawings look at it

    def process(self, ctx: Context) -> dict:
        c = self.config
        cam = ctx.calib.camera
        objects = [dict(o) for o in ctx.get("objects", [])]
        lifted = [o for o in objects if o.get("box")]
        boxes = np.array([[o["box"][k] for k in ("x1", "y1", "x2", "y2")] for o in lifted]).reshape(-1, 4)
        sizes = np.array([SIZE_PRIORS.get(o["cls"], SIZE_PRIORS["other"]) for o in lifted]).reshape(-1, 3)
        trunc = np.array([bool(o.get("truncated")) for o in lifted], bool)
        res = lift_ground(cam, boxes, sizes, trunc, c.horizon_margin, c.refine_size, c.pitch_sigma,
                          height_sigmas([o["cls"] for o in lifted]))
        for o, ctr, sz, conf in zip(lifted, res["center"], res["size"], res["confidence"]):
            o.update(center=_vec(ctr), size=_vec(sz), yaw=0.0, confidence=round(float(conf), 3))
        out = {"objects": objects}
        for key, mount, part in (("traffic_lights", c.light_height, MOUNTING["traffic_light"][1]),
                                 ("signs", c.sign_height, MOUNTING["sign"][1])):
            items = [dict(x) for x in ctx.get(key, [])]
            b = np.array([[x["box"][k] for k in ("x1", "y1", "x2", "y2")] for x in items]).reshape(-1, 4)
            pos, _ = lift_mounted(cam, b, mount, part)
            for x, p in zip(items, pos):
                x["position"] = _vec(p)
            out[key] = items
        if ctx.frame.load_image is not None:
            rng = lambda o: f"{o['cls']} {np.hypot(*o['center'][:2]):.1f} m" if o.get("center") else o["cls"]  # noqa: E731
            ctx.debug("bottom_points", lambda: draw_boxes(ctx.frame.image, objects, rng, bottom_points=True))
        ctx.debug("bev", lambda: bev_view(objects, label=lambda o: o["cls"]))
        return out
