"""Procedural ground and sky for one camera.

The road has constant curvature and the ego always sits on its lane centre, so the road
coordinates ``(ds, d)`` of every pixel below the horizon (from the inverse ground
homography) are the same in every frame: they, the pixel footprints on the ground, the
materials across the road, the solid lines and the haze are computed once per camera.
A frame only slides the road by ``s_ego``: the asphalt texture (rip-map lookups), the
dashes and the sidewalk joints are evaluated at ``s_ego + ds``, all vectorised.
Every edge is box-filtered over the pixel footprint, so nothing shimmers.
"""

from __future__ import annotations


import numpy as np

from functools import lru_cache

import cv2

from .. import marking_shapes as marks
from ..vocab import DASH_LENGTH, DASH_PERIOD
from . import world as W
from .textures import RipMap, RipSampler, periodic_noise

# BGR colours
ASPHALT = (82, 84, 86)
CONCRETE = (160, 166, 170)
KERB = (182, 188, 192)
GRASS = (52, 112, 78)
WHITE_PAINT = (222, 228, 230)
YELLOW_PAINT = (40, 178, 222)
HAZE = (196, 190, 180)
SKY_HORIZON = (228, 214, 200)
SKY_ZENITH = (196, 140, 86)
HILLS = (166, 170, 152)
HAZE_DISTANCE = 420.0  # m, e-folding distance of the aerial haze
TEXEL = 0.03  # m, ground texture resolution (the tile repeats every 1024 texels)
KERB_W = W.KERB_WIDTH
JOINT_PERIOD, JOINT_WIDTH, JOINT_DARK = 1.5, 0.025, 0.3  # sidewalk slab joints


def _coverage(x, fx, a, b):
    """Fraction of the footprint ``[x - fx/2, x + fx/2]`` inside ``[a, b]``."""
    lo = np.maximum(x - fx / 2, a)
    hi = np.minimum(x + fx / 2, b)
    return np.clip(hi - lo, 0.0, None) / fx


def _periodic_cum(x, period, length):
    """Painted length in ``[0, x]`` of a pattern painting ``[0, length)`` every ``period``."""
    n = np.floor(x / x.dtype.type(period))
    return n * x.dtype.type(length) + np.clip(x - n * x.dtype.type(period), 0.0, length)


class Paint:
    """One road marking's shape, box-filtered over any footprint: a summed-area table of
    its mask at 2 cm, so the painted share of a pixel's footprint is four lookups."""

    RES = 0.02  # m per texel

    def __init__(self, spec: "W.MarkingSpec"):
        mask, self.u0, self.v0 = marks.raster(marks.shape(spec.kind, spec.arrow, spec.width, spec.style), self.RES,
                                                   pad=self.RES)
        self.sat = np.pad(mask, ((1, 0), (1, 0))).cumsum(0).cumsum(1)
        self.u1 = self.u0 + mask.shape[0] * self.RES
        self.v1 = self.v0 + mask.shape[1] * self.RES
        self.s, self.d = spec.s, spec.d

    def _sat(self, u, v):
        """The table at ``(u, v)`` m (bilinear, clamped to the shape's extent)."""
        r = np.clip((u - self.u0) / self.RES, 0, self.sat.shape[0] - 1.001)
        c = np.clip((v - self.v0) / self.RES, 0, self.sat.shape[1] - 1.001)
        r0, c0 = r.astype(np.int64), c.astype(np.int64)
        fr, fc = r - r0, c - c0
        t = self.sat
        return ((1 - fr) * ((1 - fc) * t[r0, c0] + fc * t[r0, c0 + 1])
                + fr * ((1 - fc) * t[r0 + 1, c0] + fc * t[r0 + 1, c0 + 1]))

    def coverage(self, s, d, fs, fd) -> np.ndarray:
        """Painted share of the footprints ``[s ± fs/2] x [d ± fd/2]`` (road coordinates)."""
        u, v = s - self.s, d - self.d
        ua, ub, va, vb = u - fs / 2, u + fs / 2, v - fd / 2, v + fd / 2
        area = self._sat(ub, vb) - self._sat(ua, vb) - self._sat(ub, va) + self._sat(ua, va)
        return np.clip(area * self.RES**2 / (fs * fd), 0.0, 1.0)


