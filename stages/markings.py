"""Road-surface markings: stop lines, crosswalks and lane arrows, found in a bird's-eye view.

The image is warped onto the road plane (the measured one where the ego stage publishes
it), so paint has its metric size wherever it lies: a stop line is a bar across the road,
0.3-0.6 m deep and metres wide; a crosswalk is bars 0.5 m wide along the road with gaps of
the same; an arrow is a blob a few metres long and under two wide, whose shape is matched
against the arrows of :mod:`twin.marking_shapes`. Paint is what stands out brighter than the
road around it; the image inside vehicles' and people's boxes is not road and is left out.

Only paint on the road the lane lines found bound counts (a kerb, a verge or a parking
lot is not the road).

Convention: the view's rows run from ``far`` (top) to ``near`` m ahead, its columns from
``half_width`` m left to as far right, ``resolution`` m a cell; results in the ego frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from twin import marking_shapes as marks
from twin.geometry import Camera
from twin.stage import Context, Stage, StageConfig, option


@dataclass
class MarkingsConfig(StageConfig):
    near: float = option(4.0, gt=0)  # m ahead where the view starts
    far: float = option(30.0, gt=0)  # m ahead where it ends: farther, a stop line is under a pixel deep
    half_width: float = option(10.0, gt=0)  # m to each side
    resolution: float = option(0.05, gt=0)  # m per cell
    contrast: float = option(25.0, gt=0)  # grey levels paint lies above the road around it
    background: float = option(1.5, gt=0)  # m, side of the window the road's brightness is taken over
    bar_min: float = option(2.0, gt=0)  # m, the shortest run across the road that is a stop line
    bar_depth_min: float = option(0.15, gt=0)  # m, how deep a stop line may look ...
    bar_depth_max: float = option(1.2, gt=0)  # ... (the far ones smear along the road)
    stripes_min: int = option(3, 2)  # bars in a row that make a crosswalk ...
    stripe_regularity: float = option(0.2, gt=0)  # ... the spread of their pitch, of its mean, at most
    crosswalk_depth: float = option(1.0, gt=0)  # m along the road a crosswalk's bars must reach
    arrow_fit: float = option(0.5, 0, 1)  # the least overlap (IoU) of a blob with an arrow's shape


class Markings(Stage):
    """Road-surface markings (stop lines, crosswalks, lane arrows) from a bird's-eye view of the road."""

    name = "markings"
    Config = MarkingsConfig
    uses = ("ground", "objects.box", "lanes")
    provides = ("markings",)

    def __init__(self, config: MarkingsConfig | None = None) -> None:
        super().__init__(config)
        c = self.config
        self.templates = {a: marks.raster(marks.arrow_shape(a), c.resolution) for a in marks.ARROWS}

    def process(self, ctx: Context) -> dict:
        c = self.config
        ground = ctx.product("ground")
        cam = ground.camera if ground is not None else ctx.calib.camera
        gray = cv2.cvtColor(ctx.frame.image, cv2.COLOR_BGR2GRAY) if ctx.frame.image.ndim == 3 else ctx.frame.image
        boxes = ctx.objects.xyxy if len(ctx.objects) else np.zeros((0, 4))
        view, valid = bird_view(gray, cam, boxes, c)
        paint = paint_mask(view, valid, c)
        found = find_markings(paint, c, self.templates, view, valid)
        lanes = ctx.get("lanes") or []
        heading = road_heading(lanes)
        found = [m for m in found if on_road(lanes, m["x"], m["y"])]
        rows = []
        for m in found:
            row = {k: v for k, v in m.items() if k not in ("x", "y")}
            rows.append(row | {"position": [round(m["x"], 3), round(m["y"], 3), 0.0],
                               "heading": round(heading(m["x"]), 4)})
        ctx.debug("markings", lambda: draw_view(view, paint, found, c))
        return {"markings": rows}


