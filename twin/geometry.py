"""Camera, ground-plane and stereo geometry.

Convention (written once, here; the README repeats it):

- **ego frame**: x forward, y left, z up. Origin on the ground plane (z = 0) directly
  below the reference camera's optical centre.
- **camera frame**: OpenCV, x right, y down, z forward along the optical axis.
- **pixels**: u right, v down; integer coordinates are pixel centres (OpenCV).
- **extrinsics**: ``T_ego_cam`` (4x4) maps camera-frame points to the ego frame,
  ``p_ego = R @ p_cam + t``.
- **mounting angles**: ``pitch`` > 0 tilts the optical axis down towards the road,
  ``yaw`` > 0 turns it left, ``roll`` is a right-handed turn about the forward axis.
- **units**: metres, seconds, radians.

Point arrays are ``(N, 2)`` (pixels, ground x/y) or ``(N, 3)`` (3D); functions accept a
single point too and always return 2D arrays.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

# Camera axes expressed in the ego frame for a level camera looking forward:
# cam x (right) = -y, cam y (down) = -z, cam z (forward) = +x.
R_EGO_CAM_LEVEL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _points(a: np.ndarray | list, dim: int) -> np.ndarray:
    pts = np.asarray(a, dtype=np.float64)
    if pts.ndim == 1:
        pts = pts[None]
    if pts.ndim != 2 or pts.shape[1] != dim:
        raise ValueError(f"expected points of shape (N, {dim}), got {np.shape(a)}")
    return pts


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def mounting_rotation(pitch: float = 0.0, roll: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    """``R_ego_cam`` of a camera with the given mounting angles (see module convention)."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll) @ R_EGO_CAM_LEVEL


