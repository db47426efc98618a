"""Flow stage: dense optical flow, ego flow by DBSCAN, a background model and box scoring.

Following the Einstein Vision report (flow + DBSCAN; the report used RAFT, which has no
weights that can be had offline here), then beyond it:

1. **Dense flow** between the previous and the current frame: OpenCV DIS (default, fast)
   or Farneback.
2. **Ego flow** (the report's method): flow vectors sampled on a grid outside the object
   boxes are weighted towards the image centre and by magnitude, vectors shorter than
   ``ε`` dropped, the rest clustered with DBSCAN (scikit-learn, on the flow vector and,
   scaled down, the pixel position so regions of coherent motion group together); the
   dominant cluster (largest total weight) is the background and its weighted mean flow
   ``E = (u_e, v_e)`` is the ego flow.
3. **Background model**: a fundamental matrix fitted (MAGSAC) to the dominant cluster's
   correspondences; the Sampson distance of every flow vector to it. Where the metric
   ego motion is known, the **ground-plane homography** it induces predicts the flow of
   road pixels exactly, which marks road pixels (left out of box scores), and the static
   world prediction at a known depth gives the **residual flow** of a box.
4. **Box scoring** (:func:`box_motion`): inside a box, with road pixels ignored: the
   report's relative flow ``V_B − E`` and direction ``θ = atan2(−v_r, u_r)``; the median
   Sampson distance; and, with depth and ego motion, a fit of the object's metric
   displacement in the world between the frames (:func:`fit_displacement`), with its
   covariance. That catches what the Sampson distance cannot: vehicles moving along the
   epipolar lines, e.g. a slow car ahead driving with the ego. The flow there comes from
   Lucas-Kanade tracks of the box's corners (:func:`box_tracks`) where there are enough:
   dense flow on a weakly textured body is pulled towards its surroundings.

Convention: ``flow[v, u] = (du, dv)`` in full-resolution pixels is the motion from the
previous to the current frame of the point seen at pixel ``(u, v)`` of the **current**
frame (it was at ``(u − du, v − dv)``). Ego motion between the frames is ``EgoMotion``:
the rotation and translation taking current camera-frame points to previous camera-frame
points (``X_prev = R·X_cur + t``, OpenCV camera axes, metres).

The stage writes no scene key (the schema has no field for flow); its :class:`FlowResult`
stays in memory for later stages (:func:`flow_result`) and is drawn as the debug images
``flow`` (colour map) and ``clusters`` (DBSCAN labels).
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from twin.errors import InputError
from twin.geometry import Camera
from twin.stage import Context, Stage, StageConfig

CACHE_KEY = "flow"
METHODS = ("dis", "farneback")
DIS_PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
               "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}


@dataclass
class FlowConfig(StageConfig):
    method: str = "dis"  # dis | farneback
    scale: float = 0.5  # flow resolution relative to the image
    dis_preset: str = "fast"  # ultrafast | fast | medium
    stride: int = 0  # px between sampled flow vectors (full resolution); 0: about max_points over the image
    max_points: int = 600  # sampled flow vectors when stride is 0 (DBSCAN's cost grows fast with them)
    min_flow: float = 0.3  # ε, px: shorter vectors are not clustered
    eps: float = 0.6  # DBSCAN radius in flow px
    min_samples: int = 6  # DBSCAN: total weight a core point needs in its neighbourhood
    position_scale: float = 1.0 / 60.0  # flow px per image px in the clustering features
    centre_sigma: float = 0.5  # centre weighting: Gaussian sigma as a fraction of width / height
    sampson_threshold: float = 1.0  # px²: MAGSAC threshold of the fundamental-matrix fit


# ----------------------------------------------------------------------------- flow


def grey(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


class FlowEngine:
    """Dense flow by one method, with its solver objects kept between frames."""

    def __init__(self, method: str = "dis", scale: float = 0.5, dis_preset: str = "fast") -> None:
        if method not in METHODS:
            raise InputError(f"unknown flow method '{method}' (one of {', '.join(METHODS)})")
        if dis_preset not in DIS_PRESETS:
            raise InputError(f"unknown DIS preset '{dis_preset}' (one of {', '.join(DIS_PRESETS)})")
        if not 0 < scale <= 1:
            raise InputError(f"flow scale must be in (0, 1], got {scale}")
        self.method, self.scale = method, scale
        self._dis = cv2.DISOpticalFlow_create(DIS_PRESETS[dis_preset]) if method == "dis" else None

    def compute(self, prev: np.ndarray, cur: np.ndarray) -> np.ndarray:
        """Flow ``(h, w, 2)`` float32 at the working scale, in full-resolution pixels."""
        s = self.scale
        a, b = grey(cur), grey(prev)
        if s != 1.0:
            size = (max(round(a.shape[1] * s), 8), max(round(a.shape[0] * s), 8))
            a = cv2.resize(a, size, interpolation=cv2.INTER_AREA)
            b = cv2.resize(b, size, interpolation=cv2.INTER_AREA)
        if self.method == "dis":
            f = self._dis.calc(a, b, None)  # a(x) ~ b(x + f)
        else:
            f = cv2.calcOpticalFlowFarneback(a, b, None, 0.5, 4, 15, 3, 5, 1.2, 0)
        f *= -1.0 / s
        return f


def compute_flow(prev: np.ndarray, cur: np.ndarray, method: str = "dis", scale: float = 0.5,
                 dis_preset: str = "fast") -> np.ndarray:
    """Full-resolution flow (see the module convention) of two BGR or grey frames."""
    f = FlowEngine(method, scale, dis_preset).compute(prev, cur)
    h, w = cur.shape[:2]
    return upsample(f, w, h)


def upsample(flow: np.ndarray, width: int, height: int) -> np.ndarray:
    if flow.shape[:2] == (height, width):
        return flow
    return cv2.resize(flow, (width, height), interpolation=cv2.INTER_LINEAR)


def sample_flow(flow: np.ndarray, uv: np.ndarray, scale: float) -> np.ndarray:
    """Flow at full-resolution pixels ``uv (N, 2)`` of a flow field stored at ``scale``
    (bilinear, clamped at the border)."""
    uv = np.asarray(uv, np.float32).reshape(-1, 2)
    if len(uv) == 0:
        return np.zeros((0, 2), np.float32)
    x = (uv[:, 0] + 0.5) * scale - 0.5
    y = (uv[:, 1] + 0.5) * scale - 0.5
    out = cv2.remap(flow, x.reshape(-1, 1), y.reshape(-1, 1), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 2)


def grid_points(width: int, height: int, stride: int, boxes: np.ndarray | None = None,
                margin: float = 2.0) -> np.ndarray:
    """Pixel centres ``(N, 2)`` of a regular grid, leaving out points inside ``boxes``."""
    off = stride / 2
    us = np.arange(off, width, stride)
    vs = np.arange(off, height, stride)
    uu, vv = np.meshgrid(us, vs)
    pts = np.column_stack((uu.ravel(), vv.ravel())).astype(np.float64)
    if boxes is not None and len(boxes):
        b = np.asarray(boxes, np.float64).reshape(-1, 4)
        inside = ((pts[:, None, 0] >= b[None, :, 0] - margin) & (pts[:, None, 0] <= b[None, :, 2] + margin) &
                  (pts[:, None, 1] >= b[None, :, 1] - margin) & (pts[:, None, 1] <= b[None, :, 3] + margin))
        pts = pts[~inside.any(axis=1)]
    return pts


# ----------------------------------------------------------------------------- ego flow (DBSCAN)


@dataclass
class EgoFlow:
    """The report's ego flow: DBSCAN on weighted flow vectors, dominant cluster's mean."""

    mean: np.ndarray  # (2,) E = (u_e, v_e), px per frame; zeros when nothing was valid
    labels: np.ndarray  # (N,) DBSCAN label per sampled point, -1 noise, -2 not valid (|f| <= ε)
    dominant: int  # label of the dominant cluster, -1 if none
    weights: np.ndarray  # (N,) spatial x magnitude weights

    @property
    def inliers(self) -> np.ndarray:
        return self.labels == self.dominant if self.dominant >= 0 else np.zeros(len(self.labels), bool)


def flow_weights(uv: np.ndarray, vec: np.ndarray, width: int, height: int, centre_sigma: float) -> np.ndarray:
    """Weights towards the image centre (Gaussian, ``centre_sigma`` of the width/height)
    times a magnitude weight ``|f| / (|f| + median |f|)`` in (0, 1)."""
    du = (uv[:, 0] - (width - 1) / 2) / (centre_sigma * width)
    dv = (uv[:, 1] - (height - 1) / 2) / (centre_sigma * height)
    w_pos = np.exp(-0.5 * (du * du + dv * dv))
    mag = np.hypot(vec[:, 0], vec[:, 1])
    med = float(np.median(mag)) if len(mag) else 0.0
    w_mag = mag / (mag + max(med, 1e-3))
    return w_pos * w_mag


def ego_flow_dbscan(uv: np.ndarray, vec: np.ndarray, width: int, height: int, min_flow: float = 0.3,
                    eps: float = 0.6, min_samples: int = 6, position_scale: float = 1.0 / 60.0,
                    centre_sigma: float = 0.5) -> EgoFlow:
    """Cluster valid flow vectors (``|f| > min_flow``) with DBSCAN on ``(du, dv,
    s·u, s·v)``; weights (:func:`flow_weights`, normalised to mean 1) count towards the
    core-point density. The dominant cluster has the largest total weight; ``E`` is its
    weighted mean flow."""
    from sklearn.cluster import DBSCAN

    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    vec = np.asarray(vec, np.float64).reshape(-1, 2)
    n = len(uv)
    labels = np.full(n, -2, np.int64)
    w = flow_weights(uv, vec, width, height, centre_sigma) if n else np.zeros(0)
    valid = np.hypot(vec[:, 0], vec[:, 1]) > min_flow
    if valid.sum() < 3:
        return EgoFlow(np.zeros(2), labels, -1, w)
    wv = w[valid]
    wn = wv / max(float(wv.mean()), 1e-12)
    feats = np.column_stack((vec[valid], uv[valid] * position_scale))
    lab = DBSCAN(eps=eps, min_samples=min_samples).fit(feats, sample_weight=wn).labels_
    labels[valid] = lab
    clusters = [c for c in np.unique(lab) if c >= 0]
    if not clusters:
        return EgoFlow(np.zeros(2), labels, -1, w)
    totals = [float(wn[lab == c].sum()) for c in clusters]
    dom = int(clusters[int(np.argmax(totals))])
    m = lab == dom
    mean = (vec[valid][m] * wv[m, None]).sum(axis=0) / max(float(wv[m].sum()), 1e-12)
    return EgoFlow(mean, labels, dom, w)


# ----------------------------------------------------------------------------- epipolar background


def sampson_distance(x_prev: np.ndarray, x_cur: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Squared Sampson distance (px²) of correspondences under ``x_curᵀ F x_prev = 0``
    (same as ``kornia.geometry.epipolar.sampson_epipolar_distance(x_prev, x_cur, F)``)."""
    x0 = np.column_stack((np.asarray(x_prev, np.float64).reshape(-1, 2), np.ones(len(x_prev))))
    x1 = np.column_stack((np.asarray(x_cur, np.float64).reshape(-1, 2), np.ones(len(x_cur))))
    Fx0 = x0 @ F.T
    Ftx1 = x1 @ F
    num = np.sum(x1 * Fx0, axis=1) ** 2
    den = Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2
    return num / np.maximum(den, 1e-12)


