"""Rear lamps of tracked vehicles: where they are in a box and how blinking is told;
helpers of the brake and indicator stages (no stage).

Both read tracked vehicles (``track``) and measure the same rear-lamp regions of each box
(:func:`lamp_regions`): the left and right thirds of the box's upper-middle band, where
tail/brake lamps and indicators sit on cars, trucks and buses seen from behind, and the
centre of its top (a car's high-mounted third brake lamp). The vehicle's left is the
image left seen from behind; a track whose heading faces the camera (``|yaw| > 2 rad``)
shows its front: brake ``unknown``, indicator sides swapped.

**Indicator** (:func:`lamp_energy`, :func:`blink_fit`, :func:`classify_indicator`): per
lamp (left, right) the brightness of lamp-coloured light, the mean of ``(Cr - 128)⁺ · Y``
over the region (any red or amber lamp, lit or not, whatever the body colour), kept
along the track for ``window`` s. Blinking is a periodic signal in the 1-2.5 Hz band: a
least-squares fit of a sinusoid plus a linear trend on a grid of frequencies, the best
fit explaining at least ``r2_min`` of the detrended variance with an amplitude above
``amp_min`` (absolute) and ``amp_rel`` of the level, over at least ``min_cycles`` cycles
and with at least two on/off changes (a brake light switching on once is a step, not a
blink). Left only: ``left``; right only: ``right``; both blinking in phase (within
``max_phase`` rad at a common frequency): ``hazard``; both steady (braking, tail lights):
``none``. Before ``min_history`` s of a track: ``unknown``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from twin.objects import BOX_KEYS, box_array, rows
from twin.stage import option
from twin.vocab import VEHICLES

# fractions of the box: (x0, x1, y0, y1)
REGIONS = {"left": (0.0, 0.33, 0.3, 0.8), "right": (0.67, 1.0, 0.3, 0.8), "centre": (0.35, 0.65, 0.05, 0.35)}
PAINT = (0.38, 0.62, 0.35, 0.8)  # between the lamps: body (trunk, doors, plate), no lamps


def lamp_regions(box: dict, width: int, height: int, paint: bool = False,
                 pad: float = 0.0) -> dict[str, tuple[int, int, int, int]]:
    """Pixel rectangles ``(x0, y0, x1, y1)`` (clipped to the image, possibly empty) of the
    left, right and centre lamp regions of a vehicle box (and with ``paint`` the body
    region between the lamps); ``pad`` (share of the width) widens the side regions
    outwards, past the box edges, which a detector's boxes do not always reach."""
    x1, y1, x2, y2 = box["x1"], box["y1"], box["x2"], box["y2"]
    w, h = x2 - x1, y2 - y1
    regions = REGIONS | {"paint": PAINT} if paint else dict(REGIONS)
    if pad:
        regions["left"] = (regions["left"][0] - pad, *regions["left"][1:])
        regions["right"] = (regions["right"][0], regions["right"][1] + pad, *regions["right"][2:])
    out = {}
    for name, (a, b, c, d) in regions.items():
        rx0 = min(max(int(round(x1 + a * w)), 0), width)
        rx1 = min(max(int(round(x1 + b * w)), 0), width)
        ry0 = min(max(int(round(y1 + c * h)), 0), height)
        ry1 = min(max(int(round(y1 + d * h)), 0), height)
        out[name] = (rx0, ry0, max(rx1, rx0), max(ry1, ry0))
    return out


def ycrcb(image: np.ndarray, rect: tuple[int, int, int, int]) -> np.ndarray:
    x0, y0, x1, y1 = rect
    patch = image[y0:y1, x0:x1]
    if patch.size == 0:
        return np.zeros((0, 0, 3), np.float32)
    return cv2.cvtColor(patch, cv2.COLOR_BGR2YCrCb).astype(np.float32)


def visible_mask(rect: tuple[int, int, int, int],
                 occluders: list[tuple[float, float, float, float]]) -> np.ndarray | None:
    """``(h, w)`` mask of the pixels of ``rect`` not covered by any occluder box (the boxes
    of nearer objects: their lamps are not this vehicle's); None where nothing covers it."""
    x0, y0, x1, y1 = rect
    mask = None
    for a, b, c, d in occluders:
        ox0, oy0 = max(int(np.floor(a)) - x0, 0), max(int(np.floor(b)) - y0, 0)
        ox1, oy1 = min(int(np.ceil(c)) + 1 - x0, x1 - x0), min(int(np.ceil(d)) + 1 - y0, y1 - y0)
        if ox1 <= ox0 or oy1 <= oy0:
            continue
        if mask is None:
            mask = np.ones((y1 - y0, x1 - x0), bool)
        mask[oy0:oy1, ox0:ox1] = False
    return mask