def transform(R: np.ndarray, t: np.ndarray | list) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64)
    return T


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics with optional OpenCV distortion ``(k1, k2, p1, p2[, k3, ...])``.

    Convention: pixels; ``width`` x ``height`` is the image size the values refer to.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    dist: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy, *self.dist)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"intrinsics must be finite numbers, got fx={self.fx}, fy={self.fy}, cx={self.cx}, "
                             f"cy={self.cy}, dist={list(self.dist)}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def distorted(self) -> bool:
        return any(abs(d) > 0 for d in self.dist)

    @functools.cached_property
    def max_radius(self) -> float:
        """Largest normalised image radius ``|(x/z, y/z)|`` the radial distortion maps one
        to one: beyond it the polynomial folds back and a point far outside the view would
        land inside the image (inf without distortion)."""
        d = list(self.dist) + [0.0] * (8 - len(self.dist))
        k1, k2, _, _, k3, k4, k5, k6 = d[:8]
        if not self.distorted:
            return math.inf
        r = np.linspace(0.0, 4.0, 4001)
        r2 = r * r
        rd = r * (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        falls = np.flatnonzero(np.diff(rd) <= 0)
        return float(r[falls[0]]) if len(falls) else math.inf

    def scaled(self, s: float) -> "Intrinsics":
        """Intrinsics of the image resized by ``s`` (pixel centres kept consistent)."""
        return Intrinsics(
            self.fx * s, self.fy * s, (self.cx + 0.5) * s - 0.5, (self.cy + 0.5) * s - 0.5,
            round(self.width * s), round(self.height * s), self.dist,
        )


@dataclass(frozen=True)
class Camera:
    """A calibrated camera mounted on the ego vehicle.

    Convention: ``T_ego_cam`` maps OpenCV camera-frame points to the ego frame.
    """

    intrinsics: Intrinsics
    T_ego_cam: np.ndarray = field(default_factory=lambda: transform(R_EGO_CAM_LEVEL, [0, 0, 1.5]))

    def __post_init__(self) -> None:
        T = np.asarray(self.T_ego_cam, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_ego_cam must be 4x4, got {T.shape}")
        if not np.isfinite(T).all():
            raise ValueError("T_ego_cam holds a non-finite number")
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("T_ego_cam rotation is not a proper rotation matrix")
        object.__setattr__(self, "T_ego_cam", T)

    @classmethod
    def mounted(cls, intrinsics: Intrinsics, height: float, pitch: float = 0.0,
                roll: float = 0.0, yaw: float = 0.0) -> "Camera":
        """A camera ``height`` metres above the ego origin with the given mounting angles."""
        return cls(intrinsics, transform(mounting_rotation(pitch, roll, yaw), [0.0, 0.0, height]))

    @property
    def R(self) -> np.ndarray:
        return self.T_ego_cam[:3, :3]

    @property
    def t(self) -> np.ndarray:
        return self.T_ego_cam[:3, 3]

    @property
    def height(self) -> float:
        """Height of the optical centre above the ground plane (m)."""
        return float(self.t[2])

    @property
    def pitch(self) -> float:
        """Downward tilt of the optical axis (rad)."""
        axis = self.R[:, 2]
        return float(np.arcsin(np.clip(-axis[2], -1.0, 1.0)))

    @property
    def roll(self) -> float:
        """Right-handed turn about the forward axis (rad; :func:`mounting_rotation`)."""
        M = self.R @ R_EGO_CAM_LEVEL.T
        return float(np.arctan2(M[2, 1], M[2, 2]))

    def cam_to_ego(self, p_cam: np.ndarray) -> np.ndarray:
        return _points(p_cam, 3) @ self.R.T + self.t

    def ego_to_cam(self, p_ego: np.ndarray) -> np.ndarray:
        return (_points(p_ego, 3) - self.t) @ self.R

    def pixel_to_ray(self, uv: np.ndarray) -> np.ndarray:
        """Unit viewing rays ``(N, 3)`` in the camera frame through pixels ``uv`` (distortion removed)."""
        uv = _points(uv, 2)
        k = self.intrinsics
        if k.distorted:
            xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), k.K, np.asarray(k.dist)).reshape(-1, 2)
        else:
            xy = np.column_stack(((uv[:, 0] - k.cx) / k.fx, (uv[:, 1] - k.cy) / k.fy))
        rays = np.column_stack((xy, np.ones(len(xy))))
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def project(self, p_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels ``(N, 2)`` of camera-frame points and a mask of those in front (z > 0) and
        within the radius the lens distortion maps one to one."""
        p = _points(p_cam, 3)
        valid = p[:, 2] > 1e-9
        z = np.where(valid, p[:, 2], 1.0)
        k = self.intrinsics
        if k.distorted:
            valid &= np.hypot(p[:, 0] / z, p[:, 1] / z) < k.max_radius
            uv, _ = cv2.projectPoints(np.column_stack((p[:, :2] / z[:, None], np.ones(len(p)))),
                                      np.zeros(3), np.zeros(3), k.K, np.asarray(k.dist))
            uv = uv.reshape(-1, 2)
        else:
            uv = np.column_stack((k.fx * p[:, 0] / z + k.cx, k.fy * p[:, 1] / z + k.cy))
        return uv, valid

    def project_ego(self, p_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels of ego-frame points and a mask of those in front of the camera."""
        return self.project(self.ego_to_cam(p_ego))

    def pixel_to_ground(self, uv: np.ndarray, z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Ego-frame points ``(N, 3)`` where pixel rays meet the plane at height ``z``.

        The mask is False where the ray runs parallel to or away from the plane (at or above
        the horizon for ``z = 0``); those points are NaN.
        """
        rays = self.pixel_to_ray(uv) @ self.R.T  # ray directions in ego frame
        dz = rays[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (z - self.t[2]) / dz
        valid = np.isfinite(s) & (s > 0)
        pts = self.t + rays * np.where(valid, s, np.nan)[:, None]
        return pts, valid

    def ground_homography(self) -> np.ndarray:
        """3x3 homography from ground-plane ``(x, y, 1)`` (ego, z = 0) to undistorted pixels."""
        Rce = self.R.T  # ego -> camera rotation
        M = np.column_stack((Rce[:, 0], Rce[:, 1], -Rce @ self.t))
        H = self.intrinsics.K @ M
        return H / np.linalg.norm(H)  # H[2, 2] is 0 for a level camera: scale by the norm

    def horizon_v(self) -> float:
        """Image row where the ground's vanishing line crosses the principal point column,
        for the ego's forward direction (undistorted pixels)."""
        d = self.R.T @ np.array([1.0, 0.0, 0.0])  # forward direction in the camera frame
        k = self.intrinsics
        return float(k.fy * d[1] / d[2] + k.cy)


@dataclass(frozen=True)
class BevGrid:
    """A bird's-eye-view raster of the ground plane.

    Convention: row 0 is the far edge (``x_max``), rows grow towards the ego; column 0 is
    the left edge (``y_max``), columns grow to the right. ``resolution`` in metres/pixel.
    """

    x_min: float = 0.0
    x_max: float = 60.0
    y_min: float = -15.0
    y_max: float = 15.0
    resolution: float = 0.1

    @property
    def shape(self) -> tuple[int, int]:
        return (round((self.x_max - self.x_min) / self.resolution),
                round((self.y_max - self.y_min) / self.resolution))

    @property
    def ground_from_bev(self) -> np.ndarray:
        """3x3 affine map from BEV pixel ``(col, row, 1)`` to ground ``(x, y, 1)``."""
        r = self.resolution
        return np.array([[0.0, -r, self.x_max], [-r, 0.0, self.y_max], [0.0, 0.0, 1.0]])

    def to_bev(self, xy: np.ndarray) -> np.ndarray:
        """BEV pixel ``(col, row)`` of ground points ``(x, y)``."""
        xy = _points(xy, 2)
        return np.column_stack(((self.y_max - xy[:, 1]) / self.resolution,
                                (self.x_max - xy[:, 0]) / self.resolution))

    def to_ground(self, colrow: np.ndarray) -> np.ndarray:
        cr = _points(colrow, 2)
        return np.column_stack((self.x_max - cr[:, 1] * self.resolution,
                                self.y_max - cr[:, 0] * self.resolution))


def image_from_bev(camera: Camera, grid: BevGrid) -> np.ndarray:
    """Homography from BEV pixels to (undistorted) image pixels."""
    return camera.ground_homography() @ grid.ground_from_bev


def warp_to_bev(image: np.ndarray, camera: Camera, grid: BevGrid,
                interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """Resample ``image`` onto the ground-plane grid (the image must be undistorted)."""
    h, w = grid.shape
    return cv2.warpPerspective(image, image_from_bev(camera, grid), (w, h),
                               flags=interpolation | cv2.WARP_INVERSE_MAP)


@dataclass(frozen=True)
class StereoRig:
    """A rectified stereo pair: the left camera is the reference, the right one sits
    ``baseline`` metres to its right (camera +x). ``doffs`` is the Middlebury principal
    point offset between the two images (0 for KITTI-style rectification).
    """

    left: Camera
    baseline: float
    doffs: float = 0.0

    def __post_init__(self) -> None:
        if not self.baseline > 0:
            raise ValueError(f"stereo baseline must be positive, got {self.baseline}")

    def depth(self, disparity: np.ndarray) -> np.ndarray:
        """Depth ``Z = f·B / (d + doffs)`` in metres; NaN where disparity is not positive."""
        d = np.asarray(disparity, dtype=np.float64) + self.doffs
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(d > 0, self.left.intrinsics.fx * self.baseline / d, np.nan)

    def disparity(self, depth: np.ndarray) -> np.ndarray:
        z = np.asarray(depth, dtype=np.float64)
        return self.left.intrinsics.fx * self.baseline / z - self.doffs

    def triangulate(self, u: np.ndarray, v: np.ndarray, disparity: np.ndarray) -> np.ndarray:
        """Camera-frame points ``(N, 3)``: ``Z = f·B/d``, ``X = x·Z/f``, ``Y = y·Z/f``."""
        k = self.left.intrinsics
        z = self.depth(np.ravel(disparity))
        x = (np.ravel(u) - k.cx) * z / k.fx
        y = (np.ravel(v) - k.cy) * z / k.fy
        return np.column_stack((x, y, z))


def box_mask(shape: tuple[int, int], boxes: np.ndarray | None, s: float = 1.0) -> np.ndarray | None:
    """uint8 mask of an image of ``shape``: 0 inside the ``boxes`` (scaled by ``s``), 255
    elsewhere; None without boxes."""
    if boxes is None or not len(boxes):
        return None
    mask = np.full(shape, 255, np.uint8)
    for x1, y1, x2, y2 in np.round(np.asarray(boxes) * s).astype(int):
        mask[max(y1, 0):max(y2 + 1, 0), max(x1, 0):max(x2 + 1, 0)] = 0
    return mask
