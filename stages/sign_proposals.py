"""Where signs may be: colour and shape proposals cheap enough for every frame, and the
crops the sign classifier reads (helpers of :mod:`twin.stages.signs`).

Road signs are painted in a few saturated colours that little else in a street scene has
in compact blobs: the red of rings, octagons and triangle borders, the blue of mandatory
discs, the yellow of the priority diamond and of US warning signs; US speed limits are
white plates with writing (:func:`white_plates`). The image is brought to 1/POOL of its
resolution (area average: a thin ring keeps enough of its colour), each colour's mask is
a per-pixel chroma test there (a channel clearly above the other two, relative to its own
level so dim signs pass), and its contours are traced:

- the outer contours of a sign's size and shape (aspect near 1, compact): a red ring's
  outline is the whole ring, so its box is the sign's;
- the same after one erosion, which parts a sign from paint it touches by a narrow
  bridge (a sign below it, a bluish road);
- pairs of pieces one above the other (a stop sign or a no-entry disc that its white
  text or bar cuts in two);
- the holes inside red outlines, grown to the sign (the white inside of a ring or a
  triangle stays a hole when the outline merges with a neighbour).

Convention: images BGR ``uint8 (H, W, 3)``; boxes ``(N, 4)`` float xyxy in image px;
crops ``(N, 3, S, S)`` float32 BGR 0..255 as the classifier takes them.
"""

from __future__ import annotations

import cv2
import numpy as np

from twin.objects import box_iou

POOL = 2  # contours are traced at 1/POOL of the image's resolution


def colour_masks(bgr: np.ndarray, chroma: int = 28, share: float = 0.3) -> dict[str, np.ndarray]:
    """``uint8`` masks (255 = sign paint) of red, blue and yellow: the colour's channels
    exceed the others by ``chroma`` levels and by ``share`` of their own level."""
    if bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
        raise ValueError(f"colour_masks wants a BGR uint8 (H, W, 3) image, got {bgr.shape} {bgr.dtype}")
    b, g, r = cv2.split(bgr)
    lut = np.round(np.arange(256) * share).astype(np.uint8)  # share of a level, as a table: faster than multiply
    out = {}
    for name, hi, lo in (("red", r, cv2.max(g, b)), ("blue", b, cv2.max(g, r)), ("yellow", cv2.min(r, g), b)):
        d = cv2.subtract(hi, lo)  # saturating: 0 where the colour is not ahead
        rel = cv2.LUT(hi, lut)
        out[name] = cv2.bitwise_and(cv2.compare(d, chroma, cv2.CMP_GE), cv2.compare(d, rel, cv2.CMP_GE))
    return out


