"""Vehicle lamp stages: brake lights (``brake``) and turn indicators (``indicator``).

Both read tracked vehicles (``track``) and measure the same rear-lamp regions of each box
(:func:`lamp_regions`): the left and right thirds of the box's upper-middle band, where
tail/brake lamps and indicators sit on cars, trucks and buses seen from behind, and the
centre of its top (a car's high-mounted third brake lamp). The vehicle's left is the
image left seen from behind; a track whose heading faces the camera (``|yaw| > 2 rad``)
shows its front: brake ``unknown``, indicator sides swapped.

**Brake** (:func:`brake_ratio`, :class:`BrakeFilter`), after the Einstein Vision report's
YCbCr method, per frame: the share of lamp-region pixels that are lit red, i.e. bright
in luminance Y above an adaptive threshold (``y_factor`` × the median Y of the vehicle's
own red-chroma pixels, at least ``y_floor``: a threshold on the red parts of the vehicle
rather than on all of it, so a white body brighter than its lit lamps does not hide
them; and, where the body between the lamps is itself red paint, above that paint's
brightness) and red in chroma (Cr at least ``cr_min`` above neutral and ``red_hue`` ×
the blue deficit, which keeps amber indicators and orange paint out).
Across frames, per track: where the vehicle's lamps blink (the indicator stage's test on
the left/right lamp energies: hazard lights, red turn signals, amber glow over red
paint) the ratio's minimum over ``blink_steady`` s, the blink's dark phase, otherwise the
ratio itself (or its minimum over ``steady_window`` s), compared with the track's own
rolling baseline (the
ratio with the lamps off: it follows the ratio quickly while off, drops at once when the
ratio falls below it and creeps up only slowly while on); ON when the ratio exceeds the
baseline by ``on_delta`` (and by ``on_factor`` × the baseline), OFF again only below
``off_delta``: hysteresis.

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

Debug images: ``brake`` (each vehicle's lamp regions and lit-red mask, ratio against
baseline) and ``indicator`` (lamp regions and each track's left/right brightness trace
with the fitted blink, :func:`draw_blink_trace`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from twin.stage import Context, Stage, StageConfig

VEHICLES = {"car", "truck", "bus"}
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


def _ycrcb(image: np.ndarray, rect: tuple[int, int, int, int]) -> np.ndarray:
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


@dataclass
class BrakeConfig(StageConfig):
    y_floor: float = 90.0  # Y levels: lit red pixels are at least this bright ...
    y_factor: float = 0.8  # ... and at least this share of the median Y of the vehicle's red pixels
    cr_min: float = 20.0  # Cr above neutral (128) of a red pixel ...
    red_hue: float = 1.5  # ... and above this multiple of its blue deficit (orange and amber are not red)
    paint_share: float = 0.3  # the body between the lamps is red paint when this share of it is red ...
    paint_margin: float = 1.2  # ... and then lit lamps must be this much brighter than that paint
    steady_window: float = 0.0  # s: judge the ratio's minimum over this window (glints)
    blink_steady: float = 0.45  # s: with blinking lamps the ratio is judged by its minimum over this
    baseline_prior: float = 0.02  # ratio of lamps off, for a track first seen with lit-looking lamps
    lit_ratio: float = 0.1  # a first ratio this high is taken as lit (its baseline is the prior)
    baseline_up_off: float = 0.2  # per frame: how fast the baseline follows the ratio while off
    baseline_up_on: float = 0.005  # ... and while on (slow creep)
    on_delta: float = 0.05  # ratio above the baseline that switches the brake on
    on_factor: float = 1.5  # ... and at least this multiple of the baseline
    off_delta: float = 0.025  # below this above the baseline it switches off again
    min_height: float = 12.0  # px: smaller boxes are "unknown"
    min_visible: float = 0.5  # share of the lamp regions not hidden by nearer objects to measure
    max_age: int = 10  # frames a track's lamp memory is kept without the track


def brake_pixels(ycc: np.ndarray, y_thresh: float, cr_min: float, red_hue: float = 1.5) -> np.ndarray:
    """Lit-red mask of a YCrCb patch: Y above ``y_thresh``, Cr at least ``cr_min`` above
    neutral and ``red_hue`` × the blue deficit (128 - Cb): red, not amber or orange."""
    Y, Cr, Cb = ycc[..., 0], ycc[..., 1] - 128.0, 128.0 - ycc[..., 2]
    return (Y > y_thresh) & (Cr > cr_min) & (Cr > red_hue * Cb)


def _red_y(p: np.ndarray, cfg: BrakeConfig) -> np.ndarray:
    """Y of the red-chroma pixels of a YCrCb patch (any brightness)."""
    cr, cb = p[..., 1] - 128.0, 128.0 - p[..., 2]
    return p[..., 0][(cr > cfg.cr_min) & (cr > cfg.red_hue * cb)]


def _median(a: np.ndarray) -> float:
    return float(np.partition(a, a.size // 2)[a.size // 2])


def brake_threshold(patches: list[np.ndarray], cfg: BrakeConfig, paint: np.ndarray | None = None) -> float:
    """The adaptive Y threshold, the largest of: ``y_floor`` (unlit lamps are darker);
    ``y_factor`` × the median Y of the red-chroma pixels of the lamp regions (where lit
    lamps make up most of them, glare around them no longer counts); and, where the body
    between the lamps (``paint``, a YCrCb patch) is itself red, ``paint_margin`` × that
    paint's median Y (lamps must outshine red paint)."""
    ys = [_red_y(p, cfg) for p in patches if p.size]
    ys = np.concatenate(ys) if ys else np.zeros(0)
    thr = cfg.y_floor if ys.size == 0 else max(cfg.y_floor, cfg.y_factor * _median(ys))
    if paint is not None and paint.size:
        red = _red_y(paint, cfg)
        if red.size >= cfg.paint_share * paint.shape[0] * paint.shape[1]:
            thr = max(thr, cfg.paint_margin * _median(red))
    return thr


