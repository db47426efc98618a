"""Flow evidence about a box: helpers of the motion stage (no stage).

Inside a box, with road pixels ignored: the Einstein Vision report's relative flow
``V_B − E`` and direction ``θ = atan2(−v_r, u_r)``; the median Sampson distance to the
background's fundamental matrix; and, with depth and ego motion, a fit of the object's
metric displacement in the world between the frames (:func:`fit_displacement`), with its
covariance. That catches what the Sampson distance cannot: vehicles moving along the
epipolar lines, e.g. a slow car ahead driving with the ego. The flow there comes from
Lucas-Kanade tracks of the box's corners (:func:`box_tracks`) where there are enough:
dense flow on a weakly textured body is pulled towards its surroundings.

Convention: as :mod:`twin.flowfield` (flow from the previous to the current frame in
full-resolution px, boxes xyxy px, ego frame x forward, y left, m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from twin.flowfield import EgoMotion, road_mask, sample_flow, sampson_distance, static_flow
from twin.geometry import Camera


@dataclass
class BoxMotion:
    """Flow evidence about one box."""

    n: int  # flow samples used (road pixels excluded)
    mean_flow: np.ndarray  # V_B, px per frame
    relative_flow: np.ndarray  # V_B - E (the report's relative motion), px per frame
    direction: float | None  # θ = atan2(-v_r, u_r) of the residual flow, rad (image, up positive)
    sampson: float | None  # median Sampson distance (px²) to the background model
    residual: np.ndarray | None = None  # median flow minus the static prediction, px (needs depth + ego)
    displacement: np.ndarray | None = None  # world displacement over the frame pair (ego x, y, m)
    displacement_cov: np.ndarray | None = None  # 2x2
    extra: dict = field(default_factory=dict)


def box_samples(box, width: int, height: int, step: float = 4.0, max_side: int = 9,
                shrink: float = 0.1) -> np.ndarray:
    """Sample pixels inside the box (shrunk by ``shrink`` of its size on each side, so the
    edges, where background shows, are left out), at most ``max_side`` per side."""
    x1, y1, x2, y2 = (float(c) for c in box)
    w, h = x2 - x1, y2 - y1
    x1, x2 = max(x1 + shrink * w, 0.0), min(x2 - shrink * w, width - 1.0)
    y1, y2 = max(y1 + shrink * h, 0.0), min(y2 - shrink * h, height - 1.0)
    if x2 < x1 or y2 < y1:
        return np.zeros((0, 2))
    nu = int(np.clip(round((x2 - x1) / step) + 1, 2, max_side))
    nv = int(np.clip(round((y2 - y1) / step) + 1, 2, max_side))
    uu, vv = np.meshgrid(np.linspace(x1, x2, nu), np.linspace(y1, y2, nv))
    return np.column_stack((uu.ravel(), vv.ravel()))


def box_tracks(cur: np.ndarray, prev: np.ndarray, boxes, flow: np.ndarray, scale: float, max_corners: int = 25,
               quality: float = 0.02, min_distance: int = 3, win: int = 11, shrink: float = 0.1,
               fb_max: float | None = 0.3, levels: int = 1, iters: int = 10) -> list[tuple[np.ndarray, np.ndarray]]:
    """Flow at the corners inside each of ``boxes (N, 4)`` (shrunk by ``shrink`` on each
    side): Shi-Tomasi corners of the current grey image, tracked into the previous one by
    Lucas-Kanade started at the dense ``flow`` (so one pyramid level above the image does), kept where the
    track back returns within ``fb_max`` px (None: no check). Returns per box pixels ``uv (n, 2)`` and flow
    ``vec (n, 2)`` (module convention). Each box is tracked in crops of the two images
    around it (an image pyramid of the whole frame per box would cost more than the rest).

    Dense flow on a weakly textured body (flat paint, the low-poly synthetic cars) takes
    much of its value from the surroundings; at the object's own corners (windows, lamps,
    wheels, its outline) the flow is its own."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    H, W = cur.shape[:2]
    lk = dict(winSize=(win, win), maxLevel=levels, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
              criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, iters, 0.01))
    empty = (np.zeros((0, 2)), np.zeros((0, 2)))
    out = []
    for x1, y1, x2, y2 in boxes:
        w, h = x2 - x1, y2 - y1
        a, b = int(max(x1 + shrink * w, 0)), int(max(y1 + shrink * h, 0))
        c, d = int(min(x2 - shrink * w, W - 1)) + 1, int(min(y2 - shrink * h, H - 1)) + 1
        p = cv2.goodFeaturesToTrack(cur[b:d, a:c], max_corners, quality, min_distance,
                                    blockSize=3) if c - a >= 6 and d - b >= 6 else None
        if p is None:
            out.append(empty)
            continue
        p = p.reshape(-1, 2) + np.float32([a, b])
        guess = p - sample_flow(flow, p, scale)
        # a crop that holds the corners, their guesses and the search window around them
        m = (1 << levels) * win
        lo = np.floor(np.minimum(p.min(axis=0), guess.min(axis=0)) - m).clip(0).astype(int)
        hi = np.ceil(np.maximum(p.max(axis=0), guess.max(axis=0)) + m).astype(int) + 1
        hi = np.minimum(hi, [W, H])
        if (hi - lo < 8).any():
            out.append(empty)
            continue
        ca, cb = cur[lo[1]:hi[1], lo[0]:hi[0]], prev[lo[1]:hi[1], lo[0]:hi[0]]
        p0 = (p - lo).reshape(-1, 1, 2).astype(np.float32)
        q, st, _ = cv2.calcOpticalFlowPyrLK(ca, cb, p0, (guess - lo).reshape(-1, 1, 2).astype(np.float32), **lk)
        ok = st.ravel() == 1
        if fb_max is not None:
            back, st2, _ = cv2.calcOpticalFlowPyrLK(cb, ca, q, p0.copy(), **lk)
            ok &= (st2.ravel() == 1) & (np.linalg.norm((back - p0).reshape(-1, 2), axis=1) < fb_max)
        uv = p[ok].astype(np.float64)
        out.append((uv, uv - (q.reshape(-1, 2)[ok] + lo)))
    return out