def fit_fundamental(x_prev: np.ndarray, x_cur: np.ndarray, threshold: float = 1.0,
                    min_parallax: float = 0.5) -> tuple[np.ndarray | None, np.ndarray]:
    """Fundamental matrix (MAGSAC) of background correspondences and its inlier mask;
    None when the points are too few or barely move (no parallax: F is undefined)."""
    x_prev = np.asarray(x_prev, np.float64).reshape(-1, 2)
    x_cur = np.asarray(x_cur, np.float64).reshape(-1, 2)
    n = len(x_prev)
    if n < 12 or float(np.percentile(np.linalg.norm(x_cur - x_prev, axis=1), 75)) < min_parallax:
        return None, np.zeros(n, bool)
    method = getattr(cv2, "USAC_MAGSAC", cv2.FM_RANSAC)
    F, mask = cv2.findFundamentalMat(x_prev, x_cur, method, threshold, 0.999, 2000)
    if F is None or F.shape != (3, 3):
        return None, np.zeros(n, bool)
    return F, mask.ravel().astype(bool)


# ----------------------------------------------------------------------------- metric ego motion in the image


@dataclass(frozen=True)
class EgoMotion:
    """Camera motion between the frames: ``X_prev = R @ X_cur + t`` (camera frames, m)."""

    R: np.ndarray
    t: np.ndarray

    @classmethod
    def from_ego(cls, camera: Camera, dt: float, speed: float, yaw_rate: float) -> "EgoMotion":
        """From the ego's forward speed and yaw rate over ``dt`` (an arc on the ground,
        the camera rigidly mounted; see :func:`stages.track.ego_transform`)."""
        dpsi = yaw_rate * dt
        chord = np.array([math.cos(dpsi / 2), math.sin(dpsi / 2), 0.0]) * speed * dt
        c, s = math.cos(dpsi), math.sin(dpsi)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # current ego -> previous ego
        Rec, tec = camera.R, camera.t
        R = Rec.T @ Rz @ Rec
        t = Rec.T @ (Rz @ tec + chord - tec)
        return cls(R, t)

    @property
    def displacement(self) -> np.ndarray:
        """Camera displacement from the previous to the current frame, in current camera axes."""
        return self.R.T @ self.t