def brake_ratio(image: np.ndarray, box: dict, cfg: BrakeConfig | None = None, want_mask: bool = False,
                occluders: list | None = None) -> tuple[float | None, dict]:
    """Share of lit-red pixels over the three lamp regions of a vehicle box (less the
    pixels of ``occluders``, nearer objects' boxes; None where less than ``min_visible``
    of the regions is seen), and (with ``want_mask``) the regions and their masks."""
    cfg = cfg or BrakeConfig()
    H, W = image.shape[:2]
    rects = lamp_regions(box, W, H, paint=True)
    paint_rect = rects.pop("paint")
    patches = {k: _ycrcb(image, r) for k, r in rects.items()}
    seen = {k: visible_mask(r, occluders or []) for k, r in rects.items()}
    paint = _ycrcb(image, paint_rect)
    paint_seen = visible_mask(paint_rect, occluders or [])
    thr = brake_threshold([p if seen[k] is None else p[seen[k]] for k, p in patches.items()], cfg,
                          paint if paint_seen is None else paint[paint_seen][None])
    lit = total = 0
    masks = {}
    for k, p in patches.items():
        if p.size == 0:
            continue
        m = brake_pixels(p, thr, cfg.cr_min, cfg.red_hue)
        if seen[k] is not None:
            m &= seen[k]
            total += int(np.count_nonzero(seen[k]))
        else:
            total += m.size
        lit += int(np.count_nonzero(m))
        if want_mask:
            masks[k] = m
    area = sum(p.shape[0] * p.shape[1] for p in patches.values())
    if total < cfg.min_visible * area or total == 0:
        return None, ({"rects": rects, "masks": masks, "y_thresh": thr} if want_mask else {})
    return lit / total, ({"rects": rects, "masks": masks, "y_thresh": thr} if want_mask else {})


