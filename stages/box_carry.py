"""Boxes carried through detector misses by the image: helpers of the detect stage, and
of the lead stage's time to contact from the lead's image growth (no stage).

A box the detector found in the last frames but not in this one is moved by the
Lucas-Kanade tracks of its own corners from the previous image into this one: a
similarity (shift and scale, RANSAC) fitted to the tracks that come back to where they
started. A box is carried only while enough of its corners agree, a few frames at most,
and never onto a box the detector did find, so a missed frame neither drops the object
nor invents one.

Convention: boxes xyxy in image px; images grey uint8 ``(H, W)``.
"""

from __future__ import annotations

import cv2
import numpy as np

from twin.flowfield import tracked_both_ways
from twin.objects import Objects, box_iou
from twin.vocab import ROAD_CLASSES, same_kind


def box_motion(prev: np.ndarray, cur: np.ndarray, box: np.ndarray, max_corners: int = 40, win: int = 15,
               levels: int = 3, fb_max: float = 1.0, min_points: int = 6, min_share: float = 0.6) -> np.ndarray | None:
    """The similarity ``(2, 3)`` (image px of ``prev`` to those of ``cur``) that moves the
    object in ``box (4,)``: fitted (RANSAC) to the Lucas-Kanade tracks of its corners that
    come back to where they started; None where fewer than ``min_points`` tracks (and
    ``min_share`` of the corners) agree. Its scale is the object's image growth, the
    inverse of its range's ratio between the frames.

    Corners come from the box shrunk by a tenth a side (its outline is half background);
    both images are cropped around the box with room for the pyramid's reach, since a
    pyramid of the whole frame per box would cost more than the tracking."""
    H, W = prev.shape[:2]
    x1, y1, x2, y2 = box
    w, h = x2 - x1, y2 - y1
    a, b = int(max(x1 + 0.1 * w, 0)), int(max(y1 + 0.1 * h, 0))
    c, d = int(min(x2 - 0.1 * w, W - 1)) + 1, int(min(y2 - 0.1 * h, H - 1)) + 1
    if c - a < 6 or d - b < 6:
        return None
    p = cv2.goodFeaturesToTrack(prev[b:d, a:c], max_corners, 0.01, 3, blockSize=3)
    if p is None or len(p) < min_points:
        return None
    room = max(0.5 * max(w, h), float(win << levels))
    lo = np.array([max(int(x1 - room), 0), max(int(y1 - room), 0)])
    hi = np.array([min(int(x2 + room) + 1, W), min(int(y2 + room) + 1, H)])
    pa, pb = prev[lo[1]:hi[1], lo[0]:hi[0]], cur[lo[1]:hi[1], lo[0]:hi[0]]
    p0 = (p.reshape(-1, 2) + np.float32([a, b]) - lo.astype(np.float32)).reshape(-1, 1, 2)
    lk = dict(winSize=(win, win), maxLevel=levels,
              criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03))
    p1, ok = tracked_both_ways(pa, pb, p0, lk, fb_max)
    if ok.sum() < min_points:
        return None
    src, dst = p0.reshape(-1, 2)[ok], p1[ok].astype(np.float32)
    M, inliers = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=1.5)
    if M is None or inliers is None or inliers.sum() < max(min_points, min_share * len(p)):
        return None
    M[:, 2] += lo - M[:, :2] @ lo  # crop pixels to image pixels
    return M


def similarity_scale(M: np.ndarray) -> float:
    return float(np.hypot(M[0, 0], M[1, 0]))


def carry_box(prev: np.ndarray, cur: np.ndarray, box: np.ndarray, max_scale: float = 0.25) -> np.ndarray | None:
    """Where the object in ``box (4,)`` of ``prev`` is in ``cur``: the box moved by its
    corners' similarity (:func:`box_motion`), or None where they do not agree or the scale
    changed by more than ``max_scale``."""
    M = box_motion(prev, cur, box)
    if M is None:
        return None
    scale = similarity_scale(M)
    if abs(scale - 1.0) > max_scale:
        return None
    x1, y1, x2, y2 = box
    moved = M[:, :2] @ np.array([(x1 + x2) / 2, (y1 + y2) / 2]) + M[:, 2]
    half = np.array([x2 - x1, y2 - y1]) * scale / 2
    return np.array([moved[0] - half[0], moved[1] - half[1], moved[0] + half[0], moved[1] + half[1]])


