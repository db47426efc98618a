"""Traffic-light stage: lit colour, arrow, facing and flashing of each detected light.

Per box, pure functions over the crop (:func:`classify_crop`), after the Einstein Vision
report's HSV heuristics, made robust for housings that do not fill their box and for
cameras whose red LEDs clip:

1. **Orientation.** A box wider than ``horizontal_ratio`` × its height is a horizontal
   housing; it is turned so its lamps run top to bottom (US horizontal housings put red
   on the left, so the left end becomes the top).
2. **Housing.** The central columns (a fifth of the width off each side: housing edges,
   background), and the end rows that look like background (brighter than the housing
   and no more saturated than it) trimmed away, at most ``trim_max`` of the height at
   each end.
3. **Lamp position.** A lamp map: HSV value above the housing's own level (its 40th
   percentile), favouring saturated light, plus lamp-coloured chroma above the housing's
   (what is left of a lamp in a washed-out crop); its mean over three equal segments
   along the housing (red, yellow, green from the top) is the lamp-position evidence.
4. **Hue.** The colour mass (brightness × chroma above the housing's median and its
   noise) of the red, amber and green hue families confirms the colour. A clipped lamp's
   white core has no chroma and so no hue; the ring of saturated colour around it
   carries the colour. Hue enters as a log-likelihood under a confusion model
   (:func:`hue_confusion`): red and amber are neighbours (a red LED clipped to orange
   votes amber), green is far from both, so hue separates green from the others much
   more than red from yellow, where position decides. Little colour gives little hue
   evidence (``hue_floor``), none gives none.
5. **Decision.** ``log(segment share) + hue_weight · hue log-likelihood`` per colour, with
   green needing a margin (``green_margin``) and a green call that the hue contradicts in
   favour of red falling back to the next colour: a red taken for green is the one
   mistake that must not happen.
6. **Facing.** The front shows a lit lamp: the brightest segment clearly above the
   others or lamp-coloured mass concentrated in one segment; a uniform housing is its
   back (state ``unknown``).
7. **Arrow** (:func:`arrow_direction`), where the lit lamp is big enough
   (``arrow_min_px``), on a square around it: grayscale (the max of B, G, R), histogram
   equalisation, adaptive threshold, largest contour; a round lamp (solid, or lighting
   most of its disc) is ``none``; otherwise the minimum-area rectangle's angle gives the
   long axis (vertical: ``straight``), and the side of the shape's hull deficit (the
   concave side: behind an arrowhead, inside a chevron) tells left from right.

Measured (``twin eval traffic-lights`` on the 1187 labelled crops, vertical US housings
from another camera than KITTI): accuracy 0.992, red recall 1.0, no red read as green;
the naive brightest-third rule scores 0.878. Arrows have no labels there: on cv2-drawn
arrows they are right, on the real crops most calls are real arrows, with some round
lamps taken for arrows.

Across frames (:class:`LightTracker`): lights get ids by box overlap with the previous
frames' lights (the detector gives none); each track runs a forward (HMM) filter over the
three colours, so a confident observation switches at once and an ambiguous one is held;
a lamp alternating lit/unlit 0.5-3 times a second for ``flash_window`` s is ``flashing``
(its colour kept through the dark phases).

Output: ``{"traffic_lights": [...]}`` (:class:`twin.schema.TrafficLight`) with
``track_id``, ``state``, ``arrow``, ``facing``, ``flashing``. Debug image ``lights``: each
light's ROI, segments, brightness and hue masks (:func:`draw_decision`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from twin.objects import box_array, box_iou, rows
from twin.stage import Context, Stage, StageConfig, option


COLOURS = ("red", "yellow", "green")
# OpenCV hue (0-180) families: red wraps around 0; amber/yellow; green lamps are cyan-green
HUE_RED = (160, 10)
HUE_AMBER = (11, 35)
HUE_GREEN = (38, 97)


@dataclass
class TrafficLightsConfig(StageConfig):
    chroma_noise: float = option(3.0, 0, 255)  # levels of chroma above the housing's median that are still noise ...
    noise_sigmas: float = option(0.5, 0)  # ... or this many robust standard deviations of the housing's chroma
    horizontal_ratio: float = option(1.3, gt=0)  # width/height above which a housing is horizontal
    trim_max: float = option(0.15, 0, 0.5)  # at most this share of the length trimmed as background per end
    hue_weight: float = option(1.0, 0)  # weight of the hue log-likelihood next to the lamp position's
    green_margin: float = option(0.5, 0)  # nats green must win by (a red read as green costs the most)
    hue_floor: float = option(2e-4, gt=0)  # colour mass added to each hue family: little colour, little hue evidence
    # the two mixes are log-probabilities of the hue confusion matrix: neither may be 0 or fill a row
    red_amber_mix: float = option(0.3, gt=0, lt=1)  # share of red lamps showing amber hue (and amber lamps red)
    green_mix: float = option(0.05, gt=0, lt=0.5)  # share of red or amber lamps showing green hue (and the reverse)
    front_contrast: float = option(0.012, 0)  # lamp-map contrast of the brightest segment over the median one: lit
    front_colour: float = option(0.0004, 0)  # ... or this much more lamp-coloured mass in one segment than the median
    arrow_min_px: int = option(16, 1)  # lit lamps smaller than this (px) get arrow "unknown"
    arrow_solidity: float = option(0.82, 0, 1)  # lit shapes filling more of their convex hull are round lamps
    arrow_coverage: float = option(0.4, 0, 1)  # ... and so are those lighting more of the lamp's disc
    stay: float = option(0.7, 0, 1)  # HMM: probability that a light keeps its colour from one frame to the next
    forward: float = option(0.8, 0, 1)  # ... and of a change, the share going the cycle's way (red>green>yellow>red)
    temperature: float = option(1.0, gt=0)  # softness of the per-frame colour likelihoods
    match_iou: float = option(0.1, 0, 1)  # association of boxes with the previous frame's lights
    max_age: int = option(5, 0)  # frames a light is kept without a detection
    flash_window: float = option(3.0, gt=0)  # s of lit/unlit history for flashing
    min_width: float = option(2.0, 0)  # px, narrower boxes are left unknown
    min_height: float = option(6.0, 0)  # px, shorter ones too
    border: float = option(1.0, 0)  # px: boxes this close to the image border are cut, their lamps may be missing


@dataclass
class LightReading:
    """What one crop shows: the decision and the evidence behind it."""

    state: str  # red / yellow / green / unknown
    facing: str  # front / back / unknown
    arrow: str  # left / right / straight / none / unknown
    scores: np.ndarray  # (3,) log-evidence per colour (red, yellow, green)
    segments: np.ndarray  # (3,) mean brightness per segment
    hue: np.ndarray  # (3,) colour mass of the red, amber and green hue families
    lit: bool
    horizontal: bool
    rows: tuple[int, int]  # housing rows kept (in the oriented crop)
    debug: dict = field(default_factory=dict, repr=False)


def orient(crop: np.ndarray, horizontal_ratio: float = 1.3) -> tuple[np.ndarray, bool]:
    """The crop turned so its lamps run top to bottom, and whether it was horizontal."""
    h, w = crop.shape[:2]
    if w > horizontal_ratio * h:
        return cv2.rotate(crop, cv2.ROTATE_90_CLOCKWISE), True  # left end -> top
    return crop, False


def _family_lut() -> np.ndarray:
    lut = np.full(256, 3, np.uint8)  # 3: no lamp family (blue, purple)
    h = np.arange(256)
    lut[(h >= HUE_RED[0]) | (h <= HUE_RED[1])] = 0
    lut[(h >= HUE_AMBER[0]) & (h <= HUE_AMBER[1])] = 1
    lut[(h >= HUE_GREEN[0]) & (h <= HUE_GREEN[1])] = 2
    return lut


FAMILY_LUT = _family_lut()


def hue_family(H: np.ndarray) -> np.ndarray:
    """Per pixel, the hue family of an OpenCV hue (0-180): 0 red, 1 amber, 2 green, 3 none."""
    return FAMILY_LUT[H]


def quantile(a: np.ndarray, q: float) -> float:
    """The ``q`` quantile (lower element) of an array: a partial sort, no interpolation."""
    flat = a.reshape(-1)
    k = min(int(q * (flat.size - 1) + 0.5), flat.size - 1)
    return float(np.partition(flat, k)[k])


def hue_confusion(cfg: TrafficLightsConfig) -> np.ndarray:
    """``M[c, f]``: how often a lamp of colour ``c`` shows hue family ``f`` (red, amber,
    green). Red and amber are neighbours (clipped red LEDs look orange, dim amber looks
    red), green is far from both: hue separates green from the others much more than it
    separates red from yellow, where the lamp's position decides."""
    a, g = cfg.red_amber_mix, cfg.green_mix
    return np.array([[1 - a - g, a, g], [a, 1 - a - g, g], [g, g, 1 - 2 * g]])


