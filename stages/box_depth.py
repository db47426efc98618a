"""Object depth from a depth map and vehicle yaw from bird's-eye points: helpers of the
stereo and motion stages and of ``twin eval depth`` (no stage).

- **robust box depth** (road-sign paper, "improved centroid depth filtering"): sample
  pixels inside the box (never outside it), drop invalid or non-positive depths, sort,
  average the middle part. Compared in ``twin eval depth`` with the plain centre pixel
  and the box median; :func:`surface_depth` and :func:`near_face_depth` find the nearest
  surface in the box instead.
- **errors**: stereo ``σZ = Z²·σd / (f·B)`` (grows with Z²), shrunk for a statistic of
  many matching blocks (:func:`box_statistic_sigma`); :func:`gated_box_depths` looks for
  a box's stereo depth only where its monocular range allows the object to be.
- **yaw** of a vehicle from its stereo points seen from above: a rectangle / L-shape fit
  (search over angles with the closeness criterion of Zhang et al., "Efficient L-shape
  fitting for vehicle detection using laser scanners", IV 2017).

Convention (see :mod:`twin.geometry`): boxes are ``(x1, y1, x2, y2)`` pixels and a pixel
``(u, v)`` is inside when ``x1 <= u <= x2`` and ``y1 <= v <= y2`` (integer coordinates
are pixel centres); depth maps hold camera-frame ``Z`` in metres, NaN / inf / ``<= 0``
where unknown; bird's-eye points are ego ``(x, y)`` metres; yaw is about ego z, 0 =
facing +x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from twin.calib import Calibration
from twin.geometry import Camera
from twin.lifting import height_sigmas, lift_ground, size_priors
from twin.objects import Objects
from twin.products import StereoResult

DEFAULT_SAMPLES = 256
DEFAULT_KEEP = 0.5


def box_pixel_range(box, shape: tuple[int, ...]) -> tuple[int, int, int, int] | None:
    """Integer pixel ranges ``(u0, v0, u1, v1)`` (end exclusive) of the pixels inside
    ``box`` and the image of ``shape``; None when none is."""
    x1, y1, x2, y2 = (float(b) for b in box)
    h, w = shape[:2]
    u0, v0 = max(math.ceil(x1), 0), max(math.ceil(y1), 0)
    u1, v1 = min(math.floor(x2), w - 1) + 1, min(math.floor(y2), h - 1) + 1
    if u1 <= u0 or v1 <= v0:
        return None
    return u0, v0, u1, v1


def sample_box(depth: np.ndarray, box, n: int = DEFAULT_SAMPLES,
               rng: np.random.Generator | int | None = 0,
               z_range: tuple[float, float] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Up to ``n`` random pixels ``(u, v, z)`` inside ``box`` with a valid depth.

    Invalid pixels (NaN, inf, ``<= 0``, and outside ``z_range = (lo, hi)`` when given)
    are dropped before drawing, so a box with at least ``n`` valid pixels always yields
    ``n`` samples; one with fewer yields them all. ``rng`` is a generator or a seed (the
    default seed 0 makes results reproducible).
    """
    r = box_pixel_range(box, depth.shape)
    empty = np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float64)
    if r is None:
        return empty
    u0, v0, u1, v1 = r
    patch = np.asarray(depth[v0:v1, u0:u1], dtype=np.float64)
    ok = np.isfinite(patch) & (patch > 0)
    if z_range is not None:
        ok &= (patch >= z_range[0]) & (patch <= z_range[1])
    flat = np.flatnonzero(ok)
    if flat.size == 0:
        return empty
    if flat.size > n:
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        flat = np.sort(gen.choice(flat, size=n, replace=False))
    vv, uu = np.divmod(flat, patch.shape[1])
    return uu + u0, vv + v0, patch.ravel()[flat]


def middle_mask(values: np.ndarray, keep_fraction: float = DEFAULT_KEEP) -> np.ndarray:
    """Which values fall in the middle ``keep_fraction`` by rank (as many dropped at each end)."""
    if not 0 < keep_fraction <= 1:
        raise ValueError(f"keep_fraction must be in (0, 1], got {keep_fraction}")
    z = np.asarray(values, dtype=np.float64).ravel()
    drop = int(z.size * (1.0 - keep_fraction) / 2.0)
    rank = np.empty(z.size, np.int64)
    rank[np.argsort(z, kind="stable")] = np.arange(z.size)
    return (rank >= drop) & (rank < z.size - drop)