class GroundShader:
    def __init__(self, camera, road: "W.Road", seed: int, markings=None):
        """``markings``: arc length of the ego -> the road markings around it (none if None)."""
        k = camera.intrinsics
        self.width, self.height = k.width, k.height
        uu, vv = np.meshgrid(np.arange(k.width, dtype=np.float64), np.arange(k.height, dtype=np.float64))
        uv = np.column_stack((uu.ravel(), vv.ravel()))
        rays = camera.pixel_to_ray(uv) @ camera.R.T  # ego-frame directions
        self.rays = rays
        below = rays[:, 2] < -1e-4
        idx = np.flatnonzero(below)
        self.idx = idx
        self.slice = slice(idx[0], idx[-1] + 1) if len(idx) and idx[-1] - idx[0] + 1 == len(idx) else None
        Hinv = np.linalg.inv(camera.ground_homography())

        ref = [1.0]

        def road_coords(du, dv):
            p = uv[idx] + (du, dv)
            g = np.column_stack((p, np.ones(len(p)))) @ Hinv.T
            if du == 0 and dv == 0 and len(g):
                ref[0] = float(np.sign(np.median(g[:, 2])))
            ok = g[:, 2] * ref[0] > 0
            with np.errstate(divide="ignore", invalid="ignore"):
                x, y = g[:, 0] / g[:, 2], g[:, 1] / g[:, 2]
            s, d = road.from_ego(x, y)
            return x, y, s, d, ok

        x, y, ds, d, _ = road_coords(0.0, 0.0)
        _, _, s_ul, d_ul, ok1 = road_coords(-0.5, 0.0)
        _, _, s_ur, d_ur, ok2 = road_coords(0.5, 0.0)
        _, _, s_vu, d_vu, ok3 = road_coords(0.0, -0.5)
        _, _, s_vd, d_vd, ok4 = road_coords(0.0, 0.5)
        fs = np.abs(s_ur - s_ul) + np.abs(s_vd - s_vu)
        fd = np.abs(d_ur - d_ul) + np.abs(d_vd - d_vu)
        bad = ~(ok1 & ok2 & ok3 & ok4) | ~np.isfinite(fs) | ~np.isfinite(fd)
        fs = np.where(bad, 1e4, np.maximum(fs, 1e-4))
        fd = np.where(bad, 1e4, np.maximum(fd, 1e-4))
        dist = np.hypot(x, y)
        self.ds, self.d, self.fs, self.fd = ds, d, fs, fd

        # materials across the road (static), box-filtered over the footprint
        yl = road.yellow_d
        mats = [  # from, to, colour, texture amplitude
            (-np.inf, W.KERB_RIGHT - KERB_W - W.SIDEWALK_WIDTH, GRASS, 0.15),
            (W.KERB_RIGHT - KERB_W - W.SIDEWALK_WIDTH, W.KERB_RIGHT - KERB_W, CONCRETE, 0.07),
            (W.KERB_RIGHT - KERB_W, W.KERB_RIGHT, KERB, 0.05),
            (W.KERB_RIGHT, yl + W.LEFT_SHOULDER, ASPHALT, 0.13),
            (yl + W.LEFT_SHOULDER, yl + W.LEFT_SHOULDER + KERB_W, KERB, 0.05),
            (yl + W.LEFT_SHOULDER + KERB_W, np.inf, GRASS, 0.15),
        ]
        base = np.zeros((len(idx), 3))
        amp = np.zeros(len(idx))
        asphalt = None
        for a, b, col, am in mats:
            c = _coverage(d, fd, a, b)
            base += c[:, None] * np.array(col, float)
            amp += c * am
            if col is ASPHALT:
                asphalt = c
        # darker wheel tracks in every lane (Gaussian bands, prefiltered by the footprint)
        tracks = np.zeros(len(idx))
        for lane in range(road.lanes_left + 1):
            for off in (-0.85, 0.85):
                sig = np.sqrt(0.28 ** 2 + (fd / 2) ** 2)
                tracks += (0.28 / sig) * np.exp(-0.5 * ((d - lane * W.LANE_WIDTH - off) / sig) ** 2)
        base *= (1.0 - 0.09 * np.clip(tracks, 0, 1) * asphalt)[:, None]
        haze = 1.0 - np.exp(-dist / HAZE_DISTANCE)
        haze = np.where(np.isfinite(haze), haze, 1.0)
        keep = (1.0 - haze)[:, None]
        self.haze = (haze[:, None] * np.array(HAZE, float)).astype(np.float32)
        # solid lines are static; dashed ones keep their pixels and lateral coverage.
        # Colours are stored pre-multiplied by the haze transmission ``keep``.
        self.dashed = []
        half = W.PAINT_WIDTH / 2
        for line in road.lines():
            paint = np.array(WHITE_PAINT if line.color == "white" else YELLOW_PAINT, float)
            c = _coverage(d, fd, line.d - half, line.d + half)
            if line.style == "solid":
                base = base * (1 - c[:, None]) + c[:, None] * paint
                amp = amp * (1 - c) + c * 0.04
            else:
                sub = np.flatnonzero(c > 0)
                self.dashed.append((sub, c[sub].astype(np.float32)[:, None], ds[sub], fs[sub],
                                    (paint * keep[sub]).astype(np.float32)))
        # sidewalk slab joints across the walk every 1.5 m; where a pixel spans more than a
        # slab they average out to a constant darkening, baked in
        walk = _coverage(d, fd, W.KERB_RIGHT - KERB_W - W.SIDEWALK_WIDTH, W.KERB_RIGHT - KERB_W)
        resolved = (walk > 0.01) & (fs < 0.3)
        base *= (1.0 - JOINT_DARK * walk * JOINT_WIDTH / JOINT_PERIOD * ~resolved)[:, None]
        sub = np.flatnonzero(resolved)
        self.joints = (sub, (JOINT_DARK * walk[sub]).astype(np.float32), ds[sub].astype(np.float32),
                       fs[sub].astype(np.float32))
        self.base = (base * keep).astype(np.float32)
        self.amp = amp.astype(np.float32)
        self.texture = RipSampler(_ground_ripmap(seed), ds, d, fs, fd)
        self.paint_near = markings
        self._paint: dict[int, Paint] = {}
        self.white = (np.array(WHITE_PAINT, float) * keep).astype(np.float32)

    def shade(self, s_ego: float) -> np.ndarray:
        """Colours (N, 3) float32 of the ground pixels ``self.idx`` with the ego at ``s_ego``."""
        noise = self.texture.sample(s_ego)
        tex = 1.0 + self.amp * noise
        col = self.base * tex[:, None]
        for sub, cl, ds, fs, paint in self.dashed:
            p = np.mod(ds + s_ego, DASH_PERIOD)
            cs = (_periodic_cum(p + fs / 2, DASH_PERIOD, DASH_LENGTH)
                  - _periodic_cum(p - fs / 2, DASH_PERIOD, DASH_LENGTH)) / fs
            c = cl * cs.astype(np.float32)[:, None]
            ptex = (1.0 + 0.04 * noise[sub])[:, None]
            col[sub] = col[sub] * (1 - c) + c * paint * ptex
        sub, dark, ds, fs = self.joints
        p = np.mod(ds + np.float32(s_ego % JOINT_PERIOD), np.float32(JOINT_PERIOD))
        cj = (_periodic_cum(p + fs / 2, JOINT_PERIOD, JOINT_WIDTH)
              - _periodic_cum(p - fs / 2, JOINT_PERIOD, JOINT_WIDTH)) / fs
        col[sub] *= (1.0 - dark * cj)[:, None]
        if self.paint_near is not None:
            self._markings(col, noise, s_ego)
        col += self.haze
        return col

    def _markings(self, col: np.ndarray, noise: np.ndarray, s_ego: float) -> None:
        specs = self.paint_near(s_ego)
        # the shapes of the markings around the ego only: memory stays flat along the drive
        self._paint = {m.track_id: self._paint.get(m.track_id) or Paint(m) for m in specs}
        s = self.ds + s_ego
        for paint in self._paint.values():
            near = np.flatnonzero((s + self.fs / 2 > paint.s + paint.u0) & (s - self.fs / 2 < paint.s + paint.u1)
                                  & (self.d + self.fd / 2 > paint.d + paint.v0)
                                  & (self.d - self.fd / 2 < paint.d + paint.v1))
            if not len(near):
                continue
            c = paint.coverage(s[near], self.d[near], self.fs[near], self.fd[near]).astype(np.float32)[:, None]
            ptex = (1.0 + 0.04 * noise[near])[:, None]
            col[near] = col[near] * (1 - c) + c * self.white[near] * ptex

    def draw(self, img: np.ndarray, s_ego: float) -> None:
        col = cv2.convertScaleAbs(self.shade(s_ego))  # rounds and saturates to uint8
        flat = img.reshape(-1, 3)
        if self.slice is not None:
            flat[self.slice] = col
        else:
            flat[self.idx] = col