def outlines(small: np.ndarray, erode: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """From a mask at 1/POOL resolution: outer boxes ``(N, 4)`` and their convex hulls' areas ``(N,)``, and
    the boxes of the holes inside them ``(M, 4)``, in full-resolution px. ``erode``: the
    outer boxes of the mask eroded once (grown back), no holes."""
    if erode:
        small = cv2.erode(small, np.ones((3, 3), np.uint8))
    contours, hier = cv2.findContours(small, cv2.RETR_EXTERNAL if erode else cv2.RETR_CCOMP,
                                      cv2.CHAIN_APPROX_SIMPLE)
    if hier is None:
        return np.zeros((0, 4)), np.zeros(0), np.zeros((0, 4))
    rects = np.array([cv2.boundingRect(c) for c in contours], np.float64).reshape(-1, 4)
    rects[:, 2:] += rects[:, :2]
    inner = hier[0][:, 3] >= 0
    outer = ~inner
    # the hull's area: an outline broken at one point (a triangle's thin tip) still counts whole
    area = np.array([cv2.contourArea(cv2.convexHull(c)) for c, o in zip(contours, outer) if o], np.float64)
    grow = np.array([-1.0, -1.0, 1.0, 1.0]) if erode else 0.0
    return (rects[outer] + grow) * POOL, area * POOL * POOL, rects[inner] * POOL


def sign_like(boxes: np.ndarray, area: np.ndarray, min_px: int, max_px: int, aspect: float = 1.6,
              fill: tuple[float, float] = (0.3, 1.01)) -> np.ndarray:
    """Which boxes could hold one sign: both sides within ``min_px``..``max_px``,
    width/height within ``1/aspect``..``aspect``, and the share of the box inside the
    outline within ``fill`` (a disc 0.79, a triangle 0.5, a thin slanted line little)."""
    w, h = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
    ratio = area / np.maximum(w * h, 1)
    return ((w >= min_px) & (h >= min_px) & (w <= max_px) & (h <= max_px) & (w <= aspect * h) & (h <= aspect * w)
            & (ratio >= fill[0]) & (ratio <= fill[1]))


def joined_pieces(boxes: np.ndarray, area: np.ndarray, min_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Unions of two pieces one above the other that are each most of the union's width:
    the halves of a stop sign or a no-entry disc that the white text or bar cuts apart
    (pieces shorter than half ``min_px`` on both sides are no half of a sign)."""
    big = np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]) >= min_px / 2
    boxes, area = boxes[big], area[big]
    if len(boxes) < 2:
        return np.zeros((0, 4)), np.zeros(0)
    i, j = np.triu_indices(len(boxes), 1)
    a, b = boxes[i], boxes[j]
    u = np.column_stack((np.minimum(a[:, 0], b[:, 0]), np.minimum(a[:, 1], b[:, 1]),
                         np.maximum(a[:, 2], b[:, 2]), np.maximum(a[:, 3], b[:, 3])))
    uw = u[:, 2] - u[:, 0]
    wide = np.minimum(a[:, 2] - a[:, 0], b[:, 2] - b[:, 0]) >= 0.6 * uw
    stacked = np.minimum(a[:, 3], b[:, 3]) <= np.maximum(a[:, 1], b[:, 1]) + 2  # one above the other
    ok = wide & stacked
    return u[ok], (area[i] + area[j])[ok]


def grown(holes: np.ndarray, min_px: int, max_px: int, grow: tuple[float, ...] = (1.25, 1.5)) -> np.ndarray:
    """Hole boxes grown by each factor of ``grow`` to the sign around them: the white inside
    of a red ring (1.25) or of a triangle's border (1.5)."""
    w, h = holes[:, 2] - holes[:, 0], holes[:, 3] - holes[:, 1]
    ok = (np.maximum(w, h) * grow[0] >= min_px) & (np.maximum(w, h) * grow[-1] <= max_px) & (w <= 1.6 * h) & \
        (h <= 1.6 * w)
    c = (holes[ok, :2] + holes[ok, 2:]) / 2
    half = (holes[ok, 2:] - holes[ok, :2]) / 2
    return np.vstack([np.hstack((c - g * half, c + g * half)) for g in grow])


def distinct(boxes: np.ndarray, iou: float = 0.8) -> np.ndarray:
    """The boxes without near-copies (IoU above ``iou`` with a larger one kept)."""
    if len(boxes) < 2:
        return boxes
    boxes = boxes[np.argsort(-(boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]), kind="stable")]
    same = np.triu(box_iou(boxes, boxes) > iou, 1)
    return boxes[~same.any(axis=0)]


def white_plates(small: np.ndarray, min_px: int, max_px: int, level: int = 150, grey: int = 30) -> np.ndarray:
    """Boxes (full-resolution px) of upright white plates with dark writing (the US "SPEED
    LIMIT" plate) in an image at 1/POOL resolution: bright grey-free outlines, 1.0-1.5
    times as tall as wide, filling most of their box, with at least three holes (letters,
    figures) covering 6-65 % of it. Sky and walls are larger or hold no writing; a
    window grid is mostly holes."""
    lo = cv2.min(cv2.min(small[..., 0], small[..., 1]), small[..., 2])
    hi = cv2.max(cv2.max(small[..., 0], small[..., 1]), small[..., 2])
    mask = cv2.bitwise_and(cv2.compare(lo, level, cv2.CMP_GE), cv2.compare(cv2.subtract(hi, lo), grey, cv2.CMP_LE))
    contours, hier = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    if hier is None:
        return np.zeros((0, 4))
    parent = hier[0][:, 3]
    holes_of = np.bincount(parent[parent >= 0], minlength=len(contours))
    hole_area = np.bincount(parent[parent >= 0], minlength=len(contours),
                            weights=[cv2.contourArea(contours[i]) for i in np.flatnonzero(parent >= 0)])
    out = []
    for i in np.flatnonzero((parent < 0) & (holes_of >= 3)):
        x, y, w, h = cv2.boundingRect(contours[i])
        area = cv2.contourArea(contours[i])
        # writing covers a plate in part: a window grid is mostly holes, a blank wall has none
        if min_px <= w * POOL and h * POOL <= max_px and w <= h <= 1.5 * w and area >= 0.7 * w * h and \
                0.06 <= hole_area[i] / max(area, 1.0) <= 0.65:
            out.append((x, y, x + w, y + h))
    return np.array(out, np.float64).reshape(-1, 4) * POOL


#: what found a proposal: sign paint (red, blue, yellow), a white plate with writing, the
#: detector's COCO stop signs; it bounds what the proposal can be (``SignClassifier.allowed``)
PAINT, PLATE, DETECTOR = 0, 1, 2


def propose(bgr: np.ndarray, min_px: int = 12, max_px: int = 300, chroma: int = 10, share: float = 0.25,
            top: int | None = None, limit: int = 160) -> tuple[np.ndarray, np.ndarray]:
    """Candidate sign boxes ``(N, 4)``, at most ``limit`` (the largest kept), from rows
    above ``top`` only (None: the whole image), and what found each (``(N,)``: PAINT or
    PLATE)."""
    if top is not None:
        bgr = bgr[:max(int(top), POOL)]
    small = cv2.resize(bgr, (bgr.shape[1] // POOL, bgr.shape[0] // POOL), interpolation=cv2.INTER_AREA)
    plates = distinct(white_plates(small, min_px, max_px))
    out = []
    for name, m in colour_masks(small, chroma, share).items():
        bx, area, inner = outlines(m)
        jb, ja = joined_pieces(bx, area, min_px)
        eb, ea, _ = outlines(m, erode=True)
        bx, area = np.vstack((bx, jb, eb)), np.concatenate((area, ja, ea))
        bx = bx[sign_like(bx, area, min_px, max_px)]
        if name == "red":
            bx = np.vstack((bx, grown(inner, min_px, max_px)))
        if name == "yellow":  # a priority diamond's yellow is its inner diamond: propose the whole sign too
            c, half = (bx[:, :2] + bx[:, 2:]) / 2, (bx[:, 2:] - bx[:, :2]) / 2
            bx = np.vstack([bx] + [np.hstack((c - half / f, c + half / f)) for f in (0.62, 0.72)])
        out.append(bx)
    paint = distinct(np.vstack(out))
    boxes = np.vstack((paint, plates))
    family = np.concatenate((np.full(len(paint), PAINT), np.full(len(plates), PLATE)))
    if len(boxes) > limit:
        area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
        keep = np.argsort(-area, kind="stable")[:limit]
        boxes, family = boxes[keep], family[keep]
    return boxes, family


def refine(bgr: np.ndarray, box: np.ndarray, chroma: int = 10, share: float = 0.25) -> np.ndarray:
    """A sign's box traced again at full resolution: the box of the largest sign-coloured
    component within it (grown by the pooling's rounding), where that is most of it.
    Proposals are traced at 1/POOL resolution, which at 20 px is a 10 % range step."""
    H, W = bgr.shape[:2]
    m = 2 * POOL
    x1, y1 = max(int(box[0]) - m, 0), max(int(box[1]) - m, 0)
    x2, y2 = min(int(np.ceil(box[2])) + m, W), min(int(np.ceil(box[3])) + m, H)
    if x2 - x1 < 4 or y2 - y1 < 4:
        return box
    masks = colour_masks(bgr[y1:y2, x1:x2], chroma, share)
    paint = cv2.bitwise_or(cv2.bitwise_or(masks["red"], masks["blue"]), masks["yellow"])
    n, _, stats, _ = cv2.connectedComponentsWithStats(paint, connectivity=8)
    if n <= 1:
        return box
    i = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    x, y, w, h = stats[i, :4].astype(np.float64)
    out = np.array([x1 + x, y1 + y, x1 + x + w, y1 + y + h])
    return out if w * h >= 0.6 * (box[2] - box[0]) * (box[3] - box[1]) else box


def crops(bgr: np.ndarray, boxes: np.ndarray, size: int = 32, pad: float = 0.15) -> np.ndarray:
    """Square crops ``(N, 3, size, size)`` float32 around each box: its longer side grown by
    ``pad`` of it on each side, the image's edge pixels repeated where the square leaves it."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    out = np.zeros((len(boxes), 3, size, size), np.float32)
    H, W = bgr.shape[:2]
    for i, (x1, y1, x2, y2) in enumerate(boxes):
        half = max(x2 - x1, y2 - y1) * (0.5 + pad)
        cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
        a, b = int(round(cx - half)), int(round(cx + half))
        c, d = int(round(cy - half)), int(round(cy + half))
        roi = bgr[max(c, 0):min(d, H), max(a, 0):min(b, W)]
        if roi.size == 0:
            continue
        roi = cv2.copyMakeBorder(roi, max(-c, 0), max(d - H, 0), max(-a, 0), max(b - W, 0), cv2.BORDER_REPLICATE)
        out[i] = cv2.resize(roi, (size, size), interpolation=cv2.INTER_AREA).transpose(2, 0, 1)
    return out
