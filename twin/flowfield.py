"""Dense optical flow between two frames: sampling it, the flow a static world induces
under a known camera motion, and the flow stage's product.

Convention: ``flow[v, u] = (du, dv)`` in full-resolution pixels is the motion from the
previous to the current frame of the point seen at pixel ``(u, v)`` of the **current**
frame (it was at ``(u − du, v − dv)``); a field may be stored at a ``scale`` of the
image. Ego motion between the frames is :class:`EgoMotion`: the rotation and translation
taking current camera-frame points to previous camera-frame points (``X_prev = R·X_cur +
t``, OpenCV camera axes, metres).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .geometry import Camera


def grey(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def tracked_both_ways(a: np.ndarray, b: np.ndarray, p0: np.ndarray, lk: dict,
                      max_error: float) -> tuple[np.ndarray, np.ndarray]:
    """Lucas-Kanade (options ``lk``) of points ``p0 (N, 1, 2)`` float32 of ``a`` into ``b``:
    the points ``(N, 2)`` and which of them are found, and found back from ``b`` within
    ``max_error`` px of where they started (the forward-backward check)."""
    p1, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p0, None, **lk)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, p1, None, **lk)
    ok = (st.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm((back - p0).reshape(-1, 2), axis=1) < max_error)
    return p1.reshape(-1, 2).astype(np.float64), ok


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
    # the points as a 2D map: cv2.remap takes maps of fewer than 32767 rows and columns
    n = len(uv)
    cols = min(n, 4096)
    pad = -n % cols
    mx, my = (np.pad(c, (0, pad), mode="edge").reshape(-1, cols) for c in (x, y))
    out = cv2.remap(flow, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 2)[:n]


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

    def full(self, width: int, height: int) -> np.ndarray:
        return upsample(self.flow, width, height)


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