@lru_cache(maxsize=2)
def _ground_ripmap(seed: int) -> RipMap:
    """Seeded ground noise: fine grain plus larger stains, one tileable 1024² tile."""
    rng = np.random.default_rng([W._entropy(seed), 7])
    tile = 0.75 * periodic_noise(rng, 1024, 0.55) + 0.66 * periodic_noise(rng, 1024, 1.5)
    return RipMap(np.clip(tile, -3.5, 3.5), TEXEL)


class Sky:
    """Static sky gradient by elevation, and distant hills by world azimuth (they sit at
    infinity: no parallax, same in both stereo images, they turn with the ego's heading)."""

    def __init__(self, camera, seed: int, rays: np.ndarray):
        k = camera.intrinsics
        Wd, Hd = k.width, k.height
        horiz = np.hypot(rays[:, 0], rays[:, 1])
        elev = np.arctan2(rays[:, 2], horiz).reshape(Hd, Wd)
        azim = np.arctan2(rays[:, 1], rays[:, 0]).reshape(Hd, Wd)
        t = np.clip(elev / 0.45, 0.0, 1.0) ** 0.7
        sky = (1 - t)[..., None] * np.array(SKY_HORIZON, float) + t[..., None] * np.array(SKY_ZENITH, float)
        self.image = np.clip(sky + 0.5, 0, 255).astype(np.uint8)
        rng = np.random.default_rng([W._entropy(seed), 9])
        self.freqs = np.array([3, 5, 8, 13, 21, 34])
        self.amps = np.array([0.010, 0.006, 0.004, 0.0025, 0.0015, 0.001])
        self.phases = rng.uniform(0, 2 * np.pi, len(self.freqs))
        top = 0.0125 + self.amps.sum()
        rows = np.flatnonzero(((elev > -0.002) & (elev < top + 0.01)).any(axis=1))
        self.rows = slice(rows[0], rows[-1] + 1) if len(rows) else slice(0, 0)
        self.elev = elev[self.rows].astype(np.float32)
        self.azim = azim[self.rows]
        self.pix = np.float32(1.0 / k.fy)  # elevation per pixel, rad

    def hill_profile(self, azimuth: np.ndarray) -> np.ndarray:
        a = azimuth[..., None] * self.freqs + self.phases
        return 0.0125 + (self.amps * np.sin(a)).sum(axis=-1)

    def draw(self, img: np.ndarray, heading: float) -> None:
        if self.elev.size == 0:
            return
        h = self.hill_profile(self.azim[self.elev.shape[0] // 2] + heading).astype(np.float32)
        cov = np.clip((h[None, :] - self.elev) / self.pix + 0.5, 0.0, 1.0)[..., None]
        band = img[self.rows].astype(np.float32)
        img[self.rows] = (band * (1 - cov) + cov * np.array(HILLS, np.float32) + 0.5).astype(np.uint8)