@dataclass
class BrakeFilter:
    """Per-track brake state: recent ratios, rolling baseline, hysteresis."""

    recent: list = field(default_factory=list)  # (timestamp, ratio) over the steady windows
    baseline: float | None = None
    on: bool = False
    blinking: bool = False
    lamps: "LampHistory" = None  # left/right lamp energy, to tell blinking lamps
    last_frame: int = 0

    def update(self, t: float, ratio: float, cfg: BrakeConfig,
               energies: tuple | None = None) -> tuple[bool, float, float]:
        """Push a frame's ratio (and the left/right lamp energies); returns (on, steady
        ratio, baseline)."""
        span = max(cfg.steady_window, cfg.blink_steady)
        self.recent = [(u, r) for u, r in self.recent if u > t - span - 1e-6] + [(t, ratio)]
        # lamps blinking (hazard, turn signals: red ones, or amber glow over red paint) are
        # not braking: judge the ratio by the blink's dark phases, its minimum over a period
        if energies is not None and None not in energies:
            icfg = _blink_config(cfg)
            if self.lamps is None:
                self.lamps = LampHistory()
            self.lamps.push(t, energies[0], energies[1], icfg.window)
            h = self.lamps
            self.blinking = (len(h.t) >= 5 and classify_indicator(np.array(h.t), np.array(h.left),
                                                                   np.array(h.right), icfg)[0] != "none")
        window = max(cfg.steady_window, cfg.blink_steady if self.blinking else 0.0)
        steady = min(r for u, r in self.recent if u > t - window - 1e-6)
        if self.baseline is None:  # first sight: lamps off, unless the ratio already looks lit
            self.baseline = steady if steady < cfg.lit_ratio else cfg.baseline_prior
        b = self.baseline
        if self.on:
            self.on = steady - b > cfg.off_delta
        else:
            self.on = steady - b > cfg.on_delta and steady > cfg.on_factor * b
        if steady < b:
            b = 0.5 * (b + steady)
        else:
            b += (cfg.baseline_up_on if self.on else cfg.baseline_up_off) * (steady - b)
        self.baseline = b
        return self.on, steady, b


def _blink_config(cfg: BrakeConfig) -> "IndicatorConfig":
    return IndicatorConfig()


def faces_camera(obj: dict) -> bool:
    """Whether a tracked vehicle shows its front (heading towards the camera)."""
    yaw = obj.get("yaw")
    return yaw is not None and math.cos(yaw) < math.cos(2.0)


def _vehicle_boxes(objects: list[dict], min_height: float):
    for o in objects:
        if o.get("cls") in VEHICLES and o.get("box") and o.get("track_id") is not None:
            b = o["box"]
            if b["y2"] - b["y1"] >= min_height and b["x2"] - b["x1"] >= 2:
                yield o


class Brake(Stage):
    """Brake lights ON/OFF per vehicle track: lit-red pixel ratio (YCbCr) in the rear-lamp
    regions against the track's own baseline, with hysteresis."""

    name = "brake"
    Config = BrakeConfig
    requires = ("track",)
    stateful = True

    def __init__(self, config: BrakeConfig | None = None) -> None:
        super().__init__(config)
        self.filters: dict[int, BrakeFilter] = {}
        self.frame_no = 0

    def process(self, ctx: Context) -> dict:
        c = self.config
        self.frame_no += 1
        objects = [dict(o) for o in ctx.get("objects", [])]
        for o in objects:
            if o.get("cls") in VEHICLES:
                o["brake"] = "unknown"  # unless measured below: too small, untracked, seen from the front
        todo = [o for o in _vehicle_boxes(objects, c.min_height) if not faces_camera(o)]
        image = ctx.frame.image if todo else None
        shown = []
        for o in todo:
            ratio, info = brake_ratio(image, o["box"], c, want_mask=True, occluders=occluders_of(o, objects))
            f = self.filters.setdefault(int(o["track_id"]), BrakeFilter())
            f.last_frame = self.frame_no
            if ratio is None:  # lamps hidden: the last state holds, if any
                o["brake"] = ("on" if f.on else "off") if f.baseline is not None else "unknown"
                continue
            occ = occluders_of(o, objects)
            energies = tuple(lamp_energy(image, info["rects"][k], occ) for k in ("left", "right"))
            on, steady, base = f.update(ctx.frame.timestamp, ratio, c, energies)
            o["brake"] = "on" if on else "off"
            shown.append((o, info, steady, base))
        self.filters = {k: f for k, f in self.filters.items() if self.frame_no - f.last_frame <= c.max_age}
        if shown:
            ctx.debug("brake", lambda: draw_brake(image, shown))
        return {"objects": objects}

    def state_dict(self) -> dict:
        return {"filters": self.filters, "frame_no": self.frame_no}

    def load_state(self, state: dict | None) -> None:
        state = state or {}
        self.filters = dict(state.get("filters", {}))
        self.frame_no = state.get("frame_no", 0)


