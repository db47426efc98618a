"""Ego stage: the ego's metric speed and yaw rate from the images.

- **stereo** (a rectified pair): visual odometry on feature tracks with depth. The
  strongest corner of each cell of the current left image (outside object boxes) is
  matched into the current right image for its disparity, hence a 3D point
  ``Z = f·B/d``, and into the previous left image; both matches are Lucas-Kanade
  refinements of dense guesses (DIS on the stereo pair; in time the flow stage's flow when
  it ran, else DIS). PnP with RANSAC (then Levenberg-Marquardt on the inliers) gives the
  camera motion.
- **mono** (one camera): the road plane's homography between the frames, from corners of
  the road region (object boxes left out) tracked by Lucas-Kanade into the previous frame
  pre-warped by the last homography, RANSAC, decomposed with the camera height into
  metres and the road's normal (the ``ground`` product). Where the road has too little
  texture for corners (smooth asphalt a few metres a frame), **direct road alignment**
  (:mod:`twin.stages.road_align`) takes over: the rotation from an essential matrix on the
  whole static scene, the distance searched from standstill to ``max_speed`` by
  correlating the road's pixels. Where the road's two halves disagree (one holds only a
  solid line, a dash matches a gap), the whole road's most prominent peaks are kept as
  candidates, and the filter weighs them against the drive so far (probabilistic data
  association): one that fits is taken, none that fits changes nothing.

A Kalman filter of speed and acceleration (and of the yaw rate) smooths the readings and
coasts through misses along the acceleration it measured; a road homography's reading
counts as no surer than the scatter of the last readings about a smooth drive shows.

The camera motion becomes the ego's: ``speed`` is the signed distance travelled per
second (forward positive), ``yaw_rate`` the turn about ego z per second (left positive).
The stage writes the scene key ``ego`` (``source`` "stereo" or "mono") only when the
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
from twin.geometry import Camera, box_mask
from twin.stage import Context, FrameInput, Stage, StageConfig, option

from twin.flowfield import EgoMotion, grey, sample_flow, tracked_both_ways
from twin.products import GroundPlane

from .road_align import COARSE, RoadView, road_distance

LK_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
ROAD_LK_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 0.03)  # pre-warped: small residual motion


@dataclass
class EgoConfig(StageConfig):
    method: str = option("auto", choices=("auto", "stereo", "mono"))  # auto: stereo with a right image, else mono
    force: bool = False  # estimate even when the source gives the ego motion
    cell: int = option(24, 1)  # px at 1242 px image width (KITTI), in proportion at others: one feature per cell (stereo)
    quality: float = option(0.02, 0, 1)  # corner strength relative to the image's strongest (99th percentile)
    max_depth: float = option(60.0, gt=0)  # m: farther stereo points are left out
    reprojection: float = option(1.0, gt=0)  # px, PnP RANSAC threshold
    min_inliers: int = option(20, 4)  # (PnP and a homography need 4 points)
    road_range: float = option(30.0, gt=0)  # m: the road region ahead tracked by the mono method ...
    road_width: float = option(8.0, gt=0)  # m: ... and its width
    road_features: int = option(300, 4)  # corners tracked in it
    ransac: float = option(1.0, gt=0)  # px, road homography RANSAC threshold
    max_tilt: float = option(0.15, gt=0, lt=1.5)  # rad: a plane tilted more from the calibrated road is not the road
    static_px: float = option(1.5, 0)  # px: a feature match that moved less stays with the camera (mono start)
    still: float = option(0.05, 0)  # m between frames: below it the road's tilt is not measured
    plane_travel: float = option(0.5, 0)  # m between frames: a shorter drive does not measure the road's tilt
    ground_smoothing: float = option(0.2, gt=0, hi=1)  # weight of a frame's road normal in the smoothed one
    # rad: a frame's measured road tilt is trusted no more than the calibrated plane until
    # the frames after it agree with it (the spread of KITTI object labels' road pitch
    # about the calibrated plane is 0.015 rad: the body's pitch and the slope ahead)
    tilt_sigma: float = option(0.015, gt=0)
    # the speed filter's drive (KITTI tracking's GPS/IMU, 14 urban drives at 10 Hz: the
    # acceleration's rms is 0.68 m/s², its 99th percentile 2.0; its half-second mean
    # changes by 0.47 m/s² rms over a second, 1.6 at the 99th percentile)
    accel: float = option(2.0, gt=0)  # m/s²: 1-sigma of the acceleration where the filter starts
    jerk: float = option(1.0, gt=0)  # m/s³ per √s: how fast the acceleration changes
    yaw_accel: float = option(0.3, gt=0)  # rad/s²: how fast the yaw rate may change (filter)
    max_sigma: float = option(1.0, gt=0)  # m/s: a speed less certain than this is not written ...
    lost_sigma: float = option(4.0, gt=0)  # m/s: ... and one less certain than this is forgotten (the next starts afresh)
    homography: bool = True  # mono: road features' homography first (off: direct alignment alone, to measure it)
    direct: bool = True  # mono: where road features fail, align the road's pixels directly (stages.road_align)
    direct_near: float = option(6.0, 0)  # m: nearer road left out of direct alignment (bonnet, dashboard reflections)
    direct_score: float = option(0.2, -1, 1)  # the least correlation of a direct alignment ...
    direct_contrast: float = option(0.0, 0, 2)  # ... and its least prominence over the search curve
    max_speed: float = option(45.0, gt=0)  # m/s: the fastest drive direct alignment searches
    # where the road's halves disagree, the whole road's peaks are candidates for the drive,
    # weighed against the filter's prediction: this is the chance that the true drive is
    # among them (Tesla drive: in 17 of 31 such frames one of the 3 lies within 1 m/s of
    # the speed written around them)
    direct_detect: float = option(0.55, 0, 1)


@dataclass
class EgoEstimate:
    speed: float  # m/s, forward positive
    yaw_rate: float  # rad/s, left positive
    motion: EgoMotion  # camera motion between the frames
    inliers: int
    source: str
    # an ambiguous reading: candidate speeds (m/s) and their weights (sum 1); ``speed`` is the likeliest
    candidates: tuple[tuple[float, float], ...] = ()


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


def grid_corners(img: np.ndarray, cell: int = 24, rel_threshold: float = 0.02, boxes: np.ndarray | None = None,
                 mask: np.ndarray | None = None) -> np.ndarray:
    """The strongest corner (minimum eigenvalue, on the half-resolution image) of each
    ``cell`` x ``cell`` px cell outside ``boxes`` and inside ``mask`` (uint8, 0 = left
    out), where it is at least ``rel_threshold`` of the image's 99th percentile: features
    spread over the whole image, weak road texture included."""
    small = cv2.pyrDown(img)
    eig = cv2.cornerMinEigenVal(small, 3, 3)
    m = box_mask(small.shape[:2], boxes, 0.5)
    if m is not None:
        eig[m == 0] = 0
    if mask is not None:
        eig[cv2.resize(mask, (eig.shape[1], eig.shape[0]), interpolation=cv2.INTER_NEAREST) == 0] = 0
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
    lk = dict(winSize=(win, win), maxLevel=levels, criteria=LK_CRITERIA, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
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


def road_mask(camera: Camera, far: float = 30.0, half_width: float = 4.0, margin: float = 0.04,
              step: int = 4) -> np.ndarray:
    """uint8 mask (255 = road) of the pixels whose rays meet the calibrated road within
    ``far`` m ahead and ``half_width`` m either side, more than ``margin`` of the image
    height below the horizon (the road there is foreshortened to nothing and mixes with
    what stands on it). Tested on a ``step`` px grid, lens distortion included."""
    k = camera.intrinsics
    us, vs = np.arange(step / 2, k.width, step), np.arange(step / 2, k.height, step)
    uu, vv = np.meshgrid(us, vs)
    g, hit = camera.pixel_to_ground(np.column_stack((uu.ravel(), vv.ravel())))
    with np.errstate(invalid="ignore"):
        road = hit & (g[:, 0] < far) & (np.abs(g[:, 1]) < half_width)
    road &= vv.ravel() > camera.horizon_v() + margin * k.height
    small = road.reshape(uu.shape).astype(np.uint8) * 255
    return cv2.resize(small, (k.width, k.height), interpolation=cv2.INTER_NEAREST)


def tilt_of(camera: Camera, normal: np.ndarray) -> float:
    """Pitch (rad) of ``camera`` mounted on the road plane of camera-frame ``normal``."""
    return GroundPlane.from_normal(camera, normal, "mono").camera.pitch


def smoothed_tilt_variance(frame_var: float, plane_var: float, step: float, w: float) -> tuple[float, float]:
    """The variances (rad²) of one frame's measured road pitch and of the smoothed plane's
    after a frame that measured it ``step`` away from the smoothed plane, which takes it in
    with weight ``w``. The steps' mean square (weight ``w``) is a frame's error (the
    measurement's noise and the road's own change from frame to frame); the smoothed plane's
    is propagated through the smoothing, ``(1 − w)²·P + w²·q`` (``w / (2 − w)·q`` once
    settled)."""
    q = (1 - w) * frame_var + w * step**2
    return q, (1 - w) ** 2 * plane_var + w**2 * q


def reading_scatter(readings: list[tuple[int, float]], least: int = 3) -> float:
    """The noise (1-sigma, m/s) of a run of speed readings ``(frame, speed)`` by their own
    scatter: a smooth drive's speed barely bends over three frames, so the second
    difference of three readings in consecutive frames is their noise, ``√6`` times over
    (the median's, for a reading whose road was mostly a car); 0 with fewer than
    ``least`` such triples. It is what the road homography's own spread misses: a coarse
    frame rate, a compressed video (Tesla drive, 5 fps: readings scatter 0.5-1 m/s where
    they claim 0.15)."""
    d = [b - 2 * m + a for (i, a), (j, m), (k, b) in zip(readings, readings[1:], readings[2:])
         if j == i + 1 and k == j + 1]
    if len(d) < least:
        return 0.0
    return 1.4826 * float(np.median(np.abs(d))) / math.sqrt(6.0)


def plane_homography(K: np.ndarray, motion: EgoMotion, normal: np.ndarray, height: float) -> np.ndarray:
    """The homography ``x_prev ~ H·x_cur`` (pixels) that a camera motion induces on a plane
    ``normal·X = height`` of the current camera frame: ``K (R + t·nᵀ/h) K⁻¹``."""
    H = K @ (motion.R + np.outer(motion.t, normal) / height) @ np.linalg.inv(K)
    return H / H[2, 2]


def road_down(camera: Camera) -> np.ndarray:
    """The calibrated road plane's normal in the camera frame (pointing down, to the road)."""
    return camera.R.T @ np.array([0.0, 0.0, -1.0])


def decompose_road(H: np.ndarray, K: np.ndarray, down: np.ndarray, height: float) -> tuple[EgoMotion, np.ndarray]:
    """Camera motion (metres, from the camera ``height`` above the plane) and the plane's
    normal from a road homography: of OpenCV's up to four decompositions, the one whose
    normal is nearest the calibrated ``down``."""
    n, Rs, ts, ns = cv2.decomposeHomographyMat(H, K)
    best = max(range(n), key=lambda j: float(ns[j].ravel() @ down))
    return EgoMotion(Rs[best], ts[best].ravel() * height), ns[best].ravel()


def mask_rows(mask: np.ndarray) -> tuple[int, int]:
    """The rows ``[v0, v1)`` that hold the mask."""
    rows = np.flatnonzero(mask.any(axis=1))
    return (int(rows[0]), int(rows[-1]) + 1) if len(rows) else (0, 0)


def road_corners(img: np.ndarray, mask: np.ndarray, n: int) -> np.ndarray:
    """About ``n`` corners ``(N, 2)`` spread over ``mask`` (:func:`grid_corners` with cells
    sized to it), searched in its rows only."""
    v0, v1 = mask_rows(mask)
    if v1 - v0 < 8:
        return np.zeros((0, 2))
    cell = max(int(math.sqrt(np.count_nonzero(mask) / max(n, 1))), 4)
    return grid_corners(img[v0:v1], cell, 0.005, mask=mask[v0:v1]) + [0.0, v0]


def _apply(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    q = np.column_stack((p, np.ones(len(p)))) @ H.T
    return q[:, :2] / q[:, 2:]


def match_road(prev: np.ndarray, cur: np.ndarray, pts: np.ndarray, prior: np.ndarray, levels: int,
               rows: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Where the road points ``pts`` of ``cur`` were in ``prev``: Lucas-Kanade into the
    previous image warped onto the current one by the ``prior`` homography (what is left
    is a small motion without the road's foreshortening), mapped back through it. Only
    image ``rows`` (the road's) are warped and searched."""
    v0, v1 = rows
    shift = np.array([[1.0, 0, 0], [0, 1.0, v0], [0, 0, 1.0]])  # crop pixels -> image pixels
    w = cur.shape[1]
    warped = cv2.warpPerspective(prev, prior @ shift, (w, v1 - v0), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    p0 = (pts - [0.0, v0]).reshape(-1, 1, 2).astype(np.float32)
    lk = dict(winSize=(15, 15), maxLevel=levels, criteria=ROAD_LK_CRITERIA)
    p1, ok = tracked_both_ways(cur[v0:v1], warped, p0, lk, 0.5)
    return _apply(prior @ shift, p1), ok


def _conditioner(p: np.ndarray) -> np.ndarray:
    """Hartley's normalisation: centroid to the origin, mean distance √2."""
    c = p.mean(axis=0)
    s = math.sqrt(2) / max(float(np.sqrt(((p - c) ** 2).sum(axis=1)).mean()), 1e-12)
    return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])


def homographies_dlt(a: np.ndarray, b: np.ndarray, subsets: np.ndarray) -> np.ndarray:
    """Least-squares homographies ``b ~ H·a`` (normalised DLT, no robust loss), one per
    row of index array ``subsets (S, M)``, in one batched SVD: the cheap fit for
    resampled inliers. Returns ``(S, 3, 3)``."""
    Ta, Tb = _conditioner(a), _conditioner(b)
    x, y = (a @ Ta[:2, :2].T + Ta[:2, 2]).T
    u, v = (b @ Tb[:2, :2].T + Tb[:2, 2]).T
    o, z = np.ones_like(x), np.zeros_like(x)
    rows = np.stack((np.column_stack((x, y, o, z, z, z, -u * x, -u * y, -u)),
                     np.column_stack((z, z, z, x, y, o, -v * x, -v * y, -v))), axis=1)  # (N, 2, 9)
    A = rows[subsets].reshape(len(subsets), -1, 9)
    H = np.linalg.svd(A, full_matrices=False)[2][:, -1].reshape(-1, 3, 3)
    H = np.linalg.inv(Tb) @ H @ Ta
    return H / H[:, 2:, 2:]


def feature_prior(prev: np.ndarray, cur: np.ndarray, camera: Camera, mask: np.ndarray, reach: np.ndarray,
                  cfg: EgoConfig) -> np.ndarray | None:
    """A starting road homography when no earlier frame gives one, for any motion: ORB
    features of the road (``mask``) matched into the previous frame's road as far as it
    may have come from (``reach``), RANSAC on the matches that moved. Matches that stay
    put are left out: reflections on the windscreen and the bonnet do not move with the
    road (a stopped car has no moving matches and no start: it is seen as still)."""
    orb = cv2.ORB_create(1000, fastThreshold=5)
    s = 0.5 if cur.shape[1] > 800 else 1.0  # a start needs no more: half size costs a quarter

    def features(img: np.ndarray, m: np.ndarray) -> tuple:
        if s != 1.0:
            img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
            m = cv2.resize(m, (img.shape[1], img.shape[0]), interpolation=cv2.INTER_NEAREST)
        return orb.detectAndCompute(img, m)

    (kc, dc), (kp, dp) = features(cur, mask), features(prev, reach)
    if dc is None or dp is None or len(kc) < 2 or len(kp) < 2:
        return None
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(dc, dp, k=2)
    good = [m[0] for m in pairs if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    a = np.array([kc[m.queryIdx].pt for m in good], np.float64).reshape(-1, 2) / s
    b = np.array([kp[m.trainIdx].pt for m in good], np.float64).reshape(-1, 2) / s
    moved = np.linalg.norm(a - b, axis=1) > cfg.static_px
    if moved.sum() < cfg.min_inliers:
        return None
    k = camera.intrinsics
    H, inl = cv2.findHomography(_undistort(k, a[moved]), _undistort(k, b[moved]), cv2.RANSAC, 3.0 * cfg.ransac,
                                maxIters=1000, confidence=0.999)
    return H if H is not None and inl.sum() >= cfg.min_inliers else None


def _undistort(k, p: np.ndarray) -> np.ndarray:
    if not k.distorted or not len(p):
        return p
    return cv2.undistortPoints(p.reshape(-1, 1, 2), k.K, np.asarray(k.dist), P=k.K).reshape(-1, 2)


def relative_rotation(prev: np.ndarray, cur: np.ndarray, camera: Camera, boxes: np.ndarray, cfg: EgoConfig,
                      scale: float = 0.5) -> tuple[np.ndarray, int] | None:
    """The camera's rotation between two grey frames (``X_prev = R·X_cur + t``) and its
    inlier count, from the whole static scene: an essential matrix (RANSAC) on Lucas-Kanade
    tracks of corners outside the object ``boxes`` at ``scale``; the far field fixes it.
    Tracks that stayed put are left out (the bonnet, reflections on the windscreen)."""
    a_s, b_s = (cv2.resize(x, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) for x in (cur, prev))
    boxes = boxes * scale if len(boxes) else None
    pts = grid_corners(a_s, feature_cell(2 * cfg.cell, a_s.shape[1]), cfg.quality, boxes)
    if len(pts) < cfg.min_inliers:
        return None
    lk = dict(winSize=(21, 21), maxLevel=4, criteria=LK_CRITERIA)
    p1, ok = tracked_both_ways(a_s, b_s, pts.reshape(-1, 1, 2).astype(np.float32), lk, 1.0)
    a, b = pts[ok] / scale, p1[ok] / scale
    moved = np.linalg.norm(a - b, axis=1) > cfg.static_px
    if moved.sum() < cfg.min_inliers:
        return None
    k = camera.intrinsics
    au, bu = _undistort(k, a[moved]), _undistort(k, b[moved])
    E, inl = cv2.findEssentialMat(au, bu, k.K, cv2.RANSAC, 0.999, 2.0 * cfg.ransac)
    if E is None or inl is None or inl.sum() < cfg.min_inliers:
        return None
    n, R, _, inl = cv2.recoverPose(E[:3], au, bu, k.K, mask=inl.copy())
    return (R, int(n)) if n >= cfg.min_inliers else None


@dataclass
class RoadMotion:
    """The road plane's motion between two frames.

    ``H`` maps current to previous undistorted pixels (``x_prev ~ H·x_cur``); ``motion``
    is the camera's (``X_prev = R·X_cur + t``, m); ``normal`` the road's unit normal in the
    current camera frame, pointing down to it (``None`` when the camera barely moved and
    the plane cannot be told); ``samples`` the motions of half the inliers each, whose
    spread is the estimate's uncertainty."""

    H: np.ndarray
    motion: EgoMotion
    normal: np.ndarray | None
    inliers: int
    samples: list[EgoMotion]


def road_motion(prev: np.ndarray, cur: np.ndarray, camera: Camera, mask: np.ndarray, reach: np.ndarray,
                priors: list[np.ndarray], cfg: EgoConfig, rng: np.random.Generator) -> RoadMotion | None:
    """The road homography between two grey frames from corners of the road region
    (``mask``) tracked into the previous frame, RANSAC then least squares on the inliers,
    decomposed with the camera height. It starts from the first of the ``priors`` that
    leads to the road (the last frame's homography, the filtered speed's: the drive goes
    on), else from :func:`feature_prior`, else from the still road; ``reach`` is the
    previous frame's region the road may have come from."""
    k = camera.intrinsics
    K = k.K
    pts = road_corners(cur, mask, cfg.road_features)
    if len(pts) < cfg.min_inliers:
        return None
    rows = mask_rows(mask)

    def fit(start: np.ndarray, passes: list[tuple[int, float]]) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        H = start
        for levels, thr in passes:
            prev_pts, ok = match_road(prev, cur, pts, H, levels, rows)
            if ok.sum() < cfg.min_inliers:
                return None
            a, b = _undistort(k, pts[ok]), _undistort(k, prev_pts[ok])
            H, inl = cv2.findHomography(a, b, cv2.RANSAC, thr, maxIters=500, confidence=0.999)
            if H is None or inl.sum() < cfg.min_inliers:
                return None
        inl = inl.ravel().astype(bool)
        return H, a[inl], b[inl]

    down = road_down(camera)

    def solve(H: np.ndarray) -> tuple[EgoMotion, np.ndarray | None] | None:
        motion, normal = decompose_road(H, K, down, camera.height)
        if float(np.linalg.norm(motion.t)) < cfg.still:
            return motion, None  # hardly moved: the plane's tilt is not seen
        if float(normal @ down) < math.cos(cfg.max_tilt):
            return None  # not the road: a wall or a car's side
        return motion, normal

    found = best = None
    for start in priors:
        found = fit(start, [(1, cfg.ransac)])
        best = solve(found[0]) if found is not None else None
        if best is not None:
            break
    if best is None:
        start = feature_prior(prev, cur, camera, mask, reach, cfg)
        found = fit(start if start is not None else np.eye(3), [(3, 3.0 * cfg.ransac), (1, cfg.ransac)])
        best = solve(found[0]) if found is not None else None
    if best is None:
        return None
    H, a, b = found
    halves = np.array([rng.permutation(len(a))[: len(a) // 2] for _ in range(6)])
    samples = [sol[0] for sol in map(solve, homographies_dlt(a, b, halves)) if sol is not None]
    return RoadMotion(H, best[0], best[1], int(len(a)), samples)


@dataclass
class SpeedFilter:
    """A Kalman filter of the ego's speed with its acceleration (constant acceleration
    driven by white jerk of ``jerk`` m/s³ per √s) and of its yaw rate (a random walk
    driven by ``yaw_accel`` rad/s²), the two independent: smooth values and their 1-sigma
    from noisy per-frame readings, with a gate that refuses a reading far outside what the
    filter expects (a frame whose road was mostly a car). Through frames without a
    reading the speed goes on changing as it did (a car pulling away from the lights goes
    on pulling away), less and less sure; a braking car comes to rest, it does not back up.

    ``x`` (speed m/s, yaw rate rad/s) and ``var`` their variances; ``s`` (speed,
    acceleration m/s²) with its covariance ``P`` is the speed's whole state, started with
    no acceleration, give or take ``accel0``."""

    s: np.ndarray  # (speed m/s, acceleration m/s²)
    P: np.ndarray  # (2, 2)
    yaw: float  # rad/s
    yaw_var: float
    accel0: float  # m/s²: 1-sigma of the acceleration where the filter (re)starts
    refused: int = 0  # readings refused in a row

    @classmethod
    def start(cls, z: np.ndarray, var: np.ndarray, accel0: float) -> "SpeedFilter":
        """A filter at reading ``z`` (speed, yaw rate) of variances ``var``."""
        return cls(np.array([float(z[0]), 0.0]), np.diag([float(var[0]), accel0**2]), float(z[1]), float(var[1]),
                   accel0)

    @property
    def x(self) -> np.ndarray:
        return np.array([self.s[0], self.yaw])

    @property
    def var(self) -> np.ndarray:
        return np.array([self.P[0, 0], self.yaw_var])

    def predict(self, dt: float, jerk: float, yaw_accel: float) -> None:
        F = np.array([[1.0, dt], [0.0, 1.0]])
        moving = self.s[0] >= 0
        self.s = F @ self.s
        self.P = F @ self.P @ F.T + jerk**2 * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
        if moving and self.s[0] < 0:
            self.s = np.zeros(2)  # braked to a halt
        self.yaw_var += (yaw_accel * dt) ** 2

    def _speed_update(self, z: float, r: float) -> tuple[np.ndarray, np.ndarray]:
        gain = self.P[:, 0] / (self.P[0, 0] + r)
        return self.s + gain * (z - self.s[0]), self.P - np.outer(gain, self.P[0])

    def _yaw_update(self, z: float, r: float) -> None:
        g = self.yaw_var / (self.yaw_var + r)
        self.yaw, self.yaw_var = self.yaw + g * (z - self.yaw), (1 - g) * self.yaw_var

    def update(self, z: np.ndarray, var: np.ndarray, gate: float = 4.0, reset_after: int = 3) -> bool:
        """Fuse a reading; refused (``False``) when it lies ``gate`` sigmas away, unless
        ``reset_after`` were refused in a row (then the filter restarts from it)."""
        if np.any((z - self.x) ** 2 > gate * gate * (self.var + var)):
            self.refused += 1
            if self.refused < reset_after:
                return False
            restarted = SpeedFilter.start(z, var, self.accel0)
            self.s, self.P, self.yaw, self.yaw_var = restarted.s, restarted.P, restarted.yaw, restarted.yaw_var
        else:
            self.s, self.P = self._speed_update(float(z[0]), float(var[0]))
            self._yaw_update(float(z[1]), float(var[1]))
        self.refused = 0
        return True

    def associate(self, candidates: tuple[tuple[float, float], ...], speed_var: float, yaw_rate: float,
                  yaw_var: float, p_detect: float, max_speed: float, gate: float = 4.0) -> None:
        """Fuse a reading that offers several speeds, of which at most one is the drive
        (probabilistic data association): ``candidates`` ``(speed, weight)``, the weights
        summing to 1, each with variance ``speed_var``; with probability ``p_detect`` one of
        them is right, the others lie anywhere in ``[0, max_speed]``. The state becomes
        the mixture of "none is right" (the prediction) and each candidate's update, weighed
        by how well it fits the prediction, collapsed to its mean and covariance, so that a
        reading none of whose candidates fits leaves the prediction as it was. The yaw rate
        (from the static scene's rotation, not the road) is updated as usual, within the
        gate."""
        if (yaw_rate - self.yaw) ** 2 <= gate * gate * (self.yaw_var + yaw_var):
            self._yaw_update(yaw_rate, yaw_var)
        S = self.P[0, 0] + speed_var
        z = np.array([c[0] for c in candidates], np.float64)
        w = np.array([c[1] for c in candidates], np.float64)
        fit = w * np.exp(-0.5 * (z - self.s[0]) ** 2 / S) / math.sqrt(2 * math.pi * S)
        beta = np.concatenate(([1 - p_detect], p_detect * fit * max_speed))  # against clutter's 1 / max_speed
        beta /= beta.sum()
        states = [(self.s, self.P)] + [self._speed_update(float(zk), speed_var) for zk in z]
        mean = sum(b * st for b, (st, _) in zip(beta, states))
        self.s = mean
        self.P = sum(b * (P + np.outer(st - mean, st - mean)) for b, (st, P) in zip(beta, states))


class Ego(Stage):
    """Metric ego speed and yaw rate: stereo odometry, or the road plane's homography (direct road alignment where it fails)."""

    name = "ego"
    Config = EgoConfig
    needs_previous = True
    stateful = True
    state_types = (SpeedFilter,)
    uses = ("objects.box", "flow")  # object boxes are left out; the flow stage's flow is used when it ran (stereo)
    provides = ("ego", "ground")

    def __init__(self, config: EgoConfig | None = None) -> None:
        super().__init__(config)
        if self.config.method not in ("auto", "stereo", "mono"):
            raise InputError(f"unknown ego method '{self.config.method}' (auto, stereo or mono)")
        self.guess = DenseGuess()
        self._masks: dict[tuple, np.ndarray] = {}  # road masks by camera: a cache, not state
        self._views: dict[tuple, RoadView] = {}  # direct alignment's road views by camera: a cache
        self.load_state(None)

    def state_dict(self) -> dict:
        return {"filter": self.filter, "prior": self.prior, "normal": self.normal, "normal_at": self.normal_at,
                "tilt": self.tilt, "readings": self.readings}

    def load_state(self, state: dict | None) -> None:
        state = state or {}
        self.filter: SpeedFilter | None = state.get("filter")
        self.prior: np.ndarray | None = state.get("prior")  # last road homography
        self.normal: np.ndarray | None = state.get("normal")  # smoothed road normal, camera frame
        self.normal_at: int | None = state.get("normal_at")  # the frame that last measured it
        # variances (rad²) of a frame's measured road pitch and of the smoothed plane's
        self.tilt: tuple[float, float] = tuple(state.get("tilt", (0.0, 0.0)))
        self.readings: list[tuple[int, float]] = list(state.get("readings", []))  # the last road homographies' speeds

    def _road_masks(self, camera: Camera, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The road region and, for the previous frame, where it may have come from (3x as
        far), both without the object boxes."""
        c = self.config
        key = (camera.intrinsics, camera.T_ego_cam.tobytes(), c.road_range, c.road_width)
        if key not in self._masks:
            self._masks = {key: (road_mask(camera, c.road_range, c.road_width / 2),
                                 road_mask(camera, 3 * c.road_range, c.road_width / 2))}
        road, reach = self._masks[key]
        outside = box_mask(road.shape, boxes)
        if outside is None:
            return road, reach
        return cv2.bitwise_and(road, outside), cv2.bitwise_and(reach, outside)

    def direct(self, prev: np.ndarray, cur: np.ndarray, camera: Camera, boxes: np.ndarray,
               dt: float) -> tuple[EgoEstimate, np.ndarray] | None:
        """The mono measurement by direct road alignment (:mod:`twin.stages.road_align`):
        the rotation from the static scene, the distance searched from standstill to
        ``max_speed``."""
        c = self.config
        rot = relative_rotation(prev, cur, camera, boxes, c)
        if rot is None:
            return None
        R, inliers = rot
        Re = camera.R @ R @ camera.R.T
        yaw_rate = math.atan2(Re[1, 0], Re[0, 0]) / dt

        def move(d: float) -> np.ndarray:
            return EgoMotion.from_ego(camera, dt, d / dt, yaw_rate).t

        # always the whole range, from standstill to max_speed: only there does the halves'
        # disagreement show a road that gives no single answer (within a window around the
        # filtered speed both halves may settle on the same wrong local peak); the filter's
        # gate judges the reading against the drive so far
        lo, hi = 0.0, c.max_speed * dt
        view, keep = self._direct_view(camera, boxes)
        normal = road_down(camera) if self.normal is None else self.normal
        al = road_distance(view.undistort(prev), view.undistort(cur), view, keep, R, move, normal, camera.height,
                           lo, hi)
        if al is None or al.at_edge or al.score < c.direct_score or al.contrast <= c.direct_contrast:
            return None
        if al.sigma / dt > c.lost_sigma:
            # the road's halves disagree: no single answer, but the whole road's peaks
            # are candidates for the filter to weigh against the drive so far
            if not al.candidates:
                return None
            self.prior = None  # no homography to start the next frame's road features from
            total = sum(p for _, p in al.candidates)
            cands = tuple((d / dt, p / total) for d, p in al.candidates)
            var = np.array([max(COARSE / dt, 0.15) ** 2, 0.01 ** 2])  # a candidate is placed on the coarse pass
            return EgoEstimate(cands[0][0], yaw_rate, EgoMotion(R, move(al.candidates[0][0])), inliers, "mono",
                               cands), var
        motion = EgoMotion(R, move(al.distance))
        self.prior = plane_homography(camera.intrinsics.K, motion, normal, camera.height)
        var = np.array([max(al.sigma / dt, 0.15) ** 2, 0.01 ** 2])  # yaw: essential-matrix rotation noise (KITTI)
        return EgoEstimate(al.distance / dt, yaw_rate, motion, inliers, "mono"), var

    def _direct_view(self, camera: Camera, boxes: np.ndarray) -> tuple[RoadView, np.ndarray]:
        """The road view of direct alignment and its pixels to compare: the object boxes, with
        the shadow below each (a third of its height), left out."""
        c = self.config
        key = ("direct", camera.intrinsics, camera.T_ego_cam.tobytes(), c.direct_near, c.road_range, c.road_width)
        if key not in self._views:
            self._views = {key: RoadView.of(camera, c.direct_near, c.road_range, c.road_width / 2)}
        view = self._views[key]
        if not len(boxes):
            return view, view.mask
        grown = np.array(boxes, np.float64)
        grown[:, 3] += (grown[:, 3] - grown[:, 1]) / 3
        h, w = view.mask.shape
        out = box_mask((h, w), grown, view.scale)
        if view.maps is not None:
            out = cv2.remap(out, view.maps[0], view.maps[1], cv2.INTER_NEAREST, borderValue=255)
        return view, view.mask & (out > 0)

    def method(self, frame: FrameInput) -> str:
        """The method for this frame: ``auto`` is stereo where the frame has a right image."""
        if self.config.method != "auto":
            return self.config.method
        return "stereo" if (frame.calib.baseline and frame.load_right is not None) else "mono"

    def measure(self, ctx: Context, dt: float) -> tuple[EgoEstimate, np.ndarray] | None:
        """This frame's measurement and its variances (speed, yaw rate)."""
        c = self.config
        f, p = ctx.frame, ctx.previous
        objects = ctx.objects
        boxes = objects.xyxy[objects.has("box")]
        if self.method(f) == "stereo":
            if f.right is None:
                raise InputError("ego method 'stereo' needs a stereo source (left and right images)")
            est = stereo_odometry(f.image, f.right, p.image, f.calib, dt, c, boxes, ctx.product("flow"), self.guess)
            if est is None:
                return None
            # stereo odometry's frame-to-frame noise: about 1 % of the speed and 0.002 rad/s (KITTI odometry)
            return est, np.array([(0.05 + 0.01 * abs(est.speed)) ** 2, 0.002 ** 2])
        cam = f.calib.camera
        priors = [] if self.prior is None else [self.prior]
        if self.filter is not None:  # the drive as the filter expects it, on the road as last measured
            down = road_down(cam) if self.normal is None else self.normal
            speed = float(self.filter.s[0] + self.filter.s[1] * dt / 2)  # the mean over the frame pair
            motion = EgoMotion.from_ego(cam, dt, speed, float(self.filter.x[1]))
            priors.append(plane_homography(cam.intrinsics.K, motion, down, cam.height))
        gp, gc = grey(p.image), grey(f.image)
        rm = None
        if c.homography:
            rm = road_motion(gp, gc, cam, *self._road_masks(cam, boxes), priors, c, np.random.default_rng(f.index))
        if rm is None:
            self.prior = None
            return self.direct(gp, gc, cam, boxes, dt) if c.direct else None
        self.prior = rm.H
        if rm.normal is not None and np.linalg.norm(rm.motion.t) >= c.plane_travel:
            w = c.ground_smoothing
            if self.normal is None:
                n, self.tilt = rm.normal, (c.tilt_sigma**2, c.tilt_sigma**2)
            else:
                n = (1 - w) * self.normal + w * rm.normal
                step = tilt_of(cam, rm.normal) - tilt_of(cam, self.normal)
                self.tilt = smoothed_tilt_variance(*self.tilt, step, w)
            self.normal, self.normal_at = n / np.linalg.norm(n), f.index
        speed, yaw_rate = camera_to_ego(cam, rm.motion, dt)
        samples = np.array([camera_to_ego(cam, m, dt) for m in rm.samples]).reshape(-1, 2)
        # half-sample spread / √2 is the full sample's; floors for the model's own error
        spread = samples.std(axis=0) / math.sqrt(2) if len(samples) >= 3 else np.array([1.0, 0.05])
        self.readings = [r for r in self.readings if r[0] >= f.index - 8] + [(f.index, speed)]  # ~1 s at 10 Hz
        var = np.maximum(spread, [max(0.15, reading_scatter(self.readings)), 0.003]) ** 2
        return EgoEstimate(speed, yaw_rate, rm.motion, rm.inliers, "mono"), var

    def process(self, ctx: Context) -> dict:
        c = self.config
        given = ctx.frame.ego or {}
        if given.get("speed") is not None and not c.force:
            return {}
        f, p = ctx.frame, ctx.previous
        if p is None or f.load_image is None or p.load_image is None or not f.timestamp - p.timestamp > 0:
            self.filter, self.prior, self.readings = None, None, []  # a new start: nothing carries over
            return {}
        dt = f.timestamp - p.timestamp
        got = self.measure(ctx, dt)
        out: dict = {}
        if self.normal is not None:
            if self.normal_at != f.index:  # carried: the road may have tilted since, as much as it does a frame
                self.tilt = (self.tilt[0], min(self.tilt[1] + self.tilt[0], c.tilt_sigma**2))
            plane = GroundPlane.from_normal(f.calib.camera, self.normal, "mono", updated=self.normal_at == f.index,
                                            pitch_sigma=math.sqrt(self.tilt[1]))
            ctx.provide("ground", plane)
            out["ground"] = plane.as_scene()
        if got is not None and got[0].candidates and self.filter is None:
            got = None  # an ambiguous reading cannot start the filter
        if got is None:
            if self.filter is None:
                return out
            self.filter.predict(dt, c.jerk, c.yaw_accel)
            source = self.method(f)
        elif got[0].candidates:
            est, var = got
            self.filter.predict(dt, c.jerk, c.yaw_accel)
            self.filter.associate(est.candidates, float(var[0]), est.yaw_rate, float(var[1]), c.direct_detect,
                                  c.max_speed)
            source = est.source
        else:
            est, var = got
            z = np.array([est.speed, est.yaw_rate])
            if self.filter is None or est.source == "stereo":  # stereo is metric per frame: smoothing only lags
                self.filter = SpeedFilter.start(z, var, c.accel)
            else:
                self.filter.predict(dt, c.jerk, c.yaw_accel)
                self.filter.update(z, var)
            source = est.source
        if self.filter.var[0] > c.max_sigma ** 2:
            if self.filter.var[0] > c.lost_sigma ** 2:
                self.filter = None  # lost: the next measurement starts afresh
            return out  # coasted too long to write: say nothing rather than guess (it still gates and starts the next)
        (speed, yaw_rate), sigma = self.filter.x, np.sqrt(self.filter.var)
        if -2 * sigma[0] < speed < 0:
            speed = 0.0  # a car does not roll back within the noise
        out["ego"] = {"speed": round(float(speed), 4), "yaw_rate": round(float(yaw_rate), 5),
                      "speed_sigma": round(float(sigma[0]), 4), "yaw_rate_sigma": round(float(sigma[1]), 5),
                      "source": source}
        return out