def middle_mean(values: np.ndarray, keep_fraction: float = DEFAULT_KEEP) -> float:
    """Mean of the middle ``keep_fraction`` of the sorted values (NaN when empty)."""
    z = np.asarray(values, dtype=np.float64).ravel()
    keep = middle_mask(z, keep_fraction)
    return float(z[keep].mean()) if keep.any() else float("nan")


def robust_box_depth(depth: np.ndarray, box, n: int = DEFAULT_SAMPLES,
                     keep_fraction: float = DEFAULT_KEEP,
                     rng: np.random.Generator | int | None = 0) -> float:
    """The road-sign paper's box depth: ``n`` random valid pixels inside the box, sorted,
    the middle ``keep_fraction`` averaged. NaN when the box has no valid pixel."""
    return middle_mean(sample_box(depth, box, n, rng)[2], keep_fraction)


def surface_depth(depth: np.ndarray, box, n: int = DEFAULT_SAMPLES, keep_fraction: float = DEFAULT_KEEP,
                  min_share: float = 0.2, gap: float = 0.08,
                  rng: np.random.Generator | int | None = 0, z_range: tuple[float, float] | None = None) -> float:
    """Depth of the nearest surface that fills at least ``min_share`` of a box: the sorted
    samples split where consecutive depths jump by more than ``gap`` (relative), the first
    large enough group's middle ``keep_fraction`` averaged. Unlike :func:`robust_box_depth`
    it is not pulled away by background that a loose box takes in (a car's box reaching up
    to the bus behind it); unlike :func:`near_face_depth` it is no low quantile, which
    disparity noise pulls nearer (by about one pixel's noise, 10 % at 5 px disparity).
    ``z_range`` as in :func:`sample_box`. NaN when the box has no valid pixel."""
    group = nearest_surface(np.sort(sample_box(depth, box, n, rng, z_range)[2]), min_share, gap)
    return middle_mean(group, keep_fraction) if group.size else float("nan")


def nearest_surface(z_sorted: np.ndarray, min_share: float = 0.2, gap: float = 0.08) -> np.ndarray:
    """The first group of sorted depths (split where they jump by more than ``gap``,
    relative) that holds at least ``min_share`` of them; all of them if none does."""
    if z_sorted.size == 0:
        return z_sorted
    cuts = np.flatnonzero(np.diff(z_sorted) > gap * z_sorted[:-1]) + 1
    for group in np.split(z_sorted, cuts):
        if group.size >= min_share * z_sorted.size:
            return group
    return z_sorted


def near_face_depth(depth: np.ndarray, box, n: int = DEFAULT_SAMPLES, quantile: float = 0.15,
                    min_share: float = 0.2, gap: float = 0.08,
                    rng: np.random.Generator | int | None = 0, z_range: tuple[float, float] | None = None) -> float:
    """Depth of the nearest part of the nearest surface in a box: a low ``quantile`` of
    :func:`nearest_surface`. Where a vehicle is seen obliquely its visible side spans its
    length, so the surface's middle depends on the viewing angle; its near end does not
    (it is the near corner, what lifting places the box by). ``z_range`` keeps only
    depths where the object can be (e.g. around its monocular range), so that a nearer
    occluder in the box is not taken for it. NaN without valid pixels."""
    group = nearest_surface(np.sort(sample_box(depth, box, n, rng, z_range)[2]), min_share, gap)
    return float(np.quantile(group, quantile)) if group.size else float("nan")


def center_depth(depth: np.ndarray, box) -> float:
    """Depth at the box's centre pixel (NaN when that pixel is invalid or outside)."""
    x1, y1, x2, y2 = (float(b) for b in box)
    u, v = int(round((x1 + x2) / 2)), int(round((y1 + y2) / 2))
    h, w = depth.shape[:2]
    if not (0 <= u < w and 0 <= v < h):
        return float("nan")
    z = float(depth[v, u])
    return z if math.isfinite(z) and z > 0 else float("nan")


def median_box_depth(depth: np.ndarray, box) -> float:
    """Median of every valid depth inside the box (NaN when none)."""
    r = box_pixel_range(box, depth.shape)
    if r is None:
        return float("nan")
    u0, v0, u1, v1 = r
    patch = np.asarray(depth[v0:v1, u0:u1], dtype=np.float64)
    z = patch[np.isfinite(patch) & (patch > 0)]
    return float(np.median(z)) if z.size else float("nan")