# ----------------------------------------------------------------------------- indicators


@dataclass
class IndicatorConfig(StageConfig):
    window: float = 2.0  # s of lamp history analysed
    min_history: float = 0.8  # s of a track before it gets a decision (else "unknown")
    f_min: float = 1.0  # Hz, blink band (turn signals flash 60-120 times a minute, up to 150)
    f_max: float = 2.5
    f_step: float = 0.05
    r2_min: float = 0.6  # share of the detrended variance the best sinusoid explains
    amp_min: float = 0.6  # absolute amplitude of the lamp energy (Cr·Y units / 255)
    amp_rel: float = 0.08  # ... and relative to the lamp energy's level
    min_cycles: float = 1.2  # cycles of the fitted frequency the history must span
    max_phase: float = 1.0  # rad: both sides blinking within this phase are a hazard warning
    hold: float = 0.4  # s a blink decision is held when the evidence dips
    box_alpha: float = 1.0  # weight of the new box in the track's smoothed box (1: no smoothing)
    pad: float = 0.0  # side lamp regions reach this share of the width past the box
    min_height: float = 12.0
    max_age: int = 10


def lamp_energy(image: np.ndarray, rect: tuple[int, int, int, int], occluders: list | None = None,
                min_visible: float = 0.5) -> float | None:
    """Brightness of lamp-coloured (red/amber) light in a region: the sum of
    (Cr-128)⁺·Y/255 over its pixels not covered by ``occluders``, per pixel of the whole
    region (so the jittering edge of a nearer box over plain body changes it little);
    None where less than ``min_visible`` of the region is seen."""
    p = _ycrcb(image, rect)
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


def blink_fit(t: np.ndarray, s: np.ndarray, cfg: IndicatorConfig, freq: float | None = None) -> BlinkFit:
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
                       cfg: IndicatorConfig) -> tuple[str, BlinkFit, BlinkFit]:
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
        b = np.array([box["x1"], box["y1"], box["x2"], box["y2"]], np.float64)
        self.box = b if self.box is None or alpha >= 1.0 else alpha * b + (1.0 - alpha) * self.box
        return dict(zip(("x1", "y1", "x2", "y2"), (float(v) for v in self.box)))

    def push(self, t: float, left: float, right: float, window: float) -> None:
        if self.first is None:
            self.first = t
        self.t.append(t)
        self.left.append(left)
        self.right.append(right)
        keep = next((i for i, u in enumerate(self.t) if u >= t - window - 1e-6), len(self.t))
        del self.t[:keep], self.left[:keep], self.right[:keep]


