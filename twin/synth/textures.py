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


def _octagon(cx: float, cy: float, half: float) -> np.ndarray:
    r = half / math.cos(math.pi / 8)
    a = math.pi / 8 + np.arange(8) * math.pi / 4
    return np.column_stack((cx + r * np.cos(a), cy + r * np.sin(a)))


def _fit_text(img, text, center, max_w, max_h, color, font=cv2.FONT_HERSHEY_DUPLEX, weight=0.12):
    (tw, th), _ = cv2.getTextSize(text, font, 1.0, 1)
    scale = min(max_w / tw, max_h / th)
    thick = max(1, round(weight * th * scale))
    (tw, th), _ = cv2.getTextSize(text, font, scale, thick)
    org = (round(center[0] - tw / 2), round(center[1] + th / 2))
    cv2.putText(img, text, org, font, scale, color, thick, cv2.LINE_AA)


def _render_plate(kind: str, value: int | None, unit: str, width: int) -> tuple[np.ndarray, np.ndarray]:
    """BGR plate image and alpha (float32 0..1) at ``width`` px (drawn at 4x, area-downsampled)."""
    ss = 4
    if kind == "stop":
        W = H = width * ss
        img = np.zeros((H, W, 3), np.uint8)
        alpha = np.zeros((H, W), np.uint8)
        c = (W - 1) / 2
        outer = _octagon(c, c, W / 2 - 0.5)
        cv2.fillConvexPoly(alpha, np.round(outer).astype(np.int32), 255, cv2.LINE_AA)
        cv2.fillConvexPoly(img, np.round(outer).astype(np.int32), (235, 235, 235), cv2.LINE_AA)
        inner = _octagon(c, c, W / 2 * 0.9)
        cv2.fillConvexPoly(img, np.round(inner).astype(np.int32), (38, 30, 190), cv2.LINE_AA)
        _fit_text(img, "STOP", (c, c), W * 0.72, H * 0.3, (240, 240, 240), weight=0.16)
    else:
        W = width * ss
        H = round(W * 1.25)
        img = np.full((H, W, 3), 240, np.uint8)
        alpha = np.full((H, W), 255, np.uint8)
        b = round(W * 0.05)
        cv2.rectangle(img, (b, b), (W - 1 - b, H - 1 - b), (20, 20, 20), max(1, round(W * 0.035)), cv2.LINE_AA)
        _fit_text(img, "SPEED", (W / 2, H * 0.17), W * 0.7, H * 0.1, (20, 20, 20), font=cv2.FONT_HERSHEY_SIMPLEX,
                  weight=0.15)
        _fit_text(img, "LIMIT", (W / 2, H * 0.32), W * 0.62, H * 0.1, (20, 20, 20), font=cv2.FONT_HERSHEY_SIMPLEX,
                  weight=0.15)
        big_h = H * (0.36 if unit == "km/h" else 0.42)
        _fit_text(img, str(value), (W / 2, H * (0.6 if unit == "km/h" else 0.66)), W * 0.8, big_h, (15, 15, 15),
                  font=cv2.FONT_HERSHEY_SIMPLEX, weight=0.17)
        if unit == "km/h":
            _fit_text(img, "km/h", (W / 2, H * 0.85), W * 0.4, H * 0.07, (20, 20, 20),
                      font=cv2.FONT_HERSHEY_SIMPLEX, weight=0.15)
    size = (W // ss, H // ss)
    img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
    a = cv2.resize(alpha, size, interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    return img, a


class PlateTexture:
    """Mip chain of a sign plate; :meth:`level` picks the one nearest the drawn size."""

    def __init__(self, key: str):
        parts = key.split(":")
        kind = parts[0]
        value = int(parts[1]) if len(parts) > 1 else None
        unit = parts[2] if len(parts) > 2 else "unknown"
        self.mips = [_render_plate(kind, value, unit, w) for w in (256, 128, 64, 32, 16, 8)]

    def level(self, width_px: float) -> tuple[np.ndarray, np.ndarray]:
        for img, a in reversed(self.mips):
            if img.shape[1] >= width_px:
                return img, a
        return self.mips[0]


@lru_cache(maxsize=32)
def plate_texture(key: str) -> PlateTexture:
    return PlateTexture(key)