def occluders_of(obj: dict, objects: list[dict]) -> list[tuple[float, float, float, float]]:
    """Boxes of the objects nearer than ``obj`` (smaller ground range where both have a
    3D centre, else a lower box bottom: nearer on the road) that overlap its box."""
    b = obj["box"]
    rng = math.hypot(*obj["center"][:2]) if obj.get("center") else None
    out = []
    for o in objects:
        ob = o.get("box")
        if o is obj or not ob or ob["x2"] <= b["x1"] or ob["x1"] >= b["x2"] or ob["y2"] <= b["y1"] \
                or ob["y1"] >= b["y2"]:
            continue
        if rng is not None and o.get("center"):
            nearer = math.hypot(*o["center"][:2]) < rng
        else:
            nearer = ob["y2"] > b["y2"] + 1.0
        if nearer:
            out.append((ob["x1"], ob["y1"], ob["x2"], ob["y2"]))
    return out


#: debug colours of the lamp states (BGR)
LAMP_BGR = {"on": (60, 60, 255), "off": (160, 160, 160), "left": (0, 200, 255), "right": (0, 200, 255),
            "hazard": (0, 120, 255), "none": (160, 160, 160), "unknown": (110, 110, 110)}


@dataclass
class BlinkConfig:
    """How blinking lamps are told (turn signals, hazard lights): the indicator stage's
    settings, which the brake stage uses too, to keep blinking lamps from reading as braking."""

    window: float = option(2.0, gt=0)  # s of lamp history analysed
    f_min: float = option(1.0, gt=0)  # Hz, blink band (turn signals flash 60-120 times a minute, up to 150)
    f_max: float = option(2.5, gt=0)
    f_step: float = option(0.05, gt=0)  # Hz between the frequencies tried
    r2_min: float = option(0.6, 0, 1)  # share of the detrended variance the best sinusoid explains
    amp_min: float = option(0.6, 0)  # absolute amplitude of the lamp energy (Cr·Y units / 255)
    amp_rel: float = option(0.08, 0)  # ... and relative to the lamp energy's level
    min_cycles: float = option(1.2, 0)  # cycles of the fitted frequency the history must span
    max_phase: float = option(1.0, 0, math.pi)  # rad: both sides blinking within this phase are a hazard warning


def lamp_energy(image: np.ndarray, rect: tuple[int, int, int, int], occluders: list | None = None,
                min_visible: float = 0.5) -> float | None:
    """Brightness of lamp-coloured (red/amber) light in a region: the sum of
    (Cr-128)⁺·Y/255 over its pixels not covered by ``occluders``, per pixel of the whole
    region (so the jittering edge of a nearer box over plain body changes it little);
    None where less than ``min_visible`` of the region is seen."""
    p = ycrcb(image, rect)
    if p.size == 0:
        return None
    e = np.clip(p[..., 1] - 128.0, 0.0, None) * p[..., 0]
    seen = visible_mask(rect, occluders or [])
    if seen is not None:
        if np.count_nonzero(seen) < min_visible * seen.size:
            return None
        return float(e[seen].sum() / (255.0 * e.size))
    return float(e.mean() / 255.0)


@dataclass(frozen=True)
class BlinkFit:
    blinking: bool
    freq: float  # Hz of the best fit
    r2: float  # share of the detrended variance explained
    amplitude: float
    phase: float  # rad, of cos(2π f t - phase)
    level: float  # mean of the signal


NO_BLINK = BlinkFit(False, 0.0, 0.0, 0.0, 0.0, 0.0)


def _detrend(x: np.ndarray, tc: np.ndarray) -> np.ndarray:
    """``x`` (last axis: time) less its least-squares constant and linear trend in ``tc``
    (centred times)."""
    return x - x.mean(axis=-1, keepdims=True) - np.outer(x @ tc, tc).reshape(x.shape) / max(float(tc @ tc), 1e-12)