def cuboid_depth(camera: Camera, uv: np.ndarray, center, size, yaw: float = 0.0) -> np.ndarray:
    """Camera depth where the rays of pixels ``uv`` first meet a road-aligned 3D box
    (ego-frame ``center``, ``size`` = length, width, height, heading ``yaw``); NaN where
    they miss it (slab method)."""
    rays = camera.pixel_to_ray(uv)  # unit, camera frame
    d = rays @ camera.R.T  # ego frame
    c, s_ = math.cos(yaw), math.sin(yaw)
    Rb = np.array([[c, s_, 0.0], [-s_, c, 0.0], [0.0, 0.0, 1.0]])  # ego -> box axes
    o = Rb @ (camera.t - np.asarray(center, np.float64))
    db = d @ Rb.T
    half = np.asarray(size, np.float64) / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - o) / db
        t2 = (half - o) / db
    tn = np.nanmax(np.minimum(t1, t2), axis=1)
    tf = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (tn <= tf) & (tf > 0) & np.isfinite(tn)
    return np.where(hit, np.maximum(tn, 0.0) * rays[:, 2], np.nan)


def fit_displacement(uv: np.ndarray, vec: np.ndarray, camera: Camera, motion: EgoMotion, depth,
                     iters: int = 5, correlation: float = 4.0, sigma_min: float = 0.35, bias_px: float = 0.0
                     ) -> tuple[np.ndarray, np.ndarray, float] | None:
    """World displacement ``D = (dx, dy)`` (current ego axes, m) of a rigid object seen at
    pixels ``uv`` with flow ``vec`` at camera depths ``depth`` (one or per pixel): Gauss-Newton on
    ``x_prev = π(R·(X − D) + t)`` with Huber, then Tukey weights (what does not move with
    the object, background showing inside the box, is rejected). Returns ``D``, its
    covariance and the residual scale (px, at least ``sigma_min``: the flow's own noise).

    The covariance is the fit noise times ``correlation`` (neighbouring flow samples are
    not independent) plus the effect of a flow error common to the whole box, ``bias_px``
    px in u and v (dense flow pulls a weakly textured body towards its surroundings; no
    number of samples averages that away): ``σ_b²·G·Gᵀ`` with ``G`` the fit's response to
    a uniform shift of all the flow vectors."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    n = len(uv)
    if n < 4:
        return None
    k = camera.intrinsics
    x0 = (uv - np.asarray(vec, np.float64).reshape(-1, 2)).reshape(-1)
    z1 = np.broadcast_to(np.asarray(depth, np.float64), (n,))
    X1 = np.column_stack(((uv[:, 0] - k.cx) / k.fx, (uv[:, 1] - k.cy) / k.fy, np.ones(n))) * z1[:, None]
    B = motion.R @ camera.R.T[:, :2]  # X_prev = X1·Rᵀ + t − B·D: d X_prev / d D (ego x, y) is −B
    X1p = X1 @ motion.R.T + motion.t
    f = np.array([k.fx, k.fy])
    c0 = np.array([k.cx, k.cy])
    D = np.zeros(2)
    w = np.ones(2 * n)
    sigma = 1.0
    J = np.empty((n, 2, 2))
    for it in range(iters):
        Xp = X1p - B @ D
        iz = 1.0 / np.maximum(Xp[:, 2], 1e-6)
        xn = Xp[:, :2] * iz[:, None]  # normalised image coordinates
        r = x0 - (xn * f + c0).reshape(-1)
        # d proj / d Xp chained with d Xp / d D = −B: rows u, v per sample
        fi = f * iz[:, None]
        J[:, 0] = fi[:, :1] * (xn[:, :1] * B[2] - B[0])
        J[:, 1] = fi[:, 1:] * (xn[:, 1:] * B[2] - B[1])
        Jf = J.reshape(-1, 2)
        if it == 0:
            r2 = r.reshape(-1, 2)
            sigma = max(1.4826 * float(np.median(np.abs(r2 - np.median(r2, axis=0)))), sigma_min)
        else:
            sigma = max(1.4826 * float(np.median(np.abs(r))), sigma_min)
            u = np.minimum(np.abs(r) / (4.685 * sigma), 1.0)
            w = (1 - u * u) ** 2
        Jw = Jf * w[:, None]
        (a, b), (_, d) = Jw.T @ Jf
        g0, g1 = Jw.T @ r
        det = a * d - b * b
        half, disc = (a + d) / 2, math.sqrt(max(((a - d) / 2) ** 2 + b * b, 0.0))
        if not half - disc > (half + disc) * 1e-10:  # ill-conditioned (cond > 1e10) or empty
            return None
        step = np.array([d * g0 - b * g1, a * g1 - b * g0]) / det
        D = D + step
        if it >= 2 and float(np.abs(step).max()) < 1e-4:  # converged (robust weights in use)
            break
    used = float(w.sum()) / 2
    if used < 4:
        return None
    Ninv = np.array([[d, -b], [-b, a]]) / det  # the last step's normal matrix, inverted
    cov = Ninv * sigma**2 * correlation
    if bias_px > 0:
        # a shift b of every flow vector moves every x_prev by −b: the residuals by +b
        G = Ninv @ Jw.reshape(n, 2, 2).sum(axis=0).T
        cov = cov + G @ G.T * bias_px**2
    return D, cov, sigma


@dataclass(frozen=True)
class FlowNoise:
    """Noise model of flow samples in a box, for :func:`fit_displacement`."""

    sigma_min: float  # px: floor of the per-sample noise
    correlation: float  # variance inflation: neighbouring samples are not independent
    bias_px: float  # px in u and v: error common to the whole box


# measured on synthetic sequences (exact flow known), median box errors: dense DIS flow on a
# weakly textured body is pulled towards its surroundings (about 0.5 px), corner tracks are
# not (about 0.1 px)
DENSE_NOISE = FlowNoise(sigma_min=0.35, correlation=4.0, bias_px=0.5)
TRACK_NOISE = FlowNoise(sigma_min=0.1, correlation=2.0, bias_px=0.1)


def box_motion(flow: np.ndarray, scale: float, box, camera: Camera, ego_flow: np.ndarray,
               F: np.ndarray | None = None, motion: EgoMotion | None = None, depth: float | None = None,
               cuboid: tuple | None = None, depth_rel_sigma: float = 0.08, road: bool = True,
               min_box: float = 20.0, tracks: tuple | None = None, min_tracks: int = 8,
               noise: FlowNoise = DENSE_NOISE, track_noise: FlowNoise = TRACK_NOISE) -> BoxMotion | None:
    """Flow evidence of the object in ``box`` (see the module notes).

    ``depth`` is the camera-frame depth of the object's visible surface (m), or better
    ``cuboid = (center, size, yaw)`` its 3D box, which gives each pixel its own depth and
    leaves out pixels that miss the box (background); with either and ``motion`` the flow gives the object's world displacement between the frames (camera
    axes) and its covariance: the flow ``noise`` (:class:`FlowNoise`, :func:`fit_displacement`)
    and a relative depth error ``depth_rel_sigma``;
    boxes smaller than ``min_box`` px (mostly background at their edges) give no displacement.

    ``tracks = (uv, vec)`` (:func:`box_tracks`), when there are at least ``min_tracks``,
    replace the dense flow sampled on a grid in the box; their flow is the object's own,
    and their noise is ``track_noise``.
    """
    k = camera.intrinsics
    tracked = tracks is not None and len(tracks[0]) >= min_tracks
    if tracked:
        uv, vec = (np.asarray(a, np.float64).reshape(-1, 2) for a in tracks)
        noise = track_noise
    else:
        uv = box_samples(box, k.width, k.height)
        if len(uv) < 4:
            return None
        vec = sample_flow(flow, uv, scale).astype(np.float64)
    if road and motion is not None:
        keep = ~road_mask(camera, motion, uv, vec)
        if keep.sum() >= 4:
            uv, vec = uv[keep], vec[keep]
    mean = np.median(vec, axis=0)
    rel = mean - np.asarray(ego_flow, np.float64)
    direction = float(math.atan2(-rel[1], rel[0])) if np.hypot(*rel) > 1e-6 else None
    samp = None
    if F is not None:
        samp = float(np.median(sampson_distance(uv - vec, uv, F)))
    out = BoxMotion(len(uv), mean, rel, direction, samp)
    x1, y1, x2, y2 = (float(c) for c in box)
    if motion is None or (depth is None and cuboid is None):
        return out
    z = np.full(len(uv), float(depth) if depth is not None else np.nan)
    if cuboid is not None:
        z = cuboid_depth(camera, uv, *cuboid)
    hit = np.isfinite(z) & (z > 0.5)
    if hit.sum() < 4:
        return out
    uv, vec, z = uv[hit], vec[hit], z[hit]
    pred = static_flow(camera, motion, uv, z)
    res = np.median(vec - pred, axis=0)
    out.residual = res
    if np.hypot(*res) > 1e-6:
        out.direction = float(math.atan2(-res[1], res[0]))
    if min(x2 - x1, y2 - y1) < min_box or len(uv) < (min_tracks if tracked else 12):
        return out
    fit = fit_displacement(uv, vec, camera, motion, z, correlation=noise.correlation, sigma_min=noise.sigma_min,
                           bias_px=noise.bias_px)
    if fit is None:
        return out
    D, C, _ = fit
    # a depth error scales the motion relative to the camera: the static prediction is off by it
    cam_disp = (camera.R @ motion.displacement)[:2]
    rel = D - cam_disp
    out.displacement = D
    out.displacement_cov = C + np.outer(rel, rel) * depth_rel_sigma**2
    return out
