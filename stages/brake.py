"""Brake stage: brake lights ON/OFF per tracked vehicle (``objects.brake``).

The rear-lamp regions of each box come from :mod:`stages.lamp_signals`.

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

**High-mounted stop lamp** (:func:`third_lamp`): a car's third brake lamp, centred at
the top of its rear window, is lit only while it brakes, so where it shows lit in two of
the last three frames the brake is on whatever the ratio says. It is a wide strip of
bright light, red to orange (saturated lamps lose their hue: a lit core reads about R 255,
G 200, B 100), well above the brightness of what surrounds it. This catches what the
ratio misses on real footage: lamps lit from the first frame a track is seen, so the
baseline learns "lit" as "off", and overexposed lamps that fail the red-not-amber test.

Debug image: ``brake`` (each vehicle's lamp regions and lit-red mask, ratio against baseline).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from twin.stage import Context, Stage, StageConfig, option
from twin.vocab import VEHICLES

from .lamp_signals import (LAMP_BGR, BlinkConfig, LampHistory, classify_indicator, faces_camera, lamp_energy,
                           lamp_regions, occluders_of, rows_with, vehicle_boxes, visible_mask, ycrcb)


@dataclass
class BrakeConfig(StageConfig):
    y_floor: float = option(90.0, 0, 255)  # Y levels: lit red pixels are at least this bright ...
    y_factor: float = option(0.8, 0, 1)  # ... and at least this share of the median Y of the vehicle's red pixels
    cr_min: float = option(20.0, 0, 127)  # Cr above neutral (128) of a red pixel ...
    red_hue: float = option(1.5, 0)  # ... and above this multiple of its blue deficit (orange and amber are not red)
    paint_share: float = option(0.3, 0, 1)  # the body between the lamps is red paint when this share of it is red ...
    paint_margin: float = option(1.2, 0)  # ... and then lit lamps must be this much brighter than that paint
    steady_window: float = option(0.0, 0)  # s: judge the ratio's minimum over this window (glints)
    blink_steady: float = option(0.45, 0)  # s: with blinking lamps the ratio is judged by its minimum over this
    baseline_prior: float = option(0.02, 0, 1)  # ratio of lamps off, for a track first seen with lit-looking lamps
    lit_ratio: float = option(0.1, 0, 1)  # a first ratio this high is taken as lit (its baseline is the prior)
    baseline_up_off: float = option(0.2, 0, 1)  # per frame: how fast the baseline follows the ratio while off
    baseline_up_on: float = option(0.005, 0, 1)  # ... and while on (slow creep)
    on_delta: float = option(0.05, 0, 1)  # ratio above the baseline that switches the brake on
    on_factor: float = option(1.5, 0)  # ... and at least this multiple of the baseline
    off_delta: float = option(0.025, 0, 1)  # below this above the baseline it switches off again
    min_height: float = option(12.0, 0)  # px: smaller boxes are "unknown"
    min_visible: float = option(0.5, 0, 1)  # share of the lamp regions not hidden by nearer objects to measure
    max_age: int = option(10, 0)  # frames a track's lamp memory is kept without the track
    third_lamp: bool = True  # cars: a lit high-mounted stop lamp means braking (third_lamp)
    third_min_px: float = option(60.0, 0)  # box width from which that lamp is looked for (it is 1/6 of it)
    third_cr_min: float = option(30.0, 0, 127)  # Cr above neutral of its lit pixels (an unlit lens, orange paint: ~25)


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
    patches = {k: ycrcb(image, r) for k, r in rects.items()}
    seen = {k: visible_mask(r, occluders or []) for k, r in rects.items()}
    paint = ycrcb(image, paint_rect)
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


def third_lamp(image: np.ndarray, box: dict, min_px: float = 60.0, brighter: float = 1.5, y_min: float = 90.0,
               cr_min: float = 30.0, aspect: float = 3.0, width: tuple[float, float] = (0.1, 0.3),
               centred: float = 0.12, occluders: list | None = None) -> bool | None:
    """Whether a car box shows a lit high-mounted stop lamp: in the middle two fifths of
    its top third, a blob of pixels at least ``brighter`` times that region's median
    luminance (and ``y_min``) with Cr ``cr_min`` above neutral (red or orange), ``width``
    (share of the box) wide, ``aspect`` times wider than high, its centre within
    ``centred`` of the box's; pixels of ``occluders`` (nearer objects' boxes) do not count.
    None for boxes narrower than ``min_px``."""
    x1, y1, x2, y2 = box["x1"], box["y1"], box["x2"], box["y2"]
    w, h = x2 - x1, y2 - y1
    if w < min_px:
        return None
    H, W = image.shape[:2]
    a, b = int(max(x1 + 0.3 * w, 0)), int(max(y1, 0))
    c, d = int(min(x1 + 0.7 * w, W)), int(min(y1 + 0.35 * h, H))
    if c - a < 8 or d - b < 4:
        return None
    ycc = ycrcb(image, (a, b, c, d))
    Y, Cr = ycc[..., 0], ycc[..., 1] - 128.0
    lit = (Y > max(y_min, brighter * _median(Y.ravel()))) & (Cr > cr_min)
    seen = visible_mask((a, b, c, d), occluders or [])
    lit = (lit if seen is None else lit & seen).astype(np.uint8)
    n, _, stats, _ = cv2.connectedComponentsWithStats(lit, connectivity=8)
    bw, bh = stats[1:, 2], stats[1:, 3]
    cx = (a + stats[1:, 0] + bw / 2 - x1) / w
    return bool(((bw >= width[0] * w) & (bw <= width[1] * w) & (bw >= aspect * bh) & (np.abs(cx - 0.5) < centred)).any())


@dataclass
class BrakeFilter:
    """Per-track brake state: recent ratios, rolling baseline, hysteresis."""

    recent: list = field(default_factory=list)  # (timestamp, ratio) over the steady windows
    baseline: float | None = None
    on: bool = False
    blinking: bool = False
    lamps: "LampHistory" = None  # left/right lamp energy, to tell blinking lamps
    last_frame: int = 0
    thirds: list = field(default_factory=list)  # the high-mounted lamp lit, last three frames

    def update(self, t: float, ratio: float, cfg: BrakeConfig,
               energies: tuple | None = None, third: bool | None = None) -> tuple[bool, float, float]:
        """Push a frame's ratio (the left/right lamp energies, and whether the high-mounted
        lamp is lit, None where not looked at); returns (on, steady ratio, baseline)."""
        self.thirds = (self.thirds + [bool(third)])[-3:]
        third_on = sum(self.thirds) >= 2
        span = max(cfg.steady_window, cfg.blink_steady)
        self.recent = [(u, r) for u, r in self.recent if u > t - span - 1e-6] + [(t, ratio)]
        # lamps blinking (hazard, turn signals: red ones, or amber glow over red paint) are
        # not braking: judge the ratio by the blink's dark phases, its minimum over a period
        if energies is not None and None not in energies:
            icfg = BlinkConfig()
            if self.lamps is None:
                self.lamps = LampHistory()
            self.lamps.push(t, energies[0], energies[1], icfg.window)
            h = self.lamps
            self.blinking = (len(h.t) >= 5 and classify_indicator(np.array(h.t), np.array(h.left),
                                                                   np.array(h.right), icfg)[0] != "none")
        window = max(cfg.steady_window, cfg.blink_steady if self.blinking else 0.0)
        steady = min(r for u, r in self.recent if u > t - window - 1e-6)
        if self.baseline is None:  # first sight: lamps off, unless they already look lit
            self.baseline = steady if steady < cfg.lit_ratio and not third else cfg.baseline_prior
        b = self.baseline
        if self.on:
            self.on = steady - b > cfg.off_delta
        else:
            self.on = steady - b > cfg.on_delta and steady > cfg.on_factor * b
        self.on |= third_on  # while on, the baseline only creeps: it does not learn lit lamps as off
        if steady < b:
            b = 0.5 * (b + steady)
        else:
            b += (cfg.baseline_up_on if self.on else cfg.baseline_up_off) * (steady - b)
        self.baseline = b
        return self.on, steady, b


class Brake(Stage):
    """Brake lights ON/OFF per vehicle track: lit-red pixel ratio (YCbCr) in the rear-lamp
    regions against the track's own baseline, with hysteresis."""

    name = "brake"
    Config = BrakeConfig
    consumes = ("objects.track_id", "objects.box", "objects.cls")
    uses = ("objects.yaw", "objects.center")
    provides = ("objects.brake",)
    stateful = True
    state_types = (BrakeFilter, LampHistory)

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
        vehicles = list(vehicle_boxes(objects, c.min_height))
        image = ctx.frame.image if vehicles else None
        shown = []
        for o in vehicles:
            occ = occluders_of(o, objects)
            third = third_lamp(image, o["box"], c.third_min_px, cr_min=c.third_cr_min, occluders=occ) \
                if c.third_lamp and o["cls"] == "car" else None
            if faces_camera(o) and not third:  # a lit red lamp up there is a rear, whatever the track's heading
                continue
            ratio, info = brake_ratio(image, o["box"], c, want_mask=True, occluders=occ)
            f = self.filters.setdefault(int(o["track_id"]), BrakeFilter())
            f.last_frame = self.frame_no
            if ratio is None:  # lamps hidden: the last state holds, if any
                o["brake"] = ("on" if f.on else "off") if f.baseline is not None else "unknown"
                continue
            energies = tuple(lamp_energy(image, info["rects"][k], occ) for k in ("left", "right"))
            on, steady, base = f.update(ctx.frame.timestamp, ratio, c, energies, third)
            o["brake"] = "on" if on else "off"
            shown.append((o, info, steady, base))
        self.filters = {k: f for k, f in self.filters.items() if self.frame_no - f.last_frame <= c.max_age}
        if shown:
            ctx.debug("brake", lambda: draw_brake(image, shown))
        return {"objects": rows_with(objects, "brake")}

    def state_dict(self) -> dict:
        return {"filters": self.filters, "frame_no": self.frame_no}

    def load_state(self, state: dict | None) -> None:
        state = state or {}
        self.filters = dict(state.get("filters", {}))
        self.frame_no = state.get("frame_no", 0)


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
