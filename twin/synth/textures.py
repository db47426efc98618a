"""Procedural textures: periodic noise tiles with anisotropic mip levels (rip-maps) for the
ground, and the sign plates.

Ground texture is a function of road coordinates ``(s, d)``, so it sticks to the world:
the same point has the same value in every frame and in both stereo images. Each pixel
samples the rip-map level that matches its footprint on the ground along ``s`` and ``d``
(a box prefilter), so the far road neither shimmers from frame to frame nor aliases.
"""

from __future__ import annotations

import math
from functools import lru_cache

import cv2
import numpy as np

from .sign_art import draw


def periodic_noise(rng: np.random.Generator, size: int, beta: float) -> np.ndarray:
    """Tileable ``size`` x ``size`` noise with a 1/f^beta spectrum, zero mean, unit std."""
    white = rng.standard_normal((size, size))
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    f = np.hypot(fx, fy)
    f[0, 0] = 1.0
    amp = f ** (-beta)
    amp[0, 0] = 0.0
    n = np.fft.irfft2(np.fft.rfft2(white) * amp, s=(size, size))
    n = (n - n.mean()) / n.std()
    return n.astype(np.float32)


class RipMap:
    """Box-filtered levels ``(i, j)`` of a square periodic tile, downsampled ``2**i`` along
    ``s`` (columns) and ``2**j`` along ``d`` (rows). ``texel`` is the level-0 size in metres."""

    def __init__(self, tile: np.ndarray, texel: float):
        self.size = tile.shape[0]
        self.texel = texel
        self.max_level = int(math.log2(self.size))
        self.levels: dict[tuple[int, int], np.ndarray] = {}
        row = tile.astype(np.float32)
        for j in range(self.max_level + 1):
            col = row
            for i in range(self.max_level + 1):
                self.levels[(i, j)] = np.ascontiguousarray(col)
                if col.shape[1] > 1:
                    col = 0.5 * (col[:, 0::2] + col[:, 1::2])
            if row.shape[0] > 1:
                row = 0.5 * (row[0::2] + row[1::2])


class RipSampler:
    """Fixed per-pixel sampling plan of a rip-map: pixels grouped by level, with their
    (static) texture coordinates; only the offset along ``s`` changes per frame. Blends the
    two nearest levels along ``s`` (the fast-changing footprint axis)."""

    def __init__(self, rip: RipMap, ds: np.ndarray, d: np.ndarray, fs: np.ndarray, fd: np.ndarray):
        self.rip = rip
        self.n = len(ds)
        L = rip.max_level
        lam_s = np.log2(np.maximum(fs, 1e-9) / rip.texel)
        lam_d = np.log2(np.maximum(fd, 1e-9) / rip.texel)
        i0 = np.clip(np.floor(lam_s), 0, L - 1).astype(np.int64)
        frac = np.clip(lam_s - i0, 0.0, 1.0).astype(np.float32)
        j = np.clip(np.rint(lam_d), 0, L).astype(np.int64)
        key = i0 * (L + 1) + j
        order = np.argsort(key, kind="stable")
        ks = key[order]
        cuts = np.flatnonzero(np.diff(ks)) + 1
        self.groups = []
        for idx in np.split(order, cuts):
            gi, gj = int(i0[idx[0]]), int(j[idx[0]])
            td = rip.texel * 2 ** gj
            Tj = rip.size >> gj
            my = self._block(np.mod(d[idx] / td - 0.5, Tj))
            levels = []
            for i in (gi, gi + 1):
                ts = rip.texel * 2 ** i
                Ti = rip.size >> i
                mx = self._block(np.mod(ds[idx] / ts - 0.5, Ti))
                levels.append((rip.levels[(i, gj)], mx, ts, Ti))
            self.groups.append((idx, my, levels, frac[idx]))

    @staticmethod
    def _block(a: np.ndarray, cols: int = 4096) -> np.ndarray:
        """A 1D coordinate list as a 2D float32 map (cv2.remap wants < 32767 columns)."""
        n = len(a)
        c = min(cols, max(n, 1))
        rows = -(-n // c)
        out = np.zeros(rows * c, np.float32)
        out[:n] = a
        return out.reshape(rows, c)

    def sample(self, s0: float) -> np.ndarray:
        """Texture values of all pixels with the road shifted by ``s0`` metres."""
        out = np.empty(self.n, np.float32)
        for idx, my, levels, w in self.groups:
            vals = []
            for tile, mx, ts, Ti in levels:
                off = np.float32((s0 / ts) % Ti)
                r = cv2.remap(tile, mx + off, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
                vals.append(r.reshape(-1)[:len(idx)])
            out[idx] = vals[0] + w * (vals[1] - vals[0])
        return out


# ----------------------------------------------------------------------------- sign plates


def art_class(kind: str, value: int | None, unit: str) -> str:
    """The :data:`twin.synth.sign_art.SIGN_CLASSES` name a sign of the world is drawn as:
    km/h limits as red rings, mph limits as US plates, bumps as the EU triangle or the US
    diamond."""
    if kind == "speed_limit":
        return f"us_limit_{value}" if unit == "mph" else f"limit_{value}"
    if kind == "speed_bump":
        return "us_bump" if unit == "mph" else "bump"
    return kind


def _render_plate(kind: str, value: int | None, unit: str, width: int) -> tuple[np.ndarray, np.ndarray]:
    """BGR plate image and alpha (float32 0..1), cropped to the sign's outline, ``width`` px wide."""
    img, a = draw(art_class(kind, value, unit), 4 * width, rng=np.random.default_rng(0))
    cols, rows = np.flatnonzero(a.max(axis=0) > 0.01), np.flatnonzero(a.max(axis=1) > 0.01)
    img, a = img[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1], a[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
    size = (width, max(1, round(width * img.shape[0] / img.shape[1])))
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA), cv2.resize(a, size, interpolation=cv2.INTER_AREA)


class PlateTexture:
    """Mip chain of a sign plate; :meth:`level` picks the one nearest the drawn size."""

    def __init__(self, key: str):
        kind, value, unit = key.split(":")
        self.mips = [_render_plate(kind, int(value) if value else None, unit, w) for w in (256, 128, 64, 32, 16, 8)]

    def level(self, width_px: float) -> tuple[np.ndarray, np.ndarray]:
        for img, a in reversed(self.mips):
            if img.shape[1] >= width_px:
                return img, a
        return self.mips[0]


@lru_cache(maxsize=32)
def plate_texture(key: str) -> PlateTexture:
    return PlateTexture(key)