def draw_box_samples(image: np.ndarray, box, u: np.ndarray, v: np.ndarray, z: np.ndarray,
                     keep_fraction: float = DEFAULT_KEEP) -> np.ndarray:
    """Debug image: the box (white), its samples kept for the average (green) and those
    dropped as too near or too far (red), and the estimate written above the box."""
    import cv2

    out = image.copy() if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    x1, y1, x2, y2 = (int(round(float(b))) for b in box)
    cv2.rectangle(out, (x1, y1), (x2, y2), (255, 255, 255), 1)
    keep = middle_mask(z, keep_fraction) if len(z) else np.zeros(0, bool)
    out[v[~keep], u[~keep]] = (0, 0, 255)
    out[v[keep], u[keep]] = (0, 255, 0)
    if keep.any():
        cv2.putText(out, f"{float(np.mean(z[keep])):.2f} m", (x1, max(y1 - 4, 10)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return out


# -- expected errors and fusion ------------------------------------------------------------

def stereo_depth_sigma(z, focal: float, baseline: float, disparity_sigma: float = 0.5):
    """Standard deviation of stereo depth: ``σZ = Z²·σd / (f·B)`` (first order in
    ``Z = f·B/d``); ``focal`` and ``disparity_sigma`` in the same pixels."""
    z = np.asarray(z, dtype=np.float64)
    out = z * z * disparity_sigma / (focal * baseline)
    return float(out) if out.ndim == 0 else out


def box_statistic_sigma(pixel_sigma, box, scale: float = 1.0, block_size: int = 5):
    """Error of a statistic of many disparities in a box (a median, a middle mean) from
    the error ``pixel_sigma`` of one: the matcher's blocks of ``block_size`` px at matching
    resolution ``scale`` err independently of each other, the pixels of one block
    together, so the box holds about ``area / block_size²`` independent errors."""
    x1, y1, x2, y2 = (float(b) for b in box)
    blocks = max((x2 - x1) * scale * (y2 - y1) * scale / block_size**2, 1.0)
    return pixel_sigma / math.sqrt(blocks)


# -- 3D positions ----------------------------------------------------------------------------

def pixel_point(camera: Camera, u, v, z) -> np.ndarray:
    """Ego-frame points ``(N, 3)`` of pixels at camera depth ``Z``: ``X = x·Z/f``,
    ``Y = y·Z/f`` in the camera frame (distortion removed), then the ego frame."""
    uv = np.column_stack((np.ravel(u), np.ravel(v))).astype(np.float64)
    rays = camera.pixel_to_ray(uv)
    p_cam = rays / rays[:, 2:3] * np.ravel(np.asarray(z, dtype=np.float64))[:, None]
    return camera.cam_to_ego(p_cam)


# -- yaw -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class RectFit:
    """A rectangle fitted to bird's-eye points: ``yaw`` of its long side in
    ``[-pi/2, pi/2)`` (a shape alone cannot tell front from back), ``centre`` ego
    ``(x, y)``, ``size`` (length, width), ``score`` of the criterion."""

    yaw: float
    centre: tuple[float, float]
    size: tuple[float, float]
    score: float

    def corners(self) -> np.ndarray:
        """The 4 corners ``(4, 2)`` in ego ``(x, y)``, counter-clockwise."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        ax, ay = np.array([c, s]), np.array([-s, c])
        hl, hw = self.size[0] / 2, self.size[1] / 2
        ctr = np.asarray(self.centre)
        return np.array([ctr + hl * ax - hw * ay, ctr + hl * ax + hw * ay,
                         ctr - hl * ax + hw * ay, ctr - hl * ax - hw * ay])


def wrap_angle(a):
    """Angle(s) wrapped to ``[-pi, pi)``."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def fit_rectangle(points_xy, angle_step: float = math.radians(1.0), d0: float = 0.2,
                  min_size: tuple[float, float] = (0.0, 0.0),
                  viewpoint: tuple[float, float] = (0.0, 0.0)) -> RectFit:
    """Search-based rectangle / L-shape fit (closeness criterion), all angles at once.

    For each candidate angle θ in ``[0, π/2)`` the points are projected on the two axes;
    each point's distance to the nearer rectangle edge is ``d``; the score is
    ``Σ 1 / (d + d0)`` (``d0`` in metres: about the points' noise, stereo points being
    noisier than LiDAR's 1 cm; added rather than clipped as in the paper so that a thin,
    noisy set of points still prefers the angle its edges run along). The best θ gives
    the rectangle spanned by the points.
    A side shorter than ``min_size`` (length, width) is extended away from
    ``viewpoint`` (the camera sees only the near sides of an object).
    """
    p = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    if len(p) < 3:
        raise ValueError(f"need at least 3 points to fit a rectangle, got {len(p)}")
    theta = np.arange(0.0, math.pi / 2, angle_step)
    e1 = np.stack((np.cos(theta), np.sin(theta)), axis=1)  # (K, 2)
    e2 = np.stack((-np.sin(theta), np.cos(theta)), axis=1)
    mean = p.mean(axis=0)
    q = p - mean
    c1, c2 = e1 @ q.T, e2 @ q.T  # (K, N)

    def edge_dist(c: np.ndarray) -> np.ndarray:
        lo, hi = c.min(axis=1, keepdims=True), c.max(axis=1, keepdims=True)
        return np.minimum(hi - c, c - lo)

    d = np.minimum(edge_dist(c1), edge_dist(c2))
    score = (1.0 / (d + d0)).sum(axis=1)
    k = int(np.argmax(score))
    axes = (e1[k], e2[k])
    ext = [[float(c1[k].min()), float(c1[k].max())], [float(c2[k].min()), float(c2[k].max())]]
    lens = (ext[0][1] - ext[0][0], ext[1][1] - ext[1][0])
    long_first = _long_axis_first(lens[0], lens[1], min_size)
    need = min_size if long_first else (min_size[1], min_size[0])
    view = np.asarray(viewpoint, dtype=np.float64) - mean
    for i in range(2):  # extend short sides away from the viewpoint
        lo, hi = ext[i]
        short = need[i] - (hi - lo)
        if short > 0:
            if float(view @ axes[i]) <= (lo + hi) / 2:
                ext[i][1] = hi + short
            else:
                ext[i][0] = lo - short
    centre = mean + axes[0] * sum(ext[0]) / 2 + axes[1] * sum(ext[1]) / 2
    lens = (ext[0][1] - ext[0][0], ext[1][1] - ext[1][0])
    if long_first:
        yaw, size = theta[k], lens
    else:
        yaw, size = theta[k] + math.pi / 2, (lens[1], lens[0])
    yaw = float(wrap_angle(yaw))
    if yaw >= math.pi / 2:  # the long side's direction is defined modulo pi
        yaw -= math.pi
    return RectFit(yaw, (float(centre[0]), float(centre[1])), (float(size[0]), float(size[1])),
                   float(score[k]))


def _long_axis_first(len1: float, len2: float, min_size: tuple[float, float]) -> bool:
    """Whether fitted axis 1 is the object's length. Without a size prior the longer
    extent is the length; with one, the longer extent is the length unless it is closer
    (in ratio) to the prior width than to the prior length (a rear face seen alone)."""
    L, W = min_size
    if L <= 0 or W <= 0:
        return len1 >= len2
    longer = max(len1, len2, 1e-6)
    is_width = abs(math.log(longer / W)) < abs(math.log(longer / L))
    return (len1 >= len2) != is_width


def gated_box_depths(objects: Objects, depth: np.ndarray, calib: Calibration, stereo: StereoResult,
                     statistic) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per object: the monocular near-face depth of lifting, the box's stereo depth by
    ``statistic(depth, box, n, z_range=...)`` (:func:`surface_depth`,
    :func:`near_face_depth`; NaN where none) and the error one pixel's disparity noise
    gives it (matching at ``stereo.scale`` coarsens it), all ``(N,)`` m.

    The stereo depth is looked for only where the monocular cues allow the object to be
    (within ``stereo.depth_gate`` sigmas, at least ``stereo.depth_gate_floor`` of its
    range): a nearer occluder (or the road) in a far object's box is not the object."""
    mono = lift_ground(calib.camera, objects.xyxy, size_priors(objects.cls), objects.flag("truncated"),
                       height_sigma=height_sigmas(objects.cls))
    gate = np.maximum(stereo.depth_gate * mono["near_sigma"], stereo.depth_gate_floor * mono["near_depth"])
    z = np.array([statistic(depth, b, stereo.box_samples, z_range=(zm - g, zm + g))
                  for b, zm, g in zip(objects.xyxy, mono["near_depth"], gate)], np.float64).reshape(-1)
    sigma = stereo_depth_sigma(z, calib.camera.intrinsics.fx, calib.baseline, stereo.disparity_sigma / stereo.scale)
    return mono["near_depth"], z, sigma
