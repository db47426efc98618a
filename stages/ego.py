"""Ego stage: the ego's metric speed and yaw rate from the images.

- **stereo** (a rectified pair): visual odometry on feature tracks with depth. The
  strongest corner of each cell of the current left image (outside object boxes) is
  matched into the current right image for its disparity, hence a 3D point
  ``Z = f·B/d``, and into the previous left image; both matches are Lucas-Kanade
  refinements of dense guesses (DIS on the stereo pair; in time the flow stage's flow when
  it ran, else DIS). PnP with RANSAC (then Levenberg-Marquardt on the inliers) gives the
  camera motion.
- **flow** (monocular): road pixels of the previous and current frame (the flow stage's
  dense flow when it ran, else Lucas-Kanade tracks of corners below the horizon) are
  put on the ground plane with the calibrated camera height and pitch; a 2D rigid
  transform between the two point sets (RANSAC, then least squares on the inliers) is
  the ego's motion on the road.

The camera motion becomes the ego's: ``speed`` is the signed distance travelled per
second (forward positive), ``yaw_rate`` the turn about ego z per second (left positive).
The stage writes the scene key ``ego`` (``source`` "stereo" or "flow") only when the
source gives none (set ``force`` to estimate it anyway); tracking runs after it
(track uses ``ego``) so tracks are carried with this ego motion.

Convention: see :mod:`twin.geometry`; camera motion ``X_prev = R·X_cur + t``
(:class:`stages.flow.EgoMotion`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from twin.calib import Calibration
from twin.errors import InputError
from twin.geometry import Camera
from twin.stage import Context, Stage, StageConfig, option

from twin.flowfield import EgoMotion, grey, grid_points, sample_flow

LK = dict(winSize=(21, 21), maxLevel=4, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))


@dataclass
class EgoConfig(StageConfig):
    method: str = "auto"  # auto (stereo when the source has a right image, else flow) | stereo | flow
    force: bool = False  # estimate even when the source gives the ego motion
    max_features: int = option(600, 1)  # flow method without the flow stage: road corners tracked
    cell: int = option(24, 1)  # px at 1242 px image width (KITTI), in proportion at others: one feature per cell (stereo)
    quality: float = option(0.02, 0, 1)  # corner strength relative to the image's strongest (99th percentile)
    max_depth: float = option(60.0, gt=0)  # m: farther stereo points are left out
    reprojection: float = option(1.0, gt=0)  # px, PnP RANSAC threshold
    min_inliers: int = option(20, 4)  # (PnP needs 4 points)
    road_range: float = option(25.0, gt=0)  # m: road points farther away are left out (flow method)


@dataclass
class EgoEstimate:
    speed: float  # m/s, forward positive
    yaw_rate: float  # rad/s, left positive
    motion: EgoMotion  # camera motion between the frames
    inliers: int
    source: str

    def as_scene(self) -> dict:
        return {"speed": round(float(self.speed), 4), "yaw_rate": round(float(self.yaw_rate), 5),
                "source": self.source}


def camera_to_ego(camera: Camera, motion: EgoMotion, dt: float) -> tuple[float, float]:
    """Speed and yaw rate of the ego from the camera motion (``X_prev = R·X_cur + t``)."""
    Rec, tec = camera.R, camera.t
    # ego frames: p_prev = Re·p_cur + te
    Re = Rec @ motion.R @ Rec.T
    te = Rec @ motion.t + tec - Re @ tec
    dpsi = math.atan2(Re[1, 0], Re[0, 0])
    dist = float(np.linalg.norm(te))
    sign = 1.0 if te[0] >= 0 else -1.0
    return sign * dist / dt, dpsi / dt


def _track(a: np.ndarray, b: np.ndarray, pts: np.ndarray, fb_max: float | None = 0.5, win: int = 21,
           levels: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Lucas-Kanade tracks of ``pts`` from image ``a`` into ``b``, with a forward-backward
    check when ``fb_max`` is given."""
    lk = dict(winSize=(win, win), maxLevel=levels, criteria=LK["criteria"])
    p0 = pts.reshape(-1, 1, 2).astype(np.float32)
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(a, b, p0, None, **lk)
    ok = st1.ravel() == 1
    if fb_max is not None:
        p0b, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, p1, None, **lk)
        ok &= (st2.ravel() == 1) & (np.linalg.norm((p0b - p0).reshape(-1, 2), axis=1) < fb_max)
    return p1.reshape(-1, 2).astype(np.float64), ok


