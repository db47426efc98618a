#!/usr/bin/env python3
"""Check the bundled NanoDet-m on KITTI frames: car recall, false positives, speed.

Usage (from the repository root)::

    python3 assets/models/check_nanodet.py ../shared/data/kitti-object/training \\
        [../shared/data/kitti-tracking/training ...] [--thresholds 0.3 0.35 0.4 0.5]
        [--overlap 0.2] [--no-full-frame] [--containment 0.8 | --containment none]

Each data folder is either a KITTI object ``training`` folder (``image_2/*.png``
+ ``label_2/*.txt``) or a KITTI tracking ``training`` folder
(``image_02/SSSS/FFFFFF.png`` + ``label_02/SSSS.txt``; only frames that have an
image are used).

Protocol
    - Ground truth counted: ``Car`` and ``Van`` with box height >= 25 px and
      occlusion <= 1 (KITTI "moderate"-like).
    - Detections: COCO ``car``, ``bus``, ``truck`` with score >= threshold;
      as in the KITTI devkit, detections less than 25 px tall are left out
      (neither hits nor false positives: the protocol does not look at
      objects that small).
    - Greedy matching by descending score at IoU >= 0.5; each counted box is
      matched once (a second detection of it is a false positive).
    - A detection that matches no counted box but overlaps an ignored one
      (Car/Van failing the filters, Truck, Tram, Misc at IoU >= 0.5, or lies
      for >= 50 % of its area inside a DontCare region) is neither a hit nor a
      false positive.
    - Reported: recall, false positives per frame, and milliseconds per frame
      of :meth:`NanoDet.detect` (median, onnxruntime with 2 threads).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from stages.detectors.nanodet import VEHICLE_GROUP, NanoDet, box_iou  # noqa: E402

VEHICLE_IDS = np.array(VEHICLE_GROUP)
MIN_HEIGHT = 25.0
MAX_OCCLUSION = 1
IOU_MATCH = 0.5


def parse_label_fields(fields: list[str]) -> tuple[str, int, np.ndarray]:
    cls = fields[0]
    occ = int(float(fields[2]))
    box = np.array([float(v) for v in fields[4:8]], np.float32)
    return cls, occ, box


def frames_object(root: Path):
    for img in sorted((root / "image_2").glob("*.png")):
        lab = root / "label_2" / f"{img.stem}.txt"
        if lab.is_file():
            rows = [parse_label_fields(l.split()) for l in lab.read_text().splitlines() if l.strip()]
            yield f"{root.parent.name}/{img.stem}", img, rows


def frames_tracking(root: Path):
    for seq_dir in sorted((root / "image_02").iterdir()):
        lab = root / "label_02" / f"{seq_dir.name}.txt"
        if not lab.is_file():
            continue
        per_frame: dict[int, list] = {}
        for line in lab.read_text().splitlines():
            f = line.split()
            if f:
                per_frame.setdefault(int(f[0]), []).append(parse_label_fields(f[2:]))
        for img in sorted(seq_dir.glob("*.png")):
            yield f"tracking/{seq_dir.name}/{img.stem}", img, per_frame.get(int(img.stem), [])


def load_frames(root: Path):
    if (root / "image_2").is_dir() and (root / "label_2").is_dir():
        return list(frames_object(root))
    if (root / "image_02").is_dir() and (root / "label_02").is_dir():
        return list(frames_tracking(root))
    raise SystemExit(f"{root}: neither a KITTI object nor a KITTI tracking training folder")


def split_gt(rows):
    counted, ignored, dontcare = [], [], []
    for cls, occ, box in rows:
        h = box[3] - box[1]
        if cls in ("Car", "Van") and h >= MIN_HEIGHT and occ <= MAX_OCCLUSION:
            counted.append(box)
        elif cls in ("Car", "Van", "Truck", "Tram", "Misc"):
            ignored.append(box)
        elif cls == "DontCare":
            dontcare.append(box)
    as_arr = lambda L: np.array(L, np.float32).reshape(-1, 4)  # noqa: E731
    return as_arr(counted), as_arr(ignored), as_arr(dontcare)


def evaluate(boxes, scores, classes, counted, ignored, dontcare):
    """Returns (hits, false positives) for one frame."""
    sel = np.isin(classes, VEHICLE_IDS) & (boxes[:, 3] - boxes[:, 1] >= MIN_HEIGHT)
    boxes, scores = boxes[sel], scores[sel]
    order = np.argsort(-scores)
    boxes = boxes[order]
    iou_c = box_iou(boxes, counted)
    iou_i = box_iou(boxes, ignored)
    matched = np.zeros(len(counted), bool)
    hits = fps = 0
    for d in range(len(boxes)):
        if len(counted):
            cand = np.where(~matched, iou_c[d], -1.0)
            j = int(np.argmax(cand))
            if cand[j] >= IOU_MATCH:
                matched[j] = True
                hits += 1
                continue
        if len(ignored) and iou_i[d].max() >= IOU_MATCH:
            continue
        if len(dontcare):
            b = boxes[d]
            lt = np.maximum(b[:2], dontcare[:, :2])
            rb = np.minimum(b[2:], dontcare[:, 2:])
            inter = np.prod(np.clip(rb - lt, 0, None), axis=1)
            area = max(float(np.prod(b[2:] - b[:2])), 1e-6)
            if (inter / area).max() >= 0.5:
                continue
        fps += 1
    return hits, fps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="+", type=Path, help="KITTI object/tracking training folder(s)")
    ap.add_argument("--thresholds", nargs="+", type=float, default=[0.3, 0.35, 0.4, 0.45, 0.5])
    ap.add_argument("--iou", type=float, default=0.5, help="NMS IoU")
    ap.add_argument("--overlap", type=float, default=0.3, help="minimum tile overlap")
    ap.add_argument("--aspect", type=float, default=1.0, help="tile width over height on wide frames")
    ap.add_argument("--no-full-frame", action="store_true", help="no squashed whole-frame pass")
    ap.add_argument("--containment", default="0.8",
                    help="cross-tile containment threshold, or 'none'")
    ap.add_argument("--per-class-nms", action="store_true",
                    help="plain per-class NMS (do not merge car/bus/truck)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--per-frame", action="store_true", help="print per-frame counts")
    args = ap.parse_args()

    containment = None if args.containment.lower() == "none" else float(args.containment)
    det = NanoDet(threads=args.threads, tile_overlap=args.overlap, tile_aspect=args.aspect,
                  full_frame=not args.no_full_frame, containment=containment,
                  class_groups=() if args.per_class_nms else (VEHICLE_IDS.tolist(),))
    frames = [f for root in args.data for f in load_frames(root)]
    if not frames:
        raise SystemExit("no frames found")
    images = [cv2.imread(str(p)) for _, p, _ in frames]
    gts = [split_gt(rows) for _, _, rows in frames]
    n_gt = sum(len(g[0]) for g in gts)

    det.detect(images[0], args.thresholds[0], args.iou)  # warm-up
    h, w = images[0].shape[:2]
    print(f"{len(frames)} frames, {n_gt} counted cars; regions per {w}x{h} frame: "
          f"{det.regions(w, h)}")
    print(f"settings: overlap {args.overlap}, full_frame {not args.no_full_frame}, "
          f"containment {containment}, nms iou {args.iou}, "
          f"{'per-class' if args.per_class_nms else 'car/bus/truck merged'} NMS")
    print(f"{'thr':>5} {'recall':>12} {'FP/frame':>9} {'ms/frame':>9}")
    for thr in args.thresholds:
        hits = fps = 0
        times = []
        for (name, _, _), img, gt in zip(frames, images, gts):
            t0 = time.perf_counter()
            boxes, scores, classes = det.detect(img, thr, args.iou)
            times.append((time.perf_counter() - t0) * 1000)
            h_, f_ = evaluate(boxes, scores, classes, *gt)
            hits += h_
            fps += f_
            if args.per_frame:
                print(f"   {name}: {h_}/{len(gt[0])} hits, {f_} FP")
        recall = hits / max(n_gt, 1)
        print(f"{thr:5.2f} {hits:3d}/{n_gt:<3d} {recall:5.3f} {fps / len(frames):9.2f} "
              f"{float(np.median(times)):9.1f}")


if __name__ == "__main__":
    main()
