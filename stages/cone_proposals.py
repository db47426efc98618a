"""Traffic cones from their paint: orange-red blobs, narrowing upwards, standing on the road.

No bundled network knows cones (COCO has none), so the detect stage finds them by the
paint every cone shares (:func:`find_cones`):

1. **paint** (:func:`paint`): pixels whose CIELAB chroma (``hypot(a, b)``) is at least
   ``min_chroma`` at a hue angle of 15-65 deg (orange to red-orange: grass, sky and grey
   road lie elsewhere; the hazy orange of a distant cone keeps its hue while its chroma
   falls), and not dark;
2. **parts** joined: the white retro-reflective band splits a cone's paint into a top and a
   bottom part; parts stacked in one column, the gap under a part's height, are one cone.
   Seen along a row, cones overlap and their paint merges: a wide blob that is no cone is
   split at its tips (:func:`split_row`);
3. **shape**: taller than wide (1.1-4.5), the top quarter's painted width at most 0.85 of
   the bottom quarter's (a cone narrows, a vest or a sign does not), a fill of 0.25-0.85
   of its box;
4. **alone**: a cone is a blob of paint on something else. The ring around its box (a
   box width either side, half its height above, a quarter below) holds at most
   ``max_ring`` (0.08) of paint other than that of blobs of a cone's shape (its neighbours
   in a row of cones), and the paint's median colour (a, b) differs from the
   ring's by a chroma of 10 or more; so brick paving, brown walls, tree trunks and flower
   beds, which have the hue in patches of every size, are refused. A blob cut by the image
   border shows no whole shape and is refused too;
5. **place** (with a camera): its bottom edge on the ground plane gives its range, at which
   its height must be a cone's (0.25-1.2 m).

Orange paint on a found object (a worker's high-visibility vest, a vehicle's amber lamp) is
not a cone: the detect stage drops proposals half inside any detected or carried box.
Convention: boxes ``x1, y1, x2, y2`` px of the image given.
"""

from __future__ import annotations

import cv2
import numpy as np

from twin.geometry import Camera

_A, _B = np.meshgrid(np.arange(256) - 128.0, np.arange(256) - 128.0, indexing="ij")
_CHROMA = np.hypot(_A, _B).ravel()  # index: a << 8 | b (OpenCV's 8-bit a, b)
_HUE = np.degrees(np.arctan2(_B, _A)).ravel()


def paint(lab: np.ndarray, min_chroma: float = 10.0, min_light: int = 50) -> np.ndarray:
    """``(H, W)`` uint8 mask (1 = cone paint) of an image in OpenCV's 8-bit CIELAB: a table
    over (a, b), so the cost is one lookup a pixel."""
    table = ((_CHROMA >= min_chroma) & (_HUE >= 15) & (_HUE <= 65)).astype(np.uint8)
    return table[(lab[..., 1].astype(np.uint16) << 8) | lab[..., 2]] & (lab[..., 0] >= min_light)


def join_parts(parts: np.ndarray) -> list[list[int]]:
    """Indices of ``parts`` ``(N, 4)`` (x, y, w, h) grouped into cones: a part below
    another, its centre within 0.35 of the wider's width and the gap under the upper
    one's height, belongs to the same cone."""
    order = np.argsort(parts[:, 1], kind="stable")
    groups: list[list[int]] = []
    boxes: list[list[float]] = []  # x1 y1 x2 y2 of each group so far
    for i in order:
        x, y, w, h = parts[i]
        for k, (x1, y1, x2, y2) in enumerate(boxes):
            if abs((x1 + x2) / 2 - (x + w / 2)) <= 0.35 * max(x2 - x1, w) and 0 <= y - y2 <= y2 - y1:
                groups[k].append(int(i))
                boxes[k] = [min(x1, x), y1, max(x2, x + w), max(y2, y + h)]
                break
        else:
            groups.append([int(i)])
            boxes.append([x, y, x + w, y + h])
    return groups