def static_flow(camera: Camera, motion: EgoMotion, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Flow ``(N, 2)`` a static point at camera depth ``depth`` seen at current pixels
    ``uv`` would have (undistorted pixels)."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    k = camera.intrinsics
    z = np.broadcast_to(np.asarray(depth, np.float64), (len(uv),))
    X = np.column_stack(((uv[:, 0] - k.cx) / k.fx * z, (uv[:, 1] - k.cy) / k.fy * z, z))
    Xp = X @ motion.R.T + motion.t
    zp = np.maximum(Xp[:, 2], 1e-6)
    prev = np.column_stack((k.fx * Xp[:, 0] / zp + k.cx, k.fy * Xp[:, 1] / zp + k.cy))
    return uv - prev


def ground_flow(camera: Camera, motion: EgoMotion, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flow of road pixels (the ground plane z = 0) under the ego motion, and a mask of
    the pixels that see the ground."""
    pts, hit = camera.pixel_to_ground(uv)
    depth = camera.ego_to_cam(np.where(hit[:, None], pts, 0.0))[:, 2]
    return static_flow(camera, motion, uv, np.where(hit, depth, 1e6)), hit


def road_mask(camera: Camera, motion: EgoMotion, uv: np.ndarray, vec: np.ndarray,
              tol_px: float = 0.75, tol_rel: float = 0.15, horizon_margin: float = 3.0) -> np.ndarray:
    """Pixels whose flow agrees with the ground-plane prediction (road, not objects)."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    if len(uv) == 0:
        return np.zeros(0, bool)
    g, hit = ground_flow(camera, motion, uv)
    below = uv[:, 1] > camera.horizon_v() + horizon_margin
    err = np.linalg.norm(np.asarray(vec, np.float64).reshape(-1, 2) - g, axis=1)
    return hit & below & (err < tol_px + tol_rel * np.linalg.norm(g, axis=1))


# ----------------------------------------------------------------------------- box scoring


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


# ----------------------------------------------------------------------------- drawing


def flow_to_color(flow: np.ndarray, max_flow: float | None = None) -> np.ndarray:
    """BGR colour map: hue = direction, brightness = magnitude (saturating at ``max_flow``
    px, default the 99th percentile)."""
    f = np.asarray(flow, np.float32)
    mag, ang = cv2.cartToPolar(f[..., 0], f[..., 1], angleInDegrees=True)
    top = max_flow if max_flow is not None else max(float(np.percentile(mag, 99)), 1e-3)
    hsv = np.zeros((*f.shape[:2], 3), np.uint8)
    hsv[..., 0] = (ang / 2).astype(np.uint8)
    hsv[..., 1] = 255
    hsv[..., 2] = np.clip(mag / top * 255, 0, 255).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)


def cluster_colors(n: int) -> np.ndarray:
    hues = (np.arange(n) * 47) % 180
    hsv = np.stack([hues, np.full(n, 200), np.full(n, 255)], axis=1).astype(np.uint8)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0]