def fit_at(t: np.ndarray, s: np.ndarray, freqs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares fits of ``s ≈ a + b·t + c·cos(2πft) + d·sin(2πft)`` at each
    frequency: ``(F, 2)`` coefficients ``(c, d)`` and the ``(F,)`` share of the detrended
    variance the sinusoid explains. By the Frisch-Waugh theorem the trend is regressed
    out of the signal and of the sinusoids first, leaving a 2x2 solve per frequency."""
    tc = t - t.mean()
    r = _detrend(s[None, :], tc)[0]
    arg = 2.0 * np.pi * freqs[:, None] * t[None, :]
    C, S = _detrend(np.cos(arg), tc), _detrend(np.sin(arg), tc)
    cc, ss, cs = (C * C).sum(1), (S * S).sum(1), (C * S).sum(1)
    cr, sr = C @ r, S @ r
    det = np.maximum(cc * ss - cs * cs, 1e-12)
    c = (ss * cr - cs * sr) / det
    d = (cc * sr - cs * cr) / det
    rr = float(r @ r)
    r2 = (c * cr + d * sr) / rr if rr > 1e-12 else np.zeros(len(freqs))
    return np.column_stack((c, d)), r2


def blink_fit(t: np.ndarray, s: np.ndarray, cfg: BlinkConfig, freq: float | None = None) -> BlinkFit:
    """Whether a lamp's brightness history ``s`` at times ``t`` (s) is blinking in the
    ``f_min``-``f_max`` band; ``freq`` fixes the frequency (the other side's)."""
    t = np.asarray(t, np.float64)
    s = np.asarray(s, np.float64)
    if len(t) < 5 or t[-1] - t[0] <= 0:
        return NO_BLINK
    freqs = np.array([freq]) if freq else np.arange(cfg.f_min, cfg.f_max + 1e-9, cfg.f_step)
    coef, r2 = fit_at(t, s, freqs)
    k = int(np.argmax(r2))
    f, c = float(freqs[k]), coef[k]
    amp = float(np.hypot(c[0], c[1]))
    level = float(s.mean())
    mid = 0.5 * (float(s.max()) + float(s.min()))
    on = s > mid
    changes = int(np.count_nonzero(on[1:] != on[:-1]))
    ok = (r2[k] >= cfg.r2_min and amp >= cfg.amp_min and amp >= cfg.amp_rel * abs(level)
          and (t[-1] - t[0]) * f >= cfg.min_cycles and changes >= 2)
    return BlinkFit(bool(ok), f, float(r2[k]), amp, float(np.arctan2(c[1], c[0])), level)


def classify_indicator(t: np.ndarray, left: np.ndarray, right: np.ndarray,
                       cfg: BlinkConfig) -> tuple[str, BlinkFit, BlinkFit]:
    """``left`` / ``right`` / ``hazard`` / ``none`` from the two lamps' histories (vehicle
    sides), with the two fits."""
    fl, fr = blink_fit(t, left, cfg), blink_fit(t, right, cfg)
    if fl.blinking and fr.blinking:
        # the same frequency for both, then compare phases
        ref = fl if fl.r2 * fl.amplitude >= fr.r2 * fr.amplitude else fr
        gl, gr = blink_fit(t, left, cfg, ref.freq), blink_fit(t, right, cfg, ref.freq)
        dphi = abs((gl.phase - gr.phase + np.pi) % (2 * np.pi) - np.pi)
        if dphi <= cfg.max_phase:
            return "hazard", gl, gr
        return ("left" if ref is fl else "right"), fl, fr
    if fl.blinking:
        return "left", fl, fr
    if fr.blinking:
        return "right", fl, fr
    return "none", fl, fr


@dataclass
class LampHistory:
    t: list = field(default_factory=list)
    left: list = field(default_factory=list)  # vehicle-left lamp energy
    right: list = field(default_factory=list)
    first: float | None = None
    decision: str = "unknown"
    decided_at: float = -1e9
    last_frame: int = 0
    box: np.ndarray | None = None  # smoothed box

    def smooth(self, box: dict, alpha: float) -> dict:
        """The track's box smoothed over frames (exponentially, weight ``alpha`` on the
        new box): lamp regions that do not jitter with the detector's box edges."""
        b = box_array(box)
        self.box = b if self.box is None or alpha >= 1.0 else alpha * b + (1.0 - alpha) * self.box
        return dict(zip(BOX_KEYS, (float(v) for v in self.box)))

    def push(self, t: float, left: float, right: float, window: float) -> None:
        if self.first is None:
            self.first = t
        self.t.append(t)
        self.left.append(left)
        self.right.append(right)
        keep = next((i for i, u in enumerate(self.t) if u >= t - window - 1e-6), len(self.t))
        del self.t[:keep], self.left[:keep], self.right[:keep]


def faces_camera(obj: dict) -> bool:
    """Whether a tracked vehicle shows its front (heading towards the camera)."""
    yaw = obj.get("yaw")
    return yaw is not None and math.cos(yaw) < math.cos(2.0)


def rows_with(objects: list[dict], name: str) -> list[dict]:
    """The fragment rows of the objects that got field ``name``."""
    have = [o for o in objects if name in o]
    return rows([o["key"] for o in have], **{name: [o[name] for o in have]})


def vehicle_boxes(objects: list[dict], min_height: float):
    for o in objects:
        if o.get("cls") in VEHICLES and o.get("box") and o.get("track_id") is not None:
            b = o["box"]
            if b["y2"] - b["y1"] >= min_height and b["x2"] - b["x1"] >= 2:
                yield o