def follow(prev_boxes: np.ndarray, prev_cls: list[str], boxes: np.ndarray, cls: list[str],
           min_iou: float = 0.3) -> np.ndarray:
    """``(M,)`` index of the previous box each of this frame's ``boxes`` continues (greedy
    on overlap, best first, same kind), -1 where none."""
    out = np.full(len(boxes), -1)
    if not len(boxes) or not len(prev_boxes):
        return out
    iou = box_iou(boxes, prev_boxes)
    for i, j in zip(*np.unravel_index(np.argsort(-iou, axis=None), iou.shape)):
        if iou[i, j] < min_iou:
            break
        if out[i] < 0 and j not in out and same_kind(cls[i], prev_cls[j]):
            out[i] = j
    return out


def continues(det: Objects, memory: dict | None) -> np.ndarray | None:
    """``(N,)`` bool: the detections that continue a road object of the last frame's
    ``memory`` (:func:`follow`); None without a memory."""
    if not memory:
        return None
    prev = np.asarray(memory["xyxy"], np.float64).reshape(-1, 4)
    return follow(prev, list(memory["cls"]), det.xyxy, det.cls.tolist()) >= 0


def carry(prev: np.ndarray | None, cur: np.ndarray | None, det: Objects, memory: dict | None, frames: int = 3,
          after: int = 2, decay: float = 0.9) -> tuple[Objects, dict]:
    """This frame's detections with the road objects the detector missed carried in
    (field ``carried``: frames since last found), and the memory for the next frame.

    ``memory`` holds the last frame's road objects: ``xyxy``, ``cls``, ``score``, ``hits``
    (frames found in a row, carried ones keeping theirs) and ``carried``. An object is
    carried when it was found ``after`` frames in a row, for ``frames`` frames at most,
    while :func:`carry_box` follows it, most of it stays in the image and no box of this
    frame already covers it. The images may be None where the memory is empty."""
    memory = memory or {}
    mb = np.asarray(memory.get("xyxy", []), np.float64).reshape(-1, 4)
    mcls, mscore = list(memory.get("cls", [])), list(memory.get("score", []))
    mhits, mcarried = list(memory.get("hits", [])), list(memory.get("carried", []))
    road = np.flatnonzero(np.isin(det.cls, ROAD_CLASSES))
    cls = det.cls.tolist()
    prev_of = follow(mb, mcls, det.xyxy[road], [cls[i] for i in road])
    hits = [mhits[j] + 1 if j >= 0 else 1 for j in prev_of]
    new_boxes, new_cls, new_score, new_hits, new_carried = [], [], [], [], []
    for k in sorted(set(range(len(mb))) - set(prev_of.tolist())):
        if mhits[k] < after or mcarried[k] >= frames:
            continue
        box = carry_box(prev, cur, mb[k])
        if box is None:
            continue
        H, W = cur.shape[:2]
        inside = np.clip(box, 0, [W, H, W, H])
        if (inside[2] - inside[0]) * (inside[3] - inside[1]) < 0.6 * (box[2] - box[0]) * (box[3] - box[1]):
            continue  # leaving the image
        if len(det):
            iou = box_iou(box, det.xyxy)[0]
            kin = np.array([same_kind(mcls[k], c) for c in cls])
            if ((iou >= 0.3) & kin).any() or (iou >= 0.5).any():
                continue  # found this frame after all, in a box that moved too much to follow
        new_boxes.append(inside)
        new_cls.append(mcls[k])
        new_score.append(mscore[k] * decay)
        new_hits.append(mhits[k])
        new_carried.append(mcarried[k] + 1)
    carried = [0] * len(det) + new_carried
    n = len(new_boxes)
    out = Objects.create(np.vstack([det.xyxy, np.reshape(new_boxes, (-1, 4))]), [*det.score.tolist(), *new_score],
                         [*cls, *new_cls], carried=carried,
                         **{name: [*col, *([None] * n)] for name, col in det.fields.items() if name != "carried"})
    keep = [*road.tolist(), *range(len(det), len(det) + n)]
    memory = {"xyxy": out.xyxy[keep].round(2).tolist(), "cls": [out.cls[i] for i in keep],
              "score": [float(out.score[i]) for i in keep], "hits": [*hits, *new_hits],
              "carried": [carried[i] for i in keep]}
    return out, memory