def draw_clusters(image: np.ndarray, uv: np.ndarray, vec: np.ndarray, ego: EgoFlow) -> np.ndarray:
    """Sampled flow vectors coloured by DBSCAN cluster: the dominant cluster green, other
    clusters in their own colours, noise red, too short grey; the ego flow ``E`` as an
    arrow at the image centre."""
    out = (image * 0.5).astype(np.uint8) if image.ndim == 3 else cv2.cvtColor(image // 2, cv2.COLOR_GRAY2BGR)
    labels = ego.labels
    others = [c for c in np.unique(labels) if c >= 0 and c != ego.dominant]
    cols = {c: tuple(int(x) for x in col) for c, col in zip(others, cluster_colors(max(len(others), 1)))}
    for (u, v), (du, dv), lab in zip(uv.astype(float), vec.astype(float), labels):
        if lab == ego.dominant:
            col = (0, 220, 0)
        elif lab == -1:
            col = (0, 0, 255)
        elif lab == -2:
            col = (140, 140, 140)
        else:
            col = cols[lab]
        p0 = (int(round(u)), int(round(v)))
        p1 = (int(round(u + 2 * du)), int(round(v + 2 * dv)))
        cv2.line(out, p0, p1, col, 1, cv2.LINE_AA)
        cv2.circle(out, p0, 1, col, -1)
    h, w = out.shape[:2]
    c0 = (w // 2, h // 2)
    e = ego.mean
    cv2.arrowedLine(out, c0, (int(round(c0[0] + 5 * e[0])), int(round(c0[1] + 5 * e[1]))), (255, 255, 255), 2,
                    cv2.LINE_AA, tipLength=0.3)
    return out


# ----------------------------------------------------------------------------- the stage


@dataclass
class FlowResult:
    """One frame pair's flow output, kept in memory for later stages."""

    flow: np.ndarray  # (h, w, 2) float32 at ``scale``, full-resolution px (module convention)
    scale: float
    uv: np.ndarray  # (N, 2) sampled background pixels (outside object boxes)
    vec: np.ndarray  # (N, 2) their flow
    ego: EgoFlow
    F: np.ndarray | None  # fundamental matrix of the background (x_curᵀ F x_prev = 0)
    F_inliers: np.ndarray  # (N,) bool
    ms: float = 0.0
    grey: np.ndarray | None = None  # the current and the previous grey image (full resolution), for box tracks
    prev_grey: np.ndarray | None = None

    def box_tracks(self, boxes, **kw) -> list[tuple[np.ndarray, np.ndarray]] | None:
        """:func:`box_tracks` in ``boxes``; None without the images."""
        if self.grey is None or self.prev_grey is None:
            return None
        return box_tracks(self.grey, self.prev_grey, boxes, self.flow, self.scale, **kw)

    def full(self, width: int, height: int) -> np.ndarray:
        return upsample(self.flow, width, height)


def analyse(flow: np.ndarray, scale: float, width: int, height: int, boxes: np.ndarray | None,
            cfg: FlowConfig) -> FlowResult:
    """Ego flow and background model of a flow field (the stage minus the flow itself)."""
    stride = cfg.stride or max(8, int(math.sqrt(width * height / max(cfg.max_points, 1))))
    uv = grid_points(width, height, stride, boxes)
    vec = sample_flow(flow, uv, scale).astype(np.float64)
    ego = ego_flow_dbscan(uv, vec, width, height, cfg.min_flow, cfg.eps, cfg.min_samples, cfg.position_scale,
                          cfg.centre_sigma)
    # the fundamental matrix from the dominant cluster's correspondences (plus the short
    # vectors DBSCAN did not see: far background), MAGSAC rejecting what is left over
    seed = ego.inliers | (ego.labels == -2)
    F, inl = fit_fundamental((uv - vec)[seed], uv[seed], cfg.sampson_threshold)
    F_inl = np.zeros(len(uv), bool)
    F_inl[np.flatnonzero(seed)[inl]] = True
    return FlowResult(flow, scale, uv, vec, ego, F, F_inl)


def flow_result(ctx: Context) -> FlowResult | None:
    """The flow stage's result for this frame, when it ran in this process (after a resume
    it is gone and later stages go on without it)."""
    return ctx.frame._cache.get(CACHE_KEY)


def object_boxes(objects: list[dict]) -> np.ndarray:
    return np.array([[o["box"][c] for c in ("x1", "y1", "x2", "y2")] for o in objects if o.get("box")],
                    np.float64).reshape(-1, 4)


class Flow(Stage):
    """Dense optical flow (DIS or Farneback), DBSCAN ego flow and a fundamental-matrix background."""

    name = "flow"
    Config = FlowConfig
    needs_previous = True
    after = ("detect", "lift")  # object boxes are left out of the background

    def __init__(self, config: FlowConfig | None = None) -> None:
        super().__init__(config)
        c = self.config
        self.engine = FlowEngine(c.method, c.scale, c.dis_preset)
        # scikit-learn takes about 0.8 s to import: here, not in the first frame's flow time
        importlib.import_module("sklearn.cluster")

    def process(self, ctx: Context) -> dict:
        prev = ctx.previous
        if prev is None or prev.load_image is None or ctx.frame.load_image is None:
            return {}
        import time

        t0 = time.perf_counter()
        cur_img, prev_img = ctx.frame.image, prev.image
        h, w = cur_img.shape[:2]
        f = self.engine.compute(prev_img, cur_img)
        res = analyse(f, self.engine.scale, w, h, object_boxes(ctx.get("objects", [])), self.config)
        res.grey, res.prev_grey = grey(cur_img), grey(prev_img)
        res.ms = (time.perf_counter() - t0) * 1e3
        ctx.frame._cache[CACHE_KEY] = res
        ctx.debug("flow", lambda: flow_to_color(res.full(w, h)))
        ctx.debug("clusters", lambda: draw_clusters(cur_img, res.uv, res.vec, res.ego))
        return {}