def _box_mask(shape: tuple[int, int], boxes: np.ndarray | None, s: float = 1.0) -> np.ndarray | None:
    if boxes is None or not len(boxes):
        return None
    mask = np.full(shape, 255, np.uint8)
    for x1, y1, x2, y2 in np.round(np.asarray(boxes) * s).astype(int):
        mask[max(y1, 0):max(y2 + 1, 0), max(x1, 0):max(x2 + 1, 0)] = 0
    return mask


def corners(img: np.ndarray, n: int, quality: float, min_distance: int, boxes: np.ndarray | None = None) -> np.ndarray:
    """Shi-Tomasi corners ``(N, 2)`` outside ``boxes``."""
    p = cv2.goodFeaturesToTrack(img, n, quality, min_distance, mask=_box_mask(img.shape[:2], boxes), blockSize=5)
    return np.zeros((0, 2)) if p is None else p.reshape(-1, 2).astype(np.float64)


def grid_corners(img: np.ndarray, cell: int = 24, rel_threshold: float = 0.02, boxes: np.ndarray | None = None,
                 v_min: float = 0.0) -> np.ndarray:
    """The strongest corner (minimum eigenvalue, on the half-resolution image) of each
    ``cell`` x ``cell`` px cell, where it is at least ``rel_threshold`` of the image's
    99th percentile: features spread over the whole image, weak road texture included."""
    small = cv2.pyrDown(img)
    eig = cv2.cornerMinEigenVal(small, 3, 3)
    m = _box_mask(small.shape[:2], boxes, 0.5)
    if m is not None:
        eig[m == 0] = 0
    eig[: max(int(v_min / 2), 0)] = 0
    c = max(cell // 2, 2)
    H, W = (eig.shape[0] // c) * c, (eig.shape[1] // c) * c
    blocks = eig[:H, :W].reshape(H // c, c, W // c, c).transpose(0, 2, 1, 3).reshape(H // c, W // c, c * c)
    arg = blocks.argmax(axis=2)
    val = np.take_along_axis(blocks, arg[..., None], axis=2)[..., 0]
    thr = rel_threshold * max(float(np.percentile(eig, 99)), 1e-12)
    gy, gx = np.nonzero(val > thr)
    a = arg[gy, gx]
    u = gx * c + a % c
    v = gy * c + a // c
    return np.column_stack((u * 2.0 + 0.5, v * 2.0 + 0.5))


def feature_cell(cell: int, width: int, reference: int = 1242) -> int:
    """The feature cell for an image ``width`` px wide: ``cell`` at the ``reference`` width,
    in proportion elsewhere (the same number of features over the image), at least 8 px."""
    return max(int(round(cell * width / reference)), 8)


def _refine(a: np.ndarray, b: np.ndarray, pts: np.ndarray, guess: np.ndarray, win: int = 15,
            levels: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Lucas-Kanade from ``a`` into ``b`` started at ``guess`` (a dense flow's estimate):
    a couple of pyramid levels suffice, the expensive coarse search is done."""
    lk = dict(winSize=(win, win), maxLevel=levels, criteria=LK["criteria"], flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    p1 = guess.reshape(-1, 1, 2).astype(np.float32).copy()
    p1, st, _ = cv2.calcOpticalFlowPyrLK(a, b, pts.reshape(-1, 1, 2).astype(np.float32), p1, **lk)
    p1 = p1.reshape(-1, 2).astype(np.float64)
    ok = (st.ravel() == 1) & (np.linalg.norm(p1 - guess, axis=1) < 3.0)
    return p1, ok


class DenseGuess:
    """Dense initial guesses for Lucas-Kanade: DIS (ultrafast, half resolution) between two
    images; ``at(pts)`` gives the positions in the second image of ``pts`` of the first."""

    def __init__(self, scale: float = 0.5) -> None:
        self.scale = scale
        self.dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST)

    def at(self, a: np.ndarray, b: np.ndarray, pts: np.ndarray) -> np.ndarray:
        s = self.scale
        size = (round(a.shape[1] * s), round(a.shape[0] * s))
        sa = cv2.resize(a, size, interpolation=cv2.INTER_AREA)
        sb = cv2.resize(b, size, interpolation=cv2.INTER_AREA)
        f = self.dis.calc(sa, sb, None)  # sa(x) ~ sb(x + f)
        return pts + sample_flow(f, pts, s).astype(np.float64) / s


def stereo_odometry(left: np.ndarray, right: np.ndarray, prev_left: np.ndarray, calib: Calibration,
                    dt: float, cfg: EgoConfig | None = None, boxes: np.ndarray | None = None,
                    flow=None, guess: DenseGuess | None = None) -> EgoEstimate | None:
    """Ego motion from the current stereo pair and the previous left image (see module):
    3D points of the current pair, their previous pixels, PnP for ``X_prev = R·X_cur + t``.
    Matches are Lucas-Kanade refinements of dense guesses (stereo: DIS on the pair; in
    time: the flow stage's flow when given, else DIS)."""
    cfg = cfg or EgoConfig()
    rig = calib.stereo
    if rig is None:
        raise InputError("ego method 'stereo' needs a calibration with a stereo baseline")
    k = calib.camera.intrinsics
    guess = guess or DenseGuess()
    gl, gr, gp = grey(left), grey(right), grey(prev_left)
    pts = grid_corners(gl, feature_cell(cfg.cell, gl.shape[1]), cfg.quality, boxes)
    if len(pts) < cfg.min_inliers:
        return None
    g = guess.at(gl, gr, pts)
    g[:, 1] = pts[:, 1]  # rectified: same row
    pr, ok = _refine(gl, gr, pts, g)
    disp = pts[:, 0] - pr[:, 0]
    ok &= (np.abs(pr[:, 1] - pts[:, 1]) < 1.0) & (disp + rig.doffs > k.fx * rig.baseline / cfg.max_depth)
    if ok.sum() < cfg.min_inliers:
        return None
    pts, disp = pts[ok], disp[ok]
    if flow is not None:
        gprev = pts - sample_flow(flow.flow, pts, flow.scale).astype(np.float64)
    else:
        gprev = guess.at(gl, gp, pts)
    prev, okp = _refine(gl, gp, pts, gprev)
    if okp.sum() < cfg.min_inliers:
        return None
    X = rig.triangulate(pts[okp, 0], pts[okp, 1], disp[okp])  # current camera frame
    img_pts = prev[okp]
    K = k.K
    dist = np.asarray(k.dist) if k.distorted else None
    found, rvec, tvec, inl = cv2.solvePnPRansac(X, img_pts, K, dist, iterationsCount=100,
                                                reprojectionError=cfg.reprojection, confidence=0.999,
                                                flags=cv2.SOLVEPNP_ITERATIVE)
    if not found or inl is None or len(inl) < cfg.min_inliers:
        return None
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(X[inl], img_pts[inl], K, dist, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)  # X_prev = R X_cur + t
    motion = EgoMotion(R, tvec.ravel())
    speed, yaw_rate = camera_to_ego(calib.camera, motion, dt)
    return EgoEstimate(speed, yaw_rate, motion, int(len(inl)), "stereo")


def fit_rigid_2d(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation ``R`` and translation ``t`` with ``b ≈ R·a + t`` (Kabsch)."""
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    H = (a - ca).T @ (b - cb)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cb - R @ ca


def ransac_rigid_2d(a: np.ndarray, b: np.ndarray, tol: np.ndarray, iters: int = 200,
                    rng: np.random.Generator | None = None) -> np.ndarray:
    """Inlier mask of the best 2D rigid transform ``b ≈ R·a + t`` (per-point tolerance)."""
    rng = rng or np.random.default_rng(0)
    n = len(a)
    best = np.zeros(n, bool)
    for _ in range(iters):
        i, j = rng.choice(n, 2, replace=False)
        if np.linalg.norm(a[i] - a[j]) < 0.5:
            continue
        R, t = fit_rigid_2d(a[[i, j]], b[[i, j]])
        m = np.linalg.norm(a @ R.T + t - b, axis=1) < tol
        if m.sum() > best.sum():
            best = m
    return best


def ground_odometry(uv_cur: np.ndarray, uv_prev: np.ndarray, camera: Camera, dt: float,
                    max_range: float = 25.0, min_inliers: int = 20) -> EgoEstimate | None:
    """Ego motion from road-pixel correspondences (current and previous pixels): both put
    on the ground plane, a 2D rigid transform between them (RANSAC + least squares)."""
    g1, hit1 = camera.pixel_to_ground(uv_cur)
    g0, hit0 = camera.pixel_to_ground(uv_prev)
    r1 = np.hypot(g1[:, 0] - camera.t[0], g1[:, 1] - camera.t[1])
    ok = hit1 & hit0 & (r1 < max_range)
    if ok.sum() < min_inliers:
        return None
    a, b = g1[ok, :2], g0[ok, :2]
    # a pixel of flow noise moves a ground point by about r²/(f·h) along the range
    tol = 0.05 + 1.0 * r1[ok] ** 2 / (camera.intrinsics.fy * camera.height)
    m = ransac_rigid_2d(a, b, tol)
    if m.sum() < min_inliers:
        return None
    R2, t2 = fit_rigid_2d(a[m], b[m])  # p_prev = R2 p_cur + t2 (ego frames)
    Rz = np.eye(3)
    Rz[:2, :2] = R2
    Rec, tec = camera.R, camera.t
    te = np.array([t2[0], t2[1], 0.0]) + tec - Rz @ tec  # the ground transform keeps the camera's mounting
    motion = EgoMotion(Rec.T @ Rz @ Rec, Rec.T @ te)
    speed, yaw_rate = camera_to_ego(camera, motion, dt)
    return EgoEstimate(speed, yaw_rate, motion, int(m.sum()), "flow")


def road_points(camera: Camera, stride: int = 12, margin: float = 12.0, max_range: float = 25.0,
                boxes: np.ndarray | None = None) -> np.ndarray:
    """Grid pixels that see the road ahead (below the horizon, within ``max_range``, in
    a band ±8 m either side, outside object boxes)."""

    k = camera.intrinsics
    uv = grid_points(k.width, k.height, stride, boxes)
    uv = uv[uv[:, 1] > camera.horizon_v() + margin]
    g, hit = camera.pixel_to_ground(uv)
    keep = hit & (np.hypot(g[:, 0], g[:, 1]) < max_range) & (np.abs(g[:, 1]) < 8.0)
    return uv[keep]


def flow_odometry(prev: np.ndarray, cur: np.ndarray, camera: Camera, dt: float, cfg: EgoConfig | None = None,
                  flow=None, boxes: np.ndarray | None = None) -> EgoEstimate | None:
    """Monocular ego motion from road flow: the flow stage's result when given, else
    Lucas-Kanade on corners of the road region."""
    cfg = cfg or EgoConfig()
    if flow is not None:
        uv = road_points(camera, max_range=cfg.road_range, boxes=boxes)
        vec = sample_flow(flow.flow, uv, flow.scale).astype(np.float64)
        return ground_odometry(uv, uv - vec, camera, dt, cfg.road_range, cfg.min_inliers)
    gp, gc = grey(prev), grey(cur)
    k = camera.intrinsics
    mask = np.zeros(gp.shape[:2], np.uint8)
    v0 = int(max(camera.horizon_v() + 8, 0))
    mask[v0:, :] = 255
    if boxes is not None:
        for x1, y1, x2, y2 in np.round(boxes).astype(int):
            mask[max(y1, 0):max(y2 + 1, 0), max(x1, 0):max(x2 + 1, 0)] = 0
    p = cv2.goodFeaturesToTrack(gp, cfg.max_features, 0.005, 6, mask=mask, blockSize=5)
    if p is None:
        return None
    p0 = p.reshape(-1, 2).astype(np.float64)
    p1, ok = _track(gp, gc, p0)
    del k
    return ground_odometry(p1[ok], p0[ok], camera, dt, cfg.road_range, cfg.min_inliers)


class Ego(Stage):
    """Metric ego speed and yaw rate: stereo visual odometry, or monocular road flow with the camera height."""

    name = "ego"
    Config = EgoConfig
    needs_previous = True
    uses = ("objects.box", "flow")  # object boxes are left out; the flow stage's flow is used when it ran
    provides = ("ego",)

    def __init__(self, config: EgoConfig | None = None) -> None:
        super().__init__(config)
        if self.config.method not in ("auto", "stereo", "flow"):
            raise InputError(f"unknown ego method '{self.config.method}' (auto, stereo or flow)")
        self.guess = DenseGuess()

    def estimate(self, ctx: Context) -> EgoEstimate | None:
        c = self.config
        f, p = ctx.frame, ctx.previous
        if p is None or f.load_image is None or p.load_image is None:
            return None
        dt = f.timestamp - p.timestamp
        if not dt > 0:
            return None
        objects = ctx.objects
        boxes = objects.xyxy[objects.has("box")]
        method = c.method
        if method == "auto":
            method = "stereo" if (f.calib.baseline and f.load_right is not None) else "flow"
        if method == "stereo":
            if f.right is None:
                raise InputError("ego method 'stereo' needs a stereo source (left and right images)")
            return stereo_odometry(f.image, f.right, p.image, f.calib, dt, c, boxes, ctx.product("flow"), self.guess)
        return flow_odometry(p.image, f.image, f.calib.camera, dt, c, ctx.product("flow"), boxes)

    def process(self, ctx: Context) -> dict:
        given = ctx.frame.ego or {}
        if given.get("speed") is not None and not self.config.force:
            return {}
        est = self.estimate(ctx)
        return {"ego": est.as_scene()} if est is not None else {}
