"""Direct road alignment: the distance driven between two frames from the road's pixels
themselves, where the road has too little texture for feature tracks.

Smooth, JPEG-compressed asphalt at a few metres a frame leaves Lucas-Kanade a handful of
corners (the Tesla front camera at 5 fps keeps 10-30 of 300), but the road still carries
shadows, tar seams, dash ends and worn paint. Here the camera's rotation comes from the
whole static scene (an essential matrix on feature tracks outside the object boxes: the
far field fixes it), the translation's direction from the ego's arc, and only its length
``d`` is searched: for each ``d`` the previous frame's road is warped onto the current
one by the plane's homography ``K (R + t(d)·nᵀ/h) K⁻¹`` and compared with normalised
cross-correlation of high-passed images (lighting, vignetting and the lens's shading
left out). The best ``d`` is refined on a finer grid; the left and right halves of the
road, searched on their own, give the uncertainty.

Convention: camera frame as OpenCV, motion ``X_prev = R·X_cur + t`` (m), images grey.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from twin.geometry import Camera, Intrinsics


@dataclass(frozen=True)
class RoadView:
    """The road region of a camera at ``scale``, in undistorted pixels.

    ``maps`` undistort a ``scale``-sized image (``None`` for a lens without distortion);
    ``K`` is the undistorted camera matrix at that scale; ``mask`` (bool) the pixels whose
    rays meet the calibrated road between ``near`` and ``far`` m ahead, within ``half_width``
    m either side, and come from inside the image; ``rows`` the rows that hold it."""

    K: np.ndarray
    maps: tuple[np.ndarray, np.ndarray] | None
    mask: np.ndarray
    rows: tuple[int, int]
    scale: float

    @classmethod
    def of(cls, camera: Camera, near: float, far: float, half_width: float, scale: float = 0.5) -> "RoadView":
        k = camera.intrinsics
        w, h = round(k.width * scale), round(k.height * scale)
        Kd = k.K.copy()
        Kd[:2] *= scale
        Kd[:2, 2] += 0.5 * scale - 0.5  # pixel centres at integer coordinates, before and after the resize
        maps = None
        if k.distorted:
            maps = cv2.initUndistortRectifyMap(Kd, np.asarray(k.dist), None, Kd, (w, h), cv2.CV_32FC1)
        # the view as a camera of its own: undistorted, at this scale, mounted alike
        view = Camera(Intrinsics(Kd[0, 0], Kd[1, 1], Kd[0, 2], Kd[1, 2], w, h), camera.T_ego_cam)
        uu, vv = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        g, hit = view.pixel_to_ground(np.column_stack((uu.ravel(), vv.ravel())))
        with np.errstate(invalid="ignore"):
            mask = hit & (g[:, 0] > near) & (g[:, 0] < far) & (np.abs(g[:, 1]) < half_width)
        if maps is not None:  # undistorted pixels that come from inside the distorted image
            mx, my = maps[0].ravel(), maps[1].ravel()
            mask &= (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)
        mask = mask.reshape(h, w)
        rows = np.flatnonzero(mask.any(axis=1))
        span = (int(rows[0]), int(rows[-1]) + 1) if len(rows) else (0, 0)
        return cls(Kd, maps, mask, span, scale)

    def undistort(self, grey: np.ndarray) -> np.ndarray:
        """The image at this view's scale, undistorted, as float32."""
        small = cv2.resize(grey, (self.mask.shape[1], self.mask.shape[0]), interpolation=cv2.INTER_AREA)
        if self.maps is not None:
            small = cv2.remap(small, self.maps[0], self.maps[1], cv2.INTER_LINEAR)
        return small.astype(np.float32)


COARSE = 0.1  # m: the step of the search's first, whole-range pass


def highpass(img: np.ndarray, sigma: float = 2.0) -> np.ndarray:
    """The image less its blur: texture and edges, without lighting, vignetting or shading."""
    return img - cv2.GaussianBlur(img, (0, 0), sigma)