def cone_shape(mask: np.ndarray) -> tuple[bool, float]:
    """Whether a box's paint ``mask`` ``(h, w)`` has a cone's shape, and a score in [0, 1]
    (how clearly it narrows)."""
    h, w = mask.shape
    if h < 2 or not 1.1 <= h / max(w, 1) <= 4.5:
        return False, 0.0
    fill = float(mask.mean())
    rows = mask.sum(axis=1).astype(np.float64)
    k = max(h // 4, 1)
    top, bottom = rows[:k].mean(), rows[-k:].mean()
    if bottom <= 0 or not 0.25 <= fill <= 0.85:
        return False, 0.0
    taper = top / bottom
    return taper <= 0.85, float(np.clip(1.0 - taper, 0.0, 1.0))


def horizon_row(camera: Camera) -> float:
    """Image row of the ground's vanishing line straight ahead of the camera (its optical
    axis made level), for a camera looking any way off the ego (a rear camera's too)."""
    axis = camera.R[:, 2].copy()
    axis[2] = 0.0
    if not np.hypot(*axis[:2]) > 1e-9:
        return 0.0  # looking straight down: the whole image is ground
    d = camera.R.T @ (axis / np.hypot(*axis[:2]))
    return float(camera.intrinsics.fy * d[1] / d[2] + camera.intrinsics.cy)


def split_row(mask: np.ndarray, min_height: float) -> list[tuple[int, int, int, int]]:
    """Boxes ``(x1, y1, x2, y2)`` in ``mask`` ``(h, w)`` of the cones of a row whose paint
    merged into one blob (seen along the row, each cone overlaps the next): each cone's tip
    is the highest paint of its columns; from the highest tip down, a cone spans its tip's
    column to the paint's bottom there and 0.3 of that height either side, and the next tip
    is sought outside it. A tip counts where the paint's top falls by a quarter of its
    height between it and a neighbouring tip (a wall's uneven top edge has no such dips)."""
    cols = mask.any(axis=0)
    top = np.where(cols, mask.argmax(axis=0), mask.shape[0])
    bottom = np.where(cols, mask.shape[0] - mask[::-1].argmax(axis=0), 0)
    free = cols.copy()
    tips = []
    while free.any():
        c = int(np.argmin(np.where(free, top, mask.shape[0] + 1)))
        end = c
        while end + 1 < len(top) and free[end + 1] and top[end + 1] == top[c]:
            end += 1
        c = (c + end) // 2  # the middle of a flat tip
        h = int(bottom[c] - top[c])
        half = max(int(round(0.3 * h)), 1)
        free[max(c - half, 0):c + half + 1] = False
        if h >= min_height:
            tips.append((c, h, half))
    tips.sort()
    out = []
    for k, (c, h, half) in enumerate(tips):
        # a tip, not a bump on a wall: the paint's top falls by a quarter of the height
        # between it and a neighbouring tip
        valleys = [top[min(c, c2):max(c, c2) + 1].max() - max(top[c], top[c2]) for c2, _, _ in
                   (tips[j] for j in (k - 1, k + 1) if 0 <= j < len(tips))]
        if valleys and max(valleys) >= 0.25 * h:
            out.append((max(c - half, 0), int(top[c]), min(c + half + 1, mask.shape[1]), int(bottom[c])))
    return out


def stands_alone(lab: np.ndarray, mask: np.ndarray, box: np.ndarray, max_ring: float = 0.08,
                 min_contrast: float = 10.0, paint_in: np.ndarray | None = None) -> bool:
    """Whether the paint in ``box`` (x1 y1 x2 y2 px) is a blob alone: little paint of
    ``mask`` in the ring around it, and the blob's colour (its paint in ``paint_in``,
    default ``mask``) apart from the ring's (``lab``: the image in OpenCV's 8-bit CIELAB)."""
    x1, y1, x2, y2 = (int(round(v)) for v in box)
    w, h = x2 - x1, y2 - y1
    H, W = mask.shape
    if x1 <= 1 or y1 <= 1 or x2 >= W - 2 or y2 >= H - 2:
        return False
    X1, Y1, X2, Y2 = max(x1 - w, 0), max(y1 - h // 2, 0), min(x2 + w, W), min(y2 + h // 4, H)
    ring = np.ones((Y2 - Y1, X2 - X1), bool)
    ring[y1 - Y1:y2 - Y1, x1 - X1:x2 - X1] = False
    if not ring.any() or mask[Y1:Y2, X1:X2][ring].mean() > max_ring:
        return False
    inside = (mask if paint_in is None else paint_in)[y1:y2, x1:x2].astype(bool)
    ab_in = np.median(lab[y1:y2, x1:x2, 1:][inside].astype(np.float64), axis=0)
    ab_ring = np.median(lab[Y1:Y2, X1:X2, 1:][ring].astype(np.float64), axis=0)
    return bool(np.hypot(*(ab_in - ab_ring)) >= min_contrast)


def find_cones(image_bgr: np.ndarray, camera: Camera | None = None, min_height: float = 10.0,
               min_chroma: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """``(boxes (N, 4), scores (N,))`` of the traffic cones in one BGR image, at least
    ``min_height`` px tall; with ``camera``, only those below the horizon whose height at
    their ground range is a cone's."""
    top = 0
    if camera is not None:  # a cone stands on the road: only rows from just above the horizon
        top = int(np.clip(horizon_row(camera) - 2 * min_height, 0, image_bgr.shape[0] - 1))
    lab = cv2.cvtColor(image_bgr[top:], cv2.COLOR_BGR2LAB)
    mask = cv2.morphologyEx(paint(lab, min_chroma), cv2.MORPH_OPEN, np.ones((2, 2), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    keep = np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] >= 8) + 1
    if not len(keep):
        return np.zeros((0, 4)), np.zeros(0)
    parts = stats[keep, :4].astype(np.float64)
    shaped, ids = [], []  # blobs of a cone's shape, and their components
    for g in join_parts(parts):
        x1, y1 = parts[g, 0].min(), parts[g, 1].min()
        x2, y2 = (parts[g, 0] + parts[g, 2]).max(), (parts[g, 1] + parts[g, 3]).max()
        if y2 - y1 < min_height:
            continue
        blob = np.isin(labels[int(y1):int(y2), int(x1):int(x2)], keep[g])
        ok, score = cone_shape(blob)
        if ok:
            shaped.append((np.array([x1, y1, x2, y2]), 0.5 + 0.5 * score))
            ids.extend(keep[g])
            continue
        for a, b, c, d in split_row(blob, min_height) if blob.shape[1] >= 0.6 * blob.shape[0] else ():
            ok, score = cone_shape(blob[b:d, a:c])
            if ok:
                shaped.append((np.array([x1 + a, y1 + b, x1 + c, y1 + d], np.float64), 0.5 + 0.5 * score))
                ids.extend(keep[g])
    # a row of cones: a neighbour in the ring is no paint around this one
    lone = mask & ~np.isin(labels, ids) if shaped else mask
    alone = [(b, sc) for b, sc in shaped if stands_alone(lab, lone, b, paint_in=mask)]
    boxes, scores = [b for b, _ in alone], [sc for _, sc in alone]
    boxes, scores = np.array(boxes, np.float64).reshape(-1, 4) + [0, top, 0, top], np.array(scores, np.float64)
    if camera is not None and len(boxes):
        foot = np.column_stack(((boxes[:, 0] + boxes[:, 2]) / 2, boxes[:, 3]))
        ground, valid = camera.pixel_to_ground(foot)
        cam = camera.ego_to_cam(np.where(valid[:, None], ground, 0.0))
        height = (boxes[:, 3] - boxes[:, 1]) * cam[:, 2] / camera.intrinsics.fy
        ok = valid & (height >= 0.25) & (height <= 1.2)
        boxes, scores = boxes[ok], scores[ok]
    return boxes, scores