def bird_view(gray: np.ndarray, cam: Camera, boxes: np.ndarray, c: MarkingsConfig) -> tuple[np.ndarray, np.ndarray]:
    """The road ahead seen from above (float32 grey) and where it shows road: inside the
    image, below the horizon, outside every object's box."""
    rows = int(round((c.far - c.near) / c.resolution))
    cols = int(round(2 * c.half_width / c.resolution))
    # view cell (col j, row i) -> ego ground point: x = far - i·res, y = half_width - j·res
    A = np.array([[0.0, -c.resolution, c.far], [-c.resolution, 0.0, c.half_width], [0.0, 0.0, 1.0]])
    M = cam.ground_homography() @ A
    view = cv2.warpPerspective(gray, M, (cols, rows), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(np.float32)
    road = np.full(gray.shape[:2], 255, np.uint8)
    for x1, y1, x2, y2 in np.round(boxes).astype(int):
        road[max(y1, 0):max(y2 + 1, 0), max(x1, 0):max(x2 + 1, 0)] = 0
    valid = cv2.warpPerspective(road, M, (cols, rows), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
    return view, valid


def paint_mask(view: np.ndarray, valid: np.ndarray, c: MarkingsConfig) -> np.ndarray:
    """Cells brighter than the road around them by ``contrast`` (the road's brightness is
    the mean over a ``background`` m window of the valid cells, so a mask edge does not
    darken it)."""
    k = max(int(round(c.background / c.resolution)) | 1, 3)
    w = valid.astype(np.float32)
    mean = cv2.blur(view * w, (k, k)) / np.maximum(cv2.blur(w, (k, k)), 1e-3)
    return valid & (view - mean > c.contrast)


def runs(mask: np.ndarray) -> np.ndarray:
    """Every True run of a 2D mask's rows: ``(K, 3)`` of row, first column, end column
    (exclusive), in row-major order."""
    d = np.diff(np.pad(mask, ((0, 0), (1, 1))).astype(np.int8), axis=1)
    i, a = np.nonzero(d == 1)
    _, b = np.nonzero(d == -1)  # the same rows, in the same order
    return np.column_stack((i, a, b))


def _groups(rows: list[tuple[int, float, float]], gap: int) -> list[list[tuple[int, float, float]]]:
    """Rows ``(i, lo, hi)`` grouped where they follow each other within ``gap`` rows and overlap across."""
    out: list[list] = []
    for r in sorted(rows):
        for g in out:
            i, lo, hi = g[-1]
            if r[0] - i <= gap and r[1] < hi and r[2] > lo:
                g.append(r)
                break
        else:
            out.append([r])
    return out


def find_markings(paint: np.ndarray, c: MarkingsConfig, templates: dict, view: np.ndarray | None = None,
                  valid: np.ndarray | None = None) -> list[dict]:
    """Stop lines, crosswalks and arrows in a paint mask of the bird's-eye view; each a
    row of the scene's ``markings`` with its anchor as ``x``, ``y`` (ego frame, m). With
    the ``view`` and where it is ``valid``, a stop line must be brighter than the road
    on both sides of it along the road."""
    res = c.resolution
    stripe_lo, stripe_hi = 0.3 / res, 0.8 / res  # a crosswalk's bar, and its gap, in cells
    r = runs(paint)
    width = r[:, 2] - r[:, 1]
    bars = [tuple(int(v) for v in x) for x in r[width >= c.bar_min / res]]
    # a crosswalk's row: bars of a bar's width in a row, with gaps of a bar's width between them
    bar = (width >= stripe_lo) & (width <= stripe_hi)
    gap = np.r_[r[1:, 1] - r[:-1, 2], -1]
    pair = bar & np.r_[bar[1:], False] & np.r_[r[1:, 0] == r[:-1, 0], False] & \
        (gap >= stripe_lo * 0.6) & (gap <= stripe_hi * 1.4)
    stripes = []
    for a, b in _stretches(pair):  # runs a..b of paired bars: b - a + 2 bars
        period = np.diff(r[a:b + 2, 1])
        # painted at one pitch: a guard rail's or a kerb's streaks are no crosswalk
        if b - a + 1 >= c.stripes_min - 1 and period.std() <= c.stripe_regularity * period.mean():
            stripes.append((int(r[a, 0]), int(r[a, 1]), int(r[b + 1, 2])))
    out = []
    taken = np.zeros(paint.shape[0], bool)
    walks: list[list[float]] = []  # rows i0, i1 and columns lo, hi of each crosswalk
    for g in _groups(stripes, gap=int(0.5 / res)):
        i0, i1 = g[0][0], g[-1][0]
        if (i1 - i0 + 1) * res >= c.crosswalk_depth:
            _join(walks, [i0, i1, np.median([r[1] for r in g]), np.median([r[2] for r in g])])
    for i0, i1, lo, hi in walks:
        out.append(_row("crosswalk", (i0 + i1 + 1) / 2, (lo + hi) / 2, (i1 - i0 + 1) * res, (hi - lo) * res, c))
        taken[int(i0):int(i1) + 1] = True
    lines: list[list[int]] = []  # rows i0, i1 and columns lo, hi of each stop line
    for g in _groups([b for b in bars if not taken[b[0]]], gap=2):
        i0, i1 = g[0][0], g[-1][0]
        lo, hi = min(r[1] for r in g), max(r[2] for r in g)
        if not c.bar_depth_min <= (i1 - i0 + 1) * res <= c.bar_depth_max or \
                (view is not None and not _bar_stands_out(view, valid, i0, i1, lo, hi, c)):
            continue
        _join(lines, [i0, i1, lo, hi])
    for i0, i1, lo, hi in lines:
        out.append(_row("stop_line", (i0 + i1 + 1) / 2, (lo + hi) / 2, (i1 - i0 + 1) * res, (hi - lo) * res, c))
        taken[i0:i1 + 1] = True
    out += find_arrows(paint & ~taken[:, None], c, templates)
    return out


def _join(found: list[list], item: list) -> None:
    """Add ``[i0, i1, lo, hi]`` to ``found``, or widen the one whose rows it shares: the
    same marking across the road, parted by a vehicle standing on it."""
    same = next((f for f in found if item[0] <= f[1] and item[1] >= f[0]), None)
    if same is None:
        found.append(item)
    else:
        same[:] = [min(same[0], item[0]), max(same[1], item[1]), min(same[2], item[2]), max(same[3], item[3])]


def _bar_stands_out(view: np.ndarray, valid: np.ndarray, i0: int, i1: int, lo: int, hi: int,
                    c: MarkingsConfig, side: float = 0.5) -> bool:
    """Whether rows ``i0..i1`` over columns ``lo..hi`` are brighter by half the paint
    contrast than the valid road ``side`` m before and after them: paint is, the bright
    edge of a surface beside a dark one (a sidewalk along a car's body) is not."""
    k = max(int(round(side / c.resolution)), 1)
    bar = view[i0:i1 + 1, lo:hi][valid[i0:i1 + 1, lo:hi]]
    for a, b in ((max(i0 - k, 0), i0), (i1 + 1, min(i1 + 1 + k, view.shape[0]))):
        road = view[a:b, lo:hi][valid[a:b, lo:hi]]
        if not len(road) or not len(bar) or bar.mean() - road.mean() < c.contrast / 2:
            return False
    return True


def _stretches(ok: np.ndarray) -> np.ndarray:
    """First and last index ``(K, 2)`` of each stretch of consecutive True values."""
    r = runs(ok[None, :])
    return np.column_stack((r[:, 1], r[:, 2] - 1))


def _row(kind: str, i: float, j: float, length: float, width: float, c: MarkingsConfig, arrow: str = "none",
         score: float = 1.0) -> dict:
    return {"kind": kind, "arrow": arrow, "x": float(c.far - i * c.resolution), "y": float(c.half_width - j * c.resolution),
            "length": round(max(length, c.resolution), 3), "width": round(max(width, c.resolution), 3),
            "score": round(float(score), 3)}


def find_arrows(paint: np.ndarray, c: MarkingsConfig, templates: dict) -> list[dict]:
    """Blobs of an arrow's size, each called the arrow whose shape it overlaps most."""
    res = c.resolution
    n, labels, stats, _ = cv2.connectedComponentsWithStats(paint.astype(np.uint8), connectivity=8)
    out = []
    for k in range(1, n):
        x0, y0, w, h, area = stats[k]
        if not (2.0 <= h * res <= 7.0 and 0.55 <= w * res <= 2.0):  # an arrow head is 0.8 m wide
            continue
        blob = labels[y0:y0 + h, x0:x0 + w] == k
        across = np.count_nonzero(blob, axis=1)
        if across.max() < 2 * np.median(across):
            continue  # no head: a bar of constant width (a crosswalk's, seen far off)
        best, fit = None, 0.0
        for name, (mask, u0, v0) in templates.items():
            score = _overlap(blob, mask)
            if score > fit:
                best, fit = (name, u0, v0, mask.shape), score
        if best is None or fit < c.arrow_fit:
            continue
        name, u0, v0, (tu, tv) = best
        # the template's anchor (u = 0, v = 0) placed where its extent meets the blob's
        i_mid, j_mid = y0 + h / 2, x0 + w / 2
        i_anchor = i_mid + (u0 + tu * res / 2) / res  # rows grow as u falls
        j_anchor = j_mid + (v0 + tv * res / 2) / res  # columns grow as v falls
        out.append(_row("arrow", i_anchor, j_anchor, h * res, w * res, c, arrow=name, score=fit))
    return out


def _overlap(blob: np.ndarray, mask: np.ndarray) -> float:
    """IoU of a blob (view rows: u falling, columns: v falling) and a shape's mask (rows: u
    rising, columns: v rising), their extents centred on each other."""
    shape = mask[::-1, ::-1] > 0.5
    H, W = max(blob.shape[0], shape.shape[0]), max(blob.shape[1], shape.shape[1])

    def centred(a: np.ndarray) -> np.ndarray:
        out = np.zeros((H, W), bool)
        i, j = (H - a.shape[0]) // 2, (W - a.shape[1]) // 2
        out[i:i + a.shape[0], j:j + a.shape[1]] = a
        return out

    a, b = centred(blob), centred(shape)
    union = np.count_nonzero(a | b)
    return np.count_nonzero(a & b) / union if union else 0.0


def on_road(lanes: list[dict], x: float, y: float, margin: float = 0.75, lane_width: float = 3.5) -> bool:
    """Whether ``(x, y)`` lies on the road the lane lines found bound: between the
    outermost ones (within ``margin`` m), or in the lane beyond an outermost line that is
    dashed (a dashed line parts two lanes; the lane stage may not report the next line).
    Paint beyond is a kerb's, a verge's or a parking lot's. True with under two lines."""
    lines = [(cf[0] + cf[1] * x + cf[2] * x * x, ln.get("style")) for ln in lanes if (cf := ln.get("coeffs"))]
    if len(lines) < 2:
        return True
    (lo, lo_style), (hi, hi_style) = min(lines), max(lines)
    lo -= margin + (lane_width if lo_style == "dashed" else 0.0)
    hi += margin + (lane_width if hi_style == "dashed" else 0.0)
    return lo <= y <= hi


def road_heading(lanes: list[dict]):
    """The road's heading (rad) at ``x`` m ahead from the ego lane's lines' polynomials
    (``y = c0 + c1·x + c2·x²``); 0 (along the ego) without them."""
    coeffs = [ln["coeffs"] for ln in lanes if ln.get("coeffs") and ln.get("side") in ("ego_left", "ego_right")]
    if not coeffs:
        return lambda x: 0.0
    c1, c2 = np.mean([cf[1] for cf in coeffs]), np.mean([cf[2] for cf in coeffs])
    return lambda x: float(math.atan(c1 + 2 * c2 * x))


def draw_view(view: np.ndarray, paint: np.ndarray, found: list[dict], c: MarkingsConfig) -> np.ndarray:
    """The bird's-eye view with its paint in green and what was found outlined."""
    img = cv2.cvtColor(np.clip(view, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)
    img[paint] = (0.5 * img[paint] + (0, 127, 0)).astype(np.uint8)
    for m in found:
        i = (c.far - m["x"]) / c.resolution
        j = (c.half_width - m["y"]) / c.resolution
        hl, hw = m["length"] / c.resolution / 2, m["width"] / c.resolution / 2
        cv2.rectangle(img, (int(j - hw), int(i - hl)), (int(j + hw), int(i + hl)), (0, 0, 255), 1)
        cv2.putText(img, m["arrow"] if m["kind"] == "arrow" else m["kind"], (int(j - hw), int(i - hl) - 2),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 255), 1)
    return img
