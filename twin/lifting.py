"""Ground-plane lifting: 2D boxes to 3D positions, and the error model of the result.

The midpoint of a box's bottom edge is where the object meets the road; its ray meets
the ground plane (camera height and pitch from calibration). That point is the object's
*near* side, so the centre lies further along the viewing direction by the distance from
a box's surface to its centre along that ray (class size priors, object aligned with the
road). Traffic lights and signs hang at a mounting height instead of standing on the road.

Used by the lift stage and by every stage that needs to know how a lifted range errs
(stereo gates its box depths by it, motion and tracking weigh positions by it).

Convention: ego frame (x forward, y left, z up, m); camera frame OpenCV; ``size`` =
(length, width, height) m; boxes xyxy px.
"""

from __future__ import annotations

import math

import numpy as np

from .geometry import Camera
from .vocab import HEIGHT_SIGMA, size_prior


def size_priors(classes) -> np.ndarray:
    """Class size priors ``(N, 3)`` (length, width, height, m)."""
    return np.array([size_prior(c) for c in classes], np.float64).reshape(-1, 3)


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


def ground_heights(camera: Camera, boxes: np.ndarray, horizon_margin: float = 4.0,
                   border: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """The height (m) each box would have standing on the road where its bottom edge
    meets it (``box height x depth / fy``), and whether that can be told: the bottom edge
    is inside the image and below the horizon. A box whose height is impossible for its
    class is not that object (a bus on a building, a car in a wall)."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    k = camera.intrinsics
    x1, y1, x2, y2 = boxes.T
    ground, hit = camera.pixel_to_ground(np.column_stack(((x1 + x2) / 2, y2)))
    told = hit & (y2 - camera.horizon_v() > horizon_margin) & (y2 < k.height - border)
    z = camera.ego_to_cam(np.where(told[:, None], ground, 0.0))[:, 2]
    return np.where(told, (y2 - y1) * z / k.fy, np.nan), told


def occluded_bottom(boxes: np.ndarray, margin: float = 2.0) -> np.ndarray:
    """Per box: its bottom-edge midpoint lies inside another box whose bottom is lower
    by more than ``margin`` px (a nearer object hides where it meets the road)."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    u, v = (b[:, 0] + b[:, 2]) / 2, b[:, 3]
    inside = (b[None, :, 0] <= u[:, None]) & (u[:, None] <= b[None, :, 2]) & \
             (b[None, :, 1] <= v[:, None]) & (v[:, None] <= b[None, :, 3]) & (b[None, :, 3] > v[:, None] + margin)
    np.fill_diagonal(inside, False)
    return inside.any(axis=1)


def plane_pitch_sigma(measured: float | None, calibrated: float, spread: float) -> float:
    """The error (rad) of the road's pitch under an object: the calibrated plane's
    ``calibrated`` (the body's pitch and the slope ahead), or on a plane measured this
    drive with an error ``measured``, that and ``spread``, the road's own scatter from
    the ground under one object to the next (KITTI object labels: 0.005 rad about the
    mean of the frame's others, 0.015 about the calibrated plane)."""
    return calibrated if measured is None else min(math.hypot(measured, spread), calibrated)


def ground_depth(camera: Camera, uv: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """Camera depth where each pixel's ray meets the road plane of a camera pitched down
    by ``pitch`` (rad, one per pixel) more than calibrated; NaN at or above the horizon."""
    rays = camera.pixel_to_ray(uv)
    ego = rays @ camera.R.T
    down = -np.sin(pitch) * ego[:, 0] + np.cos(pitch) * ego[:, 2]  # vertical part, turned about ego y
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -camera.t[2] / down
    return np.where(np.isfinite(t) & (t > 0), t * rays[:, 2], np.nan)


def road_pitch(camera: Camera, boxes: np.ndarray, z_h: np.ndarray, height_sigma: float | np.ndarray,
               told: np.ndarray, prior_sigma: float, spread: float, box_sigma: float = 1.5,
               huber: float = 2.0, step: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Pitch of the road under each object against the calibrated plane (rad, > 0: the
    camera looks more steeply down at it), from *the other* objects of the frame, and its
    error (rad), both ``(N,)``.

    An object whose bottom edge and height can both be ``told`` says which pitch makes its
    bottom-edge depth meet its height depth: in inverse depth the ground cue is linear in
    the pitch, so that pitch is the gap over the slope; its error is the height cue's
    (class ``height_sigma``), the bottom edge's (``box_sigma`` px) and ``spread``, the
    road's own scatter from one object to the next (no road is a plane; ground under each).
    The prior ``N(0, prior_sigma²)`` splits into that scatter and a part the frame shares
    (the body's pitch, a slope ahead); the shared part is pooled by inverse variance with
    Huber weights (an object ``huber`` sigmas off counts less: a van taken for a car, an
    occluded bottom edge) and each object is left out of its own pool, so that its height
    cue is not counted twice. Alone, an object keeps the calibrated plane and ``prior_sigma``."""
    n = len(boxes)
    uv = np.column_stack(((boxes[:, 0] + boxes[:, 2]) / 2, boxes[:, 3]))
    u0 = 1.0 / ground_depth(camera, uv, np.zeros(n))
    slope = (1.0 / ground_depth(camera, uv, np.full(n, step)) - u0) / step
    ok = told & np.isfinite(u0) & np.isfinite(slope) & (slope > 0)
    u0, slope = np.where(ok, u0, 0.0), np.where(ok, slope, 1.0)
    u_h = 1.0 / z_h
    theta = np.where(ok, (u_h - u0) / slope, 0.0)
    var = ((height_sigma * u_h) ** 2 + (0.02 * u0) ** 2) / slope**2 + (box_sigma / camera.intrinsics.fy) ** 2 + spread**2
    info = np.where(ok, 1.0 / var, 0.0)
    prior_info = 1.0 / max(prior_sigma**2 - spread**2, 1e-12)
    w = np.ones(n)
    for _ in range(5):  # iteratively reweighted about the pooled estimate
        a, b = prior_info + np.sum(w * info), np.sum(w * info * theta)
        r = np.abs(theta - b / a) * np.sqrt(info)
        w = np.where(r > huber, huber / np.maximum(r, 1e-12), 1.0)
    a_out = a - w * info
    return (b - w * info * theta) / a_out, np.sqrt(1.0 / a_out + spread**2)


def lift_ground(camera: Camera, boxes: np.ndarray, sizes: np.ndarray, truncated: np.ndarray,
                horizon_margin: float = 4.0, refine_size: bool = True, pitch_sigma: float = 0.015,
                height_sigma: float | np.ndarray = 0.08, border: float = 2.0, extra_z: np.ndarray | None = None,
                extra_sigma: np.ndarray | None = None, on_road: np.ndarray | None = None,
                pitch_spread: float = 0.005) -> dict[str, np.ndarray]:
    """3D centres ``(N, 3)``, sizes ``(N, 3)``, confidences ``(N,)``, the camera depth
    of the near face ``near_depth (N,)`` of road objects and its expected error
    ``near_sigma (N,)`` (m), and the ground cue alone: ``ground_depth (N,)`` (NaN where
    there is none) and its expected error ``ground_sigma (N,)`` (m; it errs apart from the
    class size prior, so a track can measure its scale error of lifting against it).

    Each object is a box of its class size aligned with the road. The depth of its near
    face comes from two cues fused by their expected errors: the bottom edge on the ground
    plane (a road-pitch error ``pitch_sigma`` rad moves it by about ``Z²·σ/h``) and the box
    height against the class height (relative error ``height_sigma``). A box cut by the
    image bottom or sitting at the horizon has no ground cue; one cut at the top no height
    cue. ``extra_z`` / ``extra_sigma`` add a measured near-face depth (e.g. stereo; NaN
    where missing) to the fusion. Objects ``on_road`` (a mask: vehicles; None: none) share
    the road's pitch of the frame (:func:`road_pitch`, ``pitch_spread`` its scatter between
    objects): their ground cue uses the pitch the others' cues agree on. The lateral position comes from the box's left and right edges, which are the
    box's outermost corners (near or far, depending on the side), using only edges not cut
    by the image border. The centre is then half a length beyond the near face.
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    sizes = np.asarray(sizes, np.float64).reshape(-1, 3).copy()
    truncated = np.asarray(truncated, bool).reshape(-1)
    n = len(boxes)
    if n == 0:
        return {"center": np.zeros((0, 3)), "size": np.zeros((0, 3)), "confidence": np.zeros(0),
                "near_depth": np.zeros(0), "near_sigma": np.zeros(0), "ground_depth": np.zeros(0),
                "ground_sigma": np.zeros(0)}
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
    if on_road is not None and on_road.any():
        road = np.asarray(on_road, bool).reshape(-1)
        told = road & use_ground & use_height & ~occluded_bottom(boxes)  # a hidden bottom is no ground contact
        pitch, sigma = road_pitch(camera, boxes, z_h, height_sigma, told, pitch_sigma, pitch_spread)
        pitch, pitch_sigma = np.where(road, pitch, 0.0), np.where(road, sigma, pitch_sigma)
        z_p = ground_depth(camera, np.column_stack((mid, y2)), pitch)
        use_ground &= np.isfinite(z_p)  # a bottom edge at the horizon the pitch moved
        z_g = np.where(use_ground, z_p, z_g)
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
    return {"center": centre, "size": sizes, "confidence": conf, "near_depth": z_near, "near_sigma": near_sigma,
            "ground_depth": np.where(use_ground, z_g, np.nan), "ground_sigma": np.sqrt(var_g)}


def lift_mounted(camera: Camera, boxes: np.ndarray, mount_height: float, part_height: float | np.ndarray,
                 mount_sigma: float = 0.4, size_sigma: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    """Centres ``(N, 3)`` and confidences of lights/signs from two cues, each with its error:

    - the box centre's ray meets the plane ``z = mount_height``: its range error is
      ``mount_sigma`` (real mounting heights vary) over the height of that plane above the
      camera, so the cue is sharp for a light high above and useless for a sign at the
      camera's own height;
    - the part's real height ``part_height`` (m, one or ``(N,)``) over the box's: its
      range error is ``size_sigma`` of it (real plates vary), and one pixel of the box.

    The range is their inverse-variance mean along the centre's ray (the size cue alone
    where the ray misses the plane); the confidence falls with the fused relative error."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    if len(boxes) == 0:
        return np.zeros((0, 3)), np.zeros(0)
    k = camera.intrinsics
    centre_px = np.column_stack(((boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2))
    pts, hit = camera.pixel_to_ground(centre_px, z=mount_height)
    rays = camera.pixel_to_ray(centre_px)
    box_h = np.maximum(boxes[:, 3] - boxes[:, 1], 1.0)
    depth_size = k.fy * np.broadcast_to(np.asarray(part_height, np.float64), len(boxes)) / box_h
    by_size = camera.cam_to_ego(rays / rays[:, 2:3] * depth_size[:, None])
    origin = camera.t[:2]
    r_size = np.linalg.norm(by_size[:, :2] - origin, axis=1)
    var_size = (r_size * np.hypot(size_sigma, 1.0 / box_h)) ** 2
    r_plane = np.linalg.norm(np.where(hit[:, None], pts, 0.0)[:, :2] - origin, axis=1)
    rise = abs(mount_height - float(camera.t[2]))
    var_plane = np.where(hit, (r_plane * mount_sigma / max(rise, 1e-3)) ** 2, np.inf)
    w_plane = np.where(hit, 1.0 / np.maximum(var_plane, 1e-12), 0.0)
    w_size = 1.0 / np.maximum(var_size, 1e-12)
    r = (w_plane * r_plane + w_size * r_size) / (w_plane + w_size)
    centre = origin + (by_size[:, :2] - origin) * (r / np.maximum(r_size, 1e-9))[:, None]
    z = camera.t[2] + (by_size[:, 2] - camera.t[2]) * r / np.maximum(r_size, 1e-9)
    rel = 1.0 / np.sqrt(w_plane + w_size) / np.maximum(r, 1e-9)
    return np.column_stack((centre, z)), np.clip(1.0 - rel / 0.5, 0.05, 1.0)


def measurement_cov(xy: np.ndarray, origin: np.ndarray, rel_sigma: float, confidence: float = 1.0) -> np.ndarray:
    """2x2 covariance of a lifted ground point: long along the viewing ray (range error
    grows with range), narrow across it, inflated where lifting had little to go on
    (truncated boxes, objects at the horizon: low ``confidence``)."""
    d = xy - origin
    r = max(float(np.linalg.norm(d)), 1.0)
    u = d / r
    inflate = 1.0 / max(confidence, 0.1)
    s_r = (0.2 + rel_sigma * r) * inflate
    s_t = (0.1 + 0.005 * r) * inflate
    R = np.array([[u[0], -u[1]], [u[1], u[0]]])
    return R @ np.diag([s_r**2, s_t**2]) @ R.T