class Indicator(Stage):
    """Turn indicators per vehicle track: blinking (1-2.5 Hz periodicity) of the left and
    right lamps' brightness history; left / right / hazard, braking kept apart."""

    name = "indicator"
    Config = IndicatorConfig
    requires = ("track",)
    stateful = True

    def __init__(self, config: IndicatorConfig | None = None) -> None:
        super().__init__(config)
        self.histories: dict[int, LampHistory] = {}
        self.frame_no = 0

    def step(self, track_id: int, t: float, left: float, right: float) -> tuple[str, LampHistory, tuple]:
        c = self.config
        h = self.histories.setdefault(track_id, LampHistory())
        h.push(t, left, right, c.window)
        h.last_frame = self.frame_no
        if t - h.first < c.min_history - 1e-6:
            return "unknown", h, (NO_BLINK, NO_BLINK)
        label, fl, fr = classify_indicator(np.array(h.t), np.array(h.left), np.array(h.right), c)
        if label != "none":
            h.decision, h.decided_at = label, t
        elif h.decision in ("left", "right", "hazard") and t - h.decided_at <= c.hold:
            label = h.decision  # a blink's evidence dips at the edges of the window
        else:
            h.decision = label
        return label, h, (fl, fr)

    def process(self, ctx: Context) -> dict:
        c = self.config
        self.frame_no += 1
        objects = [dict(o) for o in ctx.get("objects", [])]
        for o in objects:
            if o.get("cls") in VEHICLES:
                o["indicator"] = "unknown"  # unless measured below
        todo = list(_vehicle_boxes(objects, c.min_height))
        image = ctx.frame.image if todo else None
        shown = []
        if todo:
            H, W = image.shape[:2]
        for o in todo:
            hist = self.histories.setdefault(int(o["track_id"]), LampHistory())
            rects = lamp_regions(hist.smooth(o["box"], c.box_alpha), W, H, pad=c.pad)
            occ = occluders_of(o, objects)
            a, b = lamp_energy(image, rects["left"], occ), lamp_energy(image, rects["right"], occ)
            if faces_camera(o):  # the vehicle's left lamp is on the image right
                a, b = b, a
            if a is None or b is None:  # a lamp hidden by a nearer object: no sample, last decision holds
                o["indicator"] = hist.decision
                hist.last_frame = self.frame_no
                continue
            label, h, fits = self.step(int(o["track_id"]), ctx.frame.timestamp, a, b)
            o["indicator"] = label
            shown.append((o, rects, h, fits))
        self.histories = {k: h for k, h in self.histories.items() if self.frame_no - h.last_frame <= c.max_age}
        if shown:
            ctx.debug("indicator", lambda: draw_indicators(image, shown, c))
        return {"objects": objects}

    def state_dict(self) -> dict:
        return {"histories": self.histories, "frame_no": self.frame_no}

    def load_state(self, state: dict | None) -> None:
        state = state or {}
        self.histories = dict(state.get("histories", {}))
        self.frame_no = state.get("frame_no", 0)


# ----------------------------------------------------------------------------- debug images

LAMP_BGR = {"on": (60, 60, 255), "off": (160, 160, 160), "left": (0, 200, 255), "right": (0, 200, 255),
            "hazard": (0, 120, 255), "none": (160, 160, 160), "unknown": (110, 110, 110)}


def draw_brake(image: np.ndarray, shown: list) -> np.ndarray:
    """The frame with each vehicle's lamp regions, lit-red pixels painted red, and the
    ratio against its baseline."""
    out = image.copy()
    for o, info, steady, base in shown:
        for k, (x0, y0, x1, y1) in info["rects"].items():
            m = info["masks"].get(k)
            if m is not None and m.size:
                roi = out[y0:y1, x0:x1]
                roi[m] = (0, 0, 255)
            cv2.rectangle(out, (x0, y0), (max(x1 - 1, x0), max(y1 - 1, y0)), (255, 255, 0), 1)
        b = o["box"]
        colour = LAMP_BGR[o["brake"]]
        cv2.rectangle(out, (int(b["x1"]), int(b["y1"])), (int(b["x2"]), int(b["y2"])), colour, 1)
        cv2.putText(out, f"#{o['track_id']} {o['brake']} {steady:.2f}/{base:.2f}",
                    (int(b["x1"]), max(int(b["y1"]) - 3, 9)), cv2.FONT_HERSHEY_SIMPLEX, 0.35, colour, 1, cv2.LINE_AA)
    return out