def road_distance(prev: np.ndarray, cur: np.ndarray, view: RoadView, keep: np.ndarray, R: np.ndarray,
                  move: Callable[[float], np.ndarray], normal: np.ndarray, height: float, lo: float, hi: float,
                  coarse: float = COARSE, fine: float = 0.02, baseline: float = 1.0,
                  candidates: int = 3) -> "Alignment | None":
    """The distance driven between two frames by direct road alignment (see module).

    ``prev``/``cur``: :meth:`RoadView.undistort` images; ``keep`` (bool, the view's shape):
    road pixels to compare (object boxes left out); ``R`` the camera's rotation between the
    frames; ``move(d)`` the camera translation ``t`` for a drive of ``d`` m; ``normal``
    the road's unit normal in the camera frame (down) and ``height`` the camera's above it.
    ``d`` is searched in ``[lo, hi]`` m, on a ``coarse`` grid, then a ``fine`` one around
    the best; the whole road's ``candidates`` most prominent peaks are kept as well, for a
    road whose halves disagree. Returns ``None`` when the road has fewer than 500 pixels
    to compare."""
    v0, v1 = view.rows
    hc = highpass(cur)[v0:v1]
    hp = highpass(prev)
    # what did not change between the frames moves with the camera (the bonnet, dashboard
    # reflections on the windscreen) and would pull the search to standstill: left out
    texture = np.abs(hc)
    mask = keep[v0:v1] & ~((texture > 2.0) & (np.abs(hc - hp[v0:v1]) < 0.25 * texture))
    if np.count_nonzero(mask) < 500:
        return None
    K, Kinv = view.K, np.linalg.inv(view.K)
    # only the road's pixels are mapped and sampled (not whole warped images), the left
    # half's first: each half's sums come from one slice
    ys, xs = np.nonzero(mask[::2, ::2])  # every other pixel: the high-passed texture is ~2 px wide
    ys, xs = ys * 2, xs * 2
    on_left = xs < int(round(K[0, 2]))  # the road left of the camera's column
    order = np.argsort(~on_left, kind="stable")
    ys, xs, n_left = ys[order], xs[order], int(on_left.sum())
    pts = np.stack((xs.astype(np.float64), ys + float(v0), np.ones(len(xs))))  # view pixels (3, N)
    b = hc[ys, xs].astype(np.float64)
    cols = 1024  # cv2.remap takes maps under 32767 px a side: the samples as rows of 1024
    rows = -(-len(xs) // cols)

    def sample(H: np.ndarray) -> np.ndarray:
        q = H @ pts
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.full((2, rows * cols), -1.0, np.float32)
            uv[:, : len(xs)] = q[:2] / q[2]
        got = cv2.remap(hp, uv[0].reshape(rows, cols), uv[1].reshape(rows, cols), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))
        return got.ravel()[: len(xs)].astype(np.float64)

    def scores(ds: np.ndarray) -> np.ndarray:
        """NCC per distance of the whole road, its left and its right half: ``(len(ds), 3)``
        (-1 where a part has too few pixels). The halves' sums make the whole's."""
        out = np.full((len(ds), 3), -1.0)
        for i, d in enumerate(ds):
            a = sample(K @ (R + np.outer(move(float(d)), normal) / height) @ Kinv)
            ok = np.isfinite(a)
            sums = []
            for part in (slice(0, n_left), slice(n_left, None)):
                m = ok[part]
                pa, pb = a[part][m], b[part][m]
                sums.append((len(pa), pa.sum(), pb.sum(), pa @ pb, pa @ pa, pb @ pb))
            sums.insert(0, tuple(x + y for x, y in zip(*sums)))
            for j, (n, sa, sb, sab, saa, sbb) in enumerate(sums):
                if n >= 200:
                    out[i, j] = (sab - sa * sb / n) / math.sqrt(max((saa - sa * sa / n) * (sbb - sb * sb / n), 1e-18))
        return out

    grid = np.arange(lo, hi + coarse / 2, coarse)
    first = scores(grid)
    # the true drive aligns the road's fine texture: a narrow peak; low-frequency content
    # (shading, a solid line along the road, what moves with the camera) lifts the curve
    # broadly. Rank by prominence over the curve's running median (``baseline`` m wide).
    n = max(int(round(baseline / coarse)) | 1, 3)
    padded = np.pad(first, ((n // 2, n // 2), (0, 0)), mode="edge")
    prominence = first - np.median(np.lib.stride_tricks.sliding_window_view(padded, n, axis=0), axis=2)
    best = prominence.argmax(axis=0)
    k = int(best[0])
    near = np.arange(grid[k] - coarse, grid[k] + coarse + fine / 2, fine)
    second = scores(near)
    d = _peak(near, second[:, 0])
    # each half searched on its own over the whole range: where they disagree, the road
    # gave no single answer (one side holds only a solid line, a dash matched a gap)
    halves = [_peak(grid, np.where(np.abs(np.arange(len(grid)) - best[j]) <= 1, first[:, j], -2.0))
              for j in (1, 2)]
    spread = abs(halves[0] - halves[1]) / 2 if min(first[:, 1].max(), first[:, 2].max()) > -1 else hi - lo
    at_edge = k == 0 and lo > 0 or k == len(grid) - 1
    return Alignment(d, max(spread, fine), float(second[:, 0].max()), float(prominence[k, 0]), at_edge,
                     _candidates(grid, first[:, 0], prominence[:, 0], candidates))


def _candidates(grid: np.ndarray, curve: np.ndarray, prominence: np.ndarray, k: int) -> tuple:
    """The ``k`` most prominent local peaks of a search curve as ``(distance m,
    prominence)``, each placed by the parabola through it and its neighbours."""
    inner = np.arange(1, len(grid) - 1)
    at = inner[(curve[inner] >= curve[inner - 1]) & (curve[inner] > curve[inner + 1]) & (prominence[inner] > 0)]
    at = at[np.argsort(-prominence[at], kind="stable")][:k]
    return tuple((_peak(grid[i - 1:i + 2], curve[i - 1:i + 2]), float(prominence[i])) for i in at)


def _peak(xs: np.ndarray, ys: np.ndarray) -> float:
    """Where ``ys`` peaks over ``xs`` (a regular grid): the parabola through the best sample
    and its neighbours."""
    k = int(ys.argmax())
    if 0 < k < len(xs) - 1:
        a, b, c = ys[k - 1], ys[k], ys[k + 1]
        den = a - 2 * b + c
        if den < 0:
            return float(xs[k] + 0.5 * (a - c) / den * (xs[1] - xs[0]))
    return float(xs[k])


@dataclass
class Alignment:
    """A direct road alignment: ``distance`` driven (m), its uncertainty ``sigma`` (m, half
    the left and right halves' disagreement), the best ``score`` (NCC), its ``contrast``
    (prominence over the search curve's running median: a flat curve says nothing) and
    whether the best lay at the search's far end (``at_edge``: the drive may be longer);
    ``candidates``: the whole road's most prominent peaks, ``(distance m, prominence)``."""

    distance: float
    sigma: float
    score: float
    contrast: float
    at_edge: bool
    candidates: tuple = ()