def housing_rows(V: np.ndarray, S: np.ndarray, trim_max: float = 0.15) -> tuple[int, int]:
    """Rows ``[top, bottom)`` of the housing: background rows (brighter than the housing's
    middle half by 40 levels and no more saturated than it) trimmed off both ends."""
    h = V.shape[0]
    if h < 8:
        return 0, h
    rv, rs = V.mean(axis=1), S.mean(axis=1)
    core = slice(h // 4, h - h // 4)
    v_ref, s_ref = quantile(rv[core], 0.5), quantile(rs[core], 0.5)
    bg = (rv > v_ref + 40.0) & (rs < s_ref)
    limit = int(trim_max * h)
    top = 0
    while top < limit and bg[top]:
        top += 1
    bottom = h
    while bottom > h - limit and bg[bottom - 1]:
        bottom -= 1
    return top, bottom


def classify_crop(crop: np.ndarray, cfg: TrafficLightsConfig | None = None, want_debug: bool = False) -> LightReading:
    """Colour, facing and arrow of one traffic-light crop (BGR uint8)."""
    cfg = cfg or TrafficLightsConfig()
    img, horizontal = orient(crop, cfg.horizontal_ratio)
    h, w = img.shape[:2]
    if h < 3 or w < 1:
        return LightReading("unknown", "unknown", "unknown", np.zeros(3), np.zeros(3), np.zeros(3), False,
                            horizontal, (0, h))
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    c0 = w // 5
    c1 = max(w - w // 5, c0 + 1)
    hsv_c = hsv[:, c0:c1]
    S = hsv_c[..., 1].astype(np.float32)
    V = hsv_c[..., 2].astype(np.float32)
    top, bottom = housing_rows(V, S, cfg.trim_max)
    fam = hue_family(hsv_c[top:bottom, :, 0])
    S, V = S[top:bottom], V[top:bottom]
    n = bottom - top

    v_ref = quantile(V, 0.4)
    bright = np.clip((V - v_ref) * (1.0 / max(255.0 - v_ref, 1.0)), 0.0, 1.0)
    chroma = S * V * (1.0 / 255.0)  # max - min of B, G, R: dark pixels' noisy saturation counts little
    c_med = quantile(chroma, 0.5)
    # the housing's own chroma noise (robust spread: the lamp's pixels are outliers)
    noise = max(cfg.chroma_noise, cfg.noise_sigmas * 1.4826 * quantile(np.abs(chroma - c_med), 0.5))
    sat_excess = np.clip((chroma - c_med - noise) * (1.0 / max(255.0 - c_med, 1.0)), 0.0, 1.0)
    in_family = fam < 3
    # lamp map: brightness (favouring saturated light) plus lamp-coloured saturation above
    # the housing's, which is what is left of a lamp in a washed-out crop
    lamp_map = bright * (0.5 + S * (1.0 / 255.0)) + sat_excess * in_family
    colour = np.maximum(bright, 0.2) * sat_excess
    hue_mass = np.bincount(fam.reshape(-1), colour.reshape(-1), minlength=4)[:3] / colour.size

    seg_of_row = np.minimum(np.arange(n) * 3 // n, 2)
    segments = np.bincount(seg_of_row, lamp_map.sum(axis=1), minlength=3) / \
        np.maximum(np.bincount(seg_of_row, minlength=3) * lamp_map.shape[1], 1)

    pos_share = (segments + 1e-3) / (segments.sum() + 3e-3)
    eps = 0.05 * float(hue_mass.sum()) + cfg.hue_floor
    hue_share = (hue_mass + eps) / (hue_mass.sum() + 3 * eps)
    # hue log-likelihood relative to colourless (equal shares): no colour, no hue evidence
    log_m = np.log(hue_confusion(cfg))
    scores = np.log(pos_share) + cfg.hue_weight * (log_m @ (hue_share - 1.0 / 3.0))
    # asymmetric cost: a red light read as green is the dangerous mistake, green has to win
    # by a margin
    scores[2] -= cfg.green_margin
    order = np.argsort(-scores)
    best = int(order[0])
    if best == 2 and hue_mass[0] > 2.0 * hue_mass[2] and hue_mass[0] >= cfg.front_colour:
        best = int(order[1]) if order[1] != 2 else 0

    contrast = float(segments.max() - np.sort(segments)[1])
    # lamp-coloured mass concentrated in one segment (noise on a plain housing is spread out)
    seg_colour = np.bincount(seg_of_row, (colour * in_family).sum(axis=1), minlength=3) / colour.size
    colour_contrast = float(seg_colour.max() - np.sort(seg_colour)[1])
    lit = contrast >= cfg.front_contrast or colour_contrast >= cfg.front_colour
    state = COLOURS[best] if lit else "unknown"
    facing = "front" if lit else "back"

    arrow = "unknown"
    dbg: dict = {}
    if lit:
        box = lamp_square(lamp_map, best, top, c0, w, img.shape[0])
        x0, y0, x1, y1 = box
        if min(x1 - x0, y1 - y0) >= cfg.arrow_min_px:
            arrow, adbg = arrow_direction(img[y0:y1, x0:x1], cfg.arrow_solidity, cfg.arrow_coverage, want_debug)
            dbg.update(adbg)
        dbg["lamp_box"] = box
    if want_debug:
        dbg.update(oriented=img, cols=(c0, c1), lamp_map=lamp_map, colour=colour, family=fam)
    return LightReading(state, facing, arrow, scores, segments, hue_mass, lit, horizontal, (top, bottom), dbg)


def lamp_square(lamp_map: np.ndarray, segment: int, top: int, c0: int, width: int,
                height: int) -> tuple[int, int, int, int]:
    """Box ``(x0, y0, x1, y1)`` (oriented crop pixels) of the lit lamp: a square of about
    the housing's width centred on the lamp map's weighted centre within the lit segment."""
    n = lamp_map.shape[0]
    r0, r1 = int(round(segment * n / 3)), max(int(round((segment + 1) * n / 3)), int(round(segment * n / 3)) + 1)
    seg = lamp_map[r0:r1]
    wgt = np.clip(seg - 0.5 * float(seg.max()), 0.0, None)
    total = float(wgt.sum())
    if total > 0:
        cy = float((wgt.sum(axis=1) * np.arange(r1 - r0)).sum()) / total + r0 + top
        cx = float((wgt.sum(axis=0) * np.arange(seg.shape[1])).sum()) / total + c0
    else:
        cy, cx = (r0 + r1) / 2 + top, width / 2
    half = 0.45 * min(width, (r1 - r0) * 1.2)
    x0, x1 = int(round(cx - half)), int(round(cx + half)) + 1
    y0, y1 = int(round(cy - half)), int(round(cy + half)) + 1
    edge = width // 10  # the housing's sides (and background beyond them) stay out
    return max(x0, edge), max(y0, 0), min(x1, width - edge), min(y1, height)


def arrow_direction(lamp: np.ndarray, max_solidity: float = 0.82, max_coverage: float = 0.4,
                    want_debug: bool = False) -> tuple[str, dict]:
    """``left`` / ``right`` / ``straight`` for an arrow lamp, ``none`` for a round one;
    ``lamp`` is a square crop centred on the lit lamp.

    Grayscale, histogram equalisation, adaptive (local Gaussian mean) threshold keeping
    what is brighter than its surroundings and than the lamp's Otsu level, inside the
    lamp's disc; the largest contour. A round lamp fills its convex hull (solidity near
    1) or most of the disc: ``none``. Otherwise the minimum-area rectangle's long axis
    near vertical is ``straight``; near horizontal, the arrow points away from its hull
    deficit (the concave side: behind an arrowhead, inside a chevron); a square-ish
    rectangle (chevrons) or a diagonal one is decided by that pointing direction alone
    (up within 45 degrees: ``straight``).
    """
    # grayscale as the max of B, G, R (HSV value): a red or green lamp is as bright as its
    # clipped white core, where luma would split them into a ring and a blob
    grey = cv2.GaussianBlur(lamp.max(axis=2), (3, 3), 0)
    eq = cv2.equalizeHist(grey)
    h, w = eq.shape
    block = max(3, min(h, w) | 1)  # about the lamp's size: the shape against its own surround
    mask = cv2.adaptiveThreshold(eq, 255, cv2.ADAPTIVE_THRESH_GAUSSIAN_C, cv2.THRESH_BINARY, block, -8)
    otsu, _ = cv2.threshold(eq, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    disc = np.zeros((h, w), np.uint8)
    cv2.ellipse(disc, (w // 2, h // 2), (max(w // 2, 1), max(h // 2, 1)), 0, 0, 360, 255, -1)
    mask &= ((eq > otsu).astype(np.uint8) * 255) & disc
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((2, 2), np.uint8))
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    dbg = {"arrow_mask": mask} if want_debug else {}
    if not contours:
        return "unknown", dbg
    cnt = max(contours, key=cv2.contourArea)
    area = cv2.contourArea(cnt)
    disc_area = float(np.count_nonzero(disc))
    if area < max(6.0, 0.05 * disc_area):
        return "unknown", dbg
    hull = cv2.convexHull(cnt)
    hull_area = max(cv2.contourArea(hull), 1e-6)
    solidity = area / hull_area
    (cx, cy), (rw, rh), angle = cv2.minAreaRect(cnt)
    if want_debug:
        dbg.update(contour=cnt, rect=((cx, cy), (rw, rh), angle))
    # share of the disc lit above the midpoint between the lamp's surround and its peak: a
    # round lamp (clipped or not) lights most of its disc, an arrow a thin glyph in it
    inside = disc > 0
    level = quantile(grey, 0.1)
    lit_share = float(np.count_nonzero(inside & (grey > 0.5 * (level + float(grey.max()))))) / max(disc_area, 1.0)
    if want_debug:
        dbg.update(solidity=solidity, lit_share=lit_share)
    if solidity > max_solidity or lit_share > max_coverage:
        return "none", dbg
    # long-axis direction of the rectangle, degrees from horizontal in [0, 90]
    long_angle = angle if rw >= rh else angle + 90.0
    tilt = abs(((long_angle + 90.0) % 180.0) - 90.0)  # 0 horizontal, 90 vertical
    elong = max(rw, rh) / max(min(rw, rh), 1e-6)
    # pointing direction: from the hull deficit's centroid to the shape's centroid (the
    # deficit's moments are the hull's less the shape's)
    ms, mh = cv2.moments(cnt), cv2.moments(hull)
    d_area = mh["m00"] - ms["m00"]
    if d_area < 1.0:
        return "none", dbg
    sx, sy = ms["m10"] / ms["m00"], ms["m01"] / ms["m00"]
    dx, dy = (mh["m10"] - ms["m10"]) / d_area, (mh["m01"] - ms["m01"]) / d_area
    px, py = sx - dx, sy - dy
    if elong >= 1.35:
        if tilt >= 60.0:
            return "straight", dbg
        if tilt <= 30.0:
            return ("left" if px < 0 else "right"), dbg
    # square-ish or diagonal: by the pointing direction (up within 45 degrees is straight)
    if -py >= abs(px):
        return "straight", dbg
    return ("left" if px < 0 else "right"), dbg


# ----------------------------------------------------------------------------- across frames


def crop_box(image: np.ndarray, box: dict, pad: float = 0.0) -> np.ndarray | None:
    """The pixels of a schema box (``x1 y1 x2 y2``), grown by ``pad`` of its size, clipped
    to the image; None where nothing is left."""
    H, W = image.shape[:2]
    x1, y1, x2, y2 = box["x1"], box["y1"], box["x2"], box["y2"]
    px, py = pad * (x2 - x1), pad * (y2 - y1)
    a, b = max(int(np.floor(x1 - px)), 0), max(int(np.floor(y1 - py)), 0)
    c, d = min(int(np.ceil(x2 + px)) + 1, W), min(int(np.ceil(y2 + py)) + 1, H)
    if c - a < 1 or d - b < 1:
        return None
    return image[b:d, a:c]


def softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max())
    return e / e.sum()


@dataclass
class LightTrack:
    id: int
    box: np.ndarray
    probs: np.ndarray  # filtered colour posterior (red, yellow, green)
    lit: list = field(default_factory=list)  # (timestamp, lit) of the recent frames
    misses: int = 0
    seen_lit: bool = False


def is_flashing(history: list, window: float, now: float) -> bool:
    """A lamp alternating lit/unlit: over the last ``window`` s of ``(t, lit)`` samples
    covering at least 60 % of it, at least three changes, each phase at least a fifth of
    the time, and no phase longer than 1.5 s (a steady light that went out once is not
    flashing)."""
    recent = [(t, v) for t, v in history if t >= now - window]
    if len(recent) < 4 or recent[-1][0] - recent[0][0] < 0.6 * window:
        return False
    lit = np.array([v for _, v in recent], bool)
    ts = np.array([t for t, _ in recent])
    changes = np.flatnonzero(lit[1:] != lit[:-1])
    if len(changes) < 3 or not 0.2 <= lit.mean() <= 0.8:
        return False
    edges = np.concatenate(([ts[0]], ts[changes + 1], [ts[-1]]))
    return float(np.diff(edges).max()) <= 1.5


def transition_matrix(cfg: TrafficLightsConfig) -> np.ndarray:
    """``T[i, j]``: probability of colour ``i`` now given colour ``j`` a frame ago; a light
    mostly stays, and changes mostly along its cycle (red to green to yellow to red)."""
    T = np.zeros((3, 3))
    change = 1.0 - cfg.stay
    for j, nxt in ((0, 2), (2, 1), (1, 0)):
        T[j, j] = cfg.stay
        T[nxt, j] = change * cfg.forward
        T[3 - j - nxt, j] = change * (1.0 - cfg.forward)
    return T


class LightTracker:
    """Ids by box overlap (the detector gives lights none) and a per-track forward filter
    over the three colours; pure of I/O, its state is plain data."""

    def __init__(self, cfg: TrafficLightsConfig) -> None:
        self.cfg = cfg
        self.tracks: list[LightTrack] = []
        self.next_id = 1

    def associate(self, boxes: np.ndarray) -> list[LightTrack | None]:
        """The track of each box (None: a new light), by optimal assignment on overlap,
        with a centre-distance fallback for small fast-moving boxes."""
        out: list[LightTrack | None] = [None] * len(boxes)
        if not len(boxes) or not self.tracks:
            return out
        tb = np.array([t.box for t in self.tracks])
        iou = box_iou(tb, boxes)
        tc = (tb[:, None, :2] + tb[:, None, 2:]) / 2
        bc = (boxes[None, :, :2] + boxes[None, :, 2:]) / 2
        size = np.maximum(tb[:, None, 3] - tb[:, None, 1], 1.0)
        dist = np.linalg.norm(tc - bc, axis=2) / size
        cost = np.where((iou >= self.cfg.match_iou) | (dist < 0.5), 1.0 - iou + 0.5 * dist, 1e6)
        rows, cols = linear_sum_assignment(cost)
        for r, c in zip(rows, cols):
            if cost[r, c] < 1e5:
                out[c] = self.tracks[r]
        return out

    def step(self, readings: list[LightReading | None], boxes: np.ndarray, timestamp: float) -> list[dict]:
        """Per box: ``track_id``, smoothed ``state``, ``facing``, ``flashing``."""
        cfg = self.cfg
        boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
        matched = self.associate(boxes)
        T = transition_matrix(cfg)
        out = []
        used = set()
        for reading, box, track in zip(readings, boxes, matched):
            if track is None:
                track = LightTrack(self.next_id, box, np.full(3, 1.0 / 3.0))
                self.next_id += 1
                self.tracks.append(track)
            used.add(track.id)
            track.box, track.misses = box, 0
            lit = reading is not None and reading.lit
            if lit:
                like = softmax(reading.scores / max(cfg.temperature, 1e-6))
                p = (T @ track.probs) * like
                track.probs = p / p.sum()
                track.seen_lit = True
            track.lit = [(t, v) for t, v in track.lit if t >= timestamp - cfg.flash_window]
            if reading is not None:  # no reading (too small, cut by the border): no evidence either way
                track.lit.append((timestamp, lit))
            flashing = track.seen_lit and is_flashing(track.lit, cfg.flash_window, timestamp)
            if lit or flashing:
                state = COLOURS[int(np.argmax(track.probs))]
                facing = "front"
            else:
                state = "unknown"
                facing = reading.facing if reading is not None else "unknown"
            out.append({"track_id": track.id, "state": state, "facing": facing, "flashing": bool(flashing)})
        for t in self.tracks:
            if t.id not in used:
                t.misses += 1
        self.tracks = [t for t in self.tracks if t.misses <= cfg.max_age]
        return out

    def state(self) -> dict:
        return {"tracks": self.tracks, "next_id": self.next_id}

    def load(self, s: dict | None) -> None:
        s = s or {}
        self.tracks = list(s.get("tracks", []))
        self.next_id = s.get("next_id", 1)


class TrafficLights(Stage):
    """Traffic-light colour (lamp position confirmed by hue), arrow, facing and flashing."""

    name = "traffic_lights"
    Config = TrafficLightsConfig
    consumes = ("traffic_lights.box",)
    provides = ("traffic_lights.track_id", "traffic_lights.state", "traffic_lights.arrow", "traffic_lights.facing",
                "traffic_lights.flashing")
    stateful = True
    state_types = (LightTrack,)

    def __init__(self, config: TrafficLightsConfig | None = None) -> None:
        super().__init__(config)
        self.tracker = LightTracker(self.config)

    def process(self, ctx: Context) -> dict:
        c = self.config
        lights = [dict(x) for x in ctx.get("traffic_lights", [])]
        image = ctx.frame.image if lights else None
        readings: list[LightReading | None] = []
        boxes = []
        for x in lights:
            box = x.get("box")
            reading = None
            if box is not None:
                boxes.append(box_array(box))
                H, W = image.shape[:2]
                cut = (box["x1"] <= c.border or box["y1"] <= c.border or box["x2"] >= W - 1 - c.border
                       or box["y2"] >= H - 1 - c.border)
                if box["x2"] - box["x1"] >= c.min_width and box["y2"] - box["y1"] >= c.min_height and not cut:
                    crop = crop_box(image, box)
                    reading = classify_crop(crop, c) if crop is not None else None
            else:
                boxes.append(np.full(4, -1e6))
            readings.append(reading)
        smoothed = self.tracker.step(readings, np.array(boxes).reshape(-1, 4), ctx.frame.timestamp)
        for x, r, s in zip(lights, readings, smoothed):
            x.update(s)
            x["arrow"] = r.arrow if r is not None and s["state"] != "unknown" else "unknown"
        if lights:
            ctx.debug("lights", lambda: draw_lights(image, lights, readings, c))
        fields = ("track_id", "state", "arrow", "facing", "flashing")
        return {"traffic_lights": rows([x["key"] for x in lights], **{f: [x.get(f) for x in lights] for f in fields})}

    def state_dict(self) -> dict:
        return self.tracker.state()

    def load_state(self, state: dict | None) -> None:
        self.tracker.load(state)


# ----------------------------------------------------------------------------- debug images

STATE_BGR = {"red": (40, 40, 255), "yellow": (0, 210, 255), "green": (90, 230, 60), "unknown": (160, 160, 160)}


def _to_bgr(gray01: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.clip(gray01 * 255.0, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)


def draw_decision(crop: np.ndarray, cfg: TrafficLightsConfig | None = None, scale: int = 4) -> np.ndarray:
    """One light's decision as a panel: the oriented ROI with the housing rows, the three
    segments (the chosen one framed in its colour) and the lamp box; the lamp map; the
    colour mass by hue family (red, amber, green drawn in their colours); the arrow mask
    with its contour and minimum-area rectangle; bars of the segment brightness and hue
    evidence; the decision as text."""
    cfg = cfg or TrafficLightsConfig()
    r = classify_crop(crop, cfg, want_debug=True)
    d = r.debug
    img = d.get("oriented", orient(crop, cfg.horizontal_ratio)[0])
    h, w = img.shape[:2]
    H, W = h * scale, w * scale
    roi = cv2.resize(img, (W, H), interpolation=cv2.INTER_NEAREST)
    top, bottom = r.rows
    c0, c1 = d.get("cols", (0, w))
    cv2.rectangle(roi, (c0 * scale, top * scale), (c1 * scale - 1, bottom * scale - 1), (255, 255, 255), 1)
    n = bottom - top
    for k in range(3):
        y0 = (top + int(round(k * n / 3))) * scale
        y1 = (top + int(round((k + 1) * n / 3))) * scale - 1
        chosen = r.state == COLOURS[k]
        cv2.rectangle(roi, (1, y0), (W - 2, y1), STATE_BGR[COLOURS[k]] if chosen else (90, 90, 90), 2 if chosen else 1)
    if "lamp_box" in d:
        x0, y0, x1, y1 = d["lamp_box"]
        cv2.rectangle(roi, (x0 * scale, y0 * scale), (x1 * scale - 1, y1 * scale - 1), (255, 0, 255), 1)

    def panel(gray_or_bgr: np.ndarray | None) -> np.ndarray:
        out = np.zeros((H, W, 3), np.uint8)
        if gray_or_bgr is None or gray_or_bgr.size == 0:
            return out
        p = gray_or_bgr if gray_or_bgr.ndim == 3 else _to_bgr(gray_or_bgr)
        ph, pw = p.shape[:2]
        ys, xs = (top, c0) if gray_or_bgr.shape[:2] == (n, c1 - c0) else (0, 0)
        sub = cv2.resize(p, (pw * scale, ph * scale), interpolation=cv2.INTER_NEAREST)
        y0, x0 = ys * scale, xs * scale
        out[y0:y0 + sub.shape[0], x0:x0 + sub.shape[1]] = sub[:H - y0, :W - x0]
        return out

    lamp = panel(np.clip(d["lamp_map"], 0, 1) if "lamp_map" in d else None)
    colour = np.zeros((n, c1 - c0, 3), np.float32)
    if "family" in d:
        col = np.clip(d["colour"] * 4.0, 0, 1)
        for k, bgr in enumerate(((0, 0, 255), (0, 200, 255), (80, 255, 0))):
            m = (d["family"] == k) * col
            colour += m[..., None] * np.array(bgr, np.float32)
    hue_panel = panel(np.clip(colour, 0, 255).astype(np.uint8) if "family" in d else None)
    arrow_panel = np.zeros((H, W, 3), np.uint8)
    if "arrow_mask" in d and "lamp_box" in d:
        x0, y0, x1, y1 = d["lamp_box"]
        m = cv2.cvtColor(d["arrow_mask"], cv2.COLOR_GRAY2BGR)
        if "contour" in d:
            cv2.drawContours(m, [d["contour"]], -1, (0, 255, 0), 1)
            box = cv2.boxPoints(d["rect"]).astype(np.int32)
            cv2.polylines(m, [box], True, (255, 0, 255), 1)
        sub = cv2.resize(m, ((x1 - x0) * scale, (y1 - y0) * scale), interpolation=cv2.INTER_NEAREST)
        arrow_panel[y0 * scale:y0 * scale + sub.shape[0], x0 * scale:x0 * scale + sub.shape[1]] = sub
    bars = np.zeros((H, 60, 3), np.uint8)
    seg = r.segments / max(float(r.segments.max()), 1e-6)
    hue = r.hue / max(float(r.hue.max()), 1e-6)
    for k in range(3):
        y = 8 + k * 24
        cv2.rectangle(bars, (2, y), (2 + int(54 * seg[k]), y + 8), STATE_BGR[COLOURS[k]], -1)
        cv2.rectangle(bars, (2, y + 10), (2 + int(54 * hue[k]), y + 16), (200, 200, 200), -1)
    strip = np.hstack([roi, lamp, hue_panel, arrow_panel, bars])
    label = np.zeros((18, strip.shape[1], 3), np.uint8)
    cv2.putText(label, f"{r.state} {r.facing} arrow:{r.arrow}", (2, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                STATE_BGR.get(r.state, (200, 200, 200)), 1, cv2.LINE_AA)
    return np.vstack([strip, label])


def draw_lights(image: np.ndarray, lights: list[dict], readings: list, cfg: TrafficLightsConfig) -> np.ndarray:
    """The frame with each light's box and smoothed state, and below it the decision panel
    of every light (ROI, segments, masks), scaled to a common height."""
    out = image.copy()
    panels = []
    for x in lights:
        b = x.get("box")
        if b is None:
            continue
        colour = STATE_BGR.get(x.get("state", "unknown"), STATE_BGR["unknown"])
        p1 = (int(b["x1"]), int(b["y1"]))
        cv2.rectangle(out, p1, (int(b["x2"]), int(b["y2"])), colour, 1)
        text = f"#{x.get('track_id')} {x.get('state')}" + (" flash" if x.get("flashing") else "")
        cv2.putText(out, text, (p1[0], max(p1[1] - 3, 9)), cv2.FONT_HERSHEY_SIMPLEX, 0.35, colour, 1, cv2.LINE_AA)
        crop = crop_box(image, b)
        if crop is not None and min(crop.shape[:2]) >= 2:
            p = draw_decision(crop, cfg, scale=max(1, int(round(120 / max(crop.shape[:2])))))
            panels.append(cv2.resize(p, (int(p.shape[1] * 140 / p.shape[0]), 140), interpolation=cv2.INTER_NEAREST))
    if not panels:
        return out
    row = np.hstack(panels)
    Wd = out.shape[1]
    if row.shape[1] > Wd:
        row = cv2.resize(row, (Wd, max(1, int(row.shape[0] * Wd / row.shape[1]))), interpolation=cv2.INTER_AREA)
    pad = np.zeros((row.shape[0], Wd, 3), np.uint8)
    pad[:, :row.shape[1]] = row
    return np.vstack([out, pad])