def draw_blink_trace(t: np.ndarray, left: np.ndarray, right: np.ndarray, fits: tuple, label: str,
                     size: tuple[int, int] = (240, 120)) -> np.ndarray:
    """Plot of a track's left (amber) and right (cyan) lamp energy over its history, with
    each side's fitted sinusoid (thin) where it was found blinking, and the decision."""
    w, h = size
    img = np.full((h, w, 3), 24, np.uint8)
    t = np.asarray(t, np.float64)
    if len(t) < 2:
        return img
    series = [np.asarray(left, np.float64), np.asarray(right, np.float64)]
    lo = min(float(s.min()) for s in series)
    hi = max(float(s.max()) for s in series)
    span = max(hi - lo, 1e-6)
    t0, t1 = float(t[0]), float(max(t[-1], t[0] + 1e-6))

    def px(tt, v):
        x = 6 + (np.asarray(tt) - t0) / (t1 - t0) * (w - 12)
        y = h - 18 - (np.asarray(v) - lo) / span * (h - 34)
        return np.column_stack((x, y)).round().astype(np.int32)

    for s, colour, fit in zip(series, ((0, 190, 255), (255, 220, 0)), fits):
        cv2.polylines(img, [px(t, s)], False, colour, 1, cv2.LINE_AA)
        for p in px(t, s):
            cv2.circle(img, tuple(int(v) for v in p), 2, colour, -1)
        if fit.blinking:
            tt = np.linspace(t0, t1, 80)
            trend = fit.level
            curve = trend + fit.amplitude * np.cos(2 * np.pi * fit.freq * tt - fit.phase)
            cv2.polylines(img, [px(tt, curve)], False, tuple(int(c * 0.6) for c in colour), 1, cv2.LINE_AA)
    fl, fr = fits
    cv2.putText(img, f"{label}  L {fl.freq:.1f}Hz r2 {fl.r2:.2f}  R {fr.freq:.1f}Hz r2 {fr.r2:.2f}", (4, h - 5),
                cv2.FONT_HERSHEY_SIMPLEX, 0.3, (230, 230, 230), 1, cv2.LINE_AA)
    return img


def draw_indicators(image: np.ndarray, shown: list, cfg: IndicatorConfig) -> np.ndarray:
    """The frame with each vehicle's lamp regions and indicator decision, and below it the
    blink trace plot of every track."""
    out = image.copy()
    plots = []
    for o, rects, h, fits in shown:
        for k in ("left", "right"):
            x0, y0, x1, y1 = rects[k]
            cv2.rectangle(out, (x0, y0), (max(x1 - 1, x0), max(y1 - 1, y0)), (0, 200, 255), 1)
        b = o["box"]
        colour = LAMP_BGR[o["indicator"]]
        cv2.putText(out, f"#{o['track_id']} {o['indicator']}", (int(b["x1"]), max(int(b["y1"]) - 3, 9)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.35, colour, 1, cv2.LINE_AA)
        p = draw_blink_trace(np.array(h.t), np.array(h.left), np.array(h.right), fits, o["indicator"])
        cv2.putText(p, f"#{o['track_id']}", (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (230, 230, 230), 1, cv2.LINE_AA)
        plots.append(p)
    W = out.shape[1]
    per_row = max(1, W // plots[0].shape[1])
    rows = []
    for i in range(0, len(plots), per_row):
        row = np.hstack(plots[i:i + per_row])
        pad = np.zeros((row.shape[0], W, 3), np.uint8)
        pad[:, :min(W, row.shape[1])] = row[:, :W]
        rows.append(pad)
    return np.vstack([out] + rows)
