"""``twin eval objects``: detection and ground-plane range on the KITTI object layout.

Protocol of the ``recall``/``precision``/``fp_per_frame`` keys: cars are KITTI ``Car`` and
``Van`` with box height >= 25 px and occlusion <= 1; other cars and ``DontCare`` regions
are ignored (a detection matching them, or lying mostly inside a DontCare box, is no false
positive), and so is a detection lower than 25 px that matches no car (KITTI's devkit
ignores detections below the height its labels need). Vehicle detections (car, truck, bus) match cars greedily by score at IoU >= 0.5.

Per class (``car_*``, ``person_*``, ``cyclist_*``: recall, precision, fp_per_frame,
range_err_median), as KITTI counts them: ``car`` is KITTI ``Car`` (``Van``, ``Truck``,
``Tram``, ``Misc`` ignored) against vehicle detections; ``person`` is ``Pedestrian``
(``Person_sitting`` and ``Cyclist`` ignored: a rider is a person to the detector) against
person detections, IoU >= 0.5; ``cyclist`` is ``Cyclist`` against bicycle detections
with a person riding them, joined into one box (KITTI's holds both), IoU >= 0.5. Labels of every class need height >= 25
px and occlusion <= 1. Range error: |r - r_gt| / r_gt of the
ground range ``hypot(X, Z)`` of the lifted box's bottom centre in the camera frame
against the label ``location``, for matched cars within 40 m that are truncated by at most
``--max-truncation`` (0.3, KITTI's "moderate" level: the image border hides the edges the
geometry needs); ``*_incl_truncated`` keys report all matched cars.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from twin.objects import box_iou, boxes_of
from twin.vocab import VEHICLES

HELP = "car recall/precision and lifted range error on the KITTI object layout"
RANGE_BINS = ((0.0, 20.0), (20.0, 40.0))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data_dir", help="KITTI object folder with image_2/, label_2/, calib/ (e.g. .../training)")
    p.add_argument("--boxes", default="detector", help="'gt' replays the label boxes (range error only "
                                                      "is meaningful), or a JSONL file; default: the detector")
    p.add_argument("--detector", help="YOLO ONNX model instead of the bundled NanoDet")
    p.add_argument("--score", type=float, default=None, help="detector score threshold")
    p.add_argument("--max-truncation", type=float, default=0.3,
                   help="KITTI truncation above which a car leaves the range error (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


#: per class: the detections' classes, the KITTI kinds that count, the kinds ignored
CLASSES: dict[str, tuple[frozenset, tuple[str, ...], tuple[str, ...]]] = {
    "car": (VEHICLES, ("Car",), ("Van", "Truck", "Tram", "Misc")),
    "person": (frozenset({"person"}), ("Pedestrian",), ("Person_sitting", "Cyclist")),
    "cyclist": (frozenset({"cyclist"}), ("Cyclist",), ()),
}


def with_cyclists(objs: list[dict]) -> list[dict]:
    """The detections and, for each bicycle with a person riding it, a ``cyclist`` whose
    box is the union of the two (the person overlapping the bicycle most, standing no
    lower than it); a bicycle with nobody on it is parked, which KITTI's Cyclist is not."""
    people = [o for o in objs if o["cls"] == "person" and o.get("box")]
    pb = boxes_of(people)
    out = list(objs)
    for o in objs:
        if o["cls"] != "bicycle" or not o.get("box"):
            continue
        b = boxes_of([o])[0]
        if len(pb):
            w = np.clip(np.minimum(b[2], pb[:, 2]) - np.maximum(b[0], pb[:, 0]), 0, None)
            h = np.clip(np.minimum(b[3], pb[:, 3]) - np.maximum(b[1], pb[:, 1]), 0, None)
            share = w * h / np.maximum((pb[:, 2] - pb[:, 0]) * (pb[:, 3] - pb[:, 1]), 1e-9)
            k = int(np.argmax(share))
            if share[k] >= 0.2 and pb[k, 3] <= b[3]:  # the rider sits on it, not beside it
                u = np.concatenate((np.minimum(b[:2], pb[k, :2]), np.maximum(b[2:], pb[k, 2:])))
                out.append(dict(o, cls="cyclist", score=max(o["score"], people[k]["score"]),
                                box={"x1": u[0], "y1": u[1], "x2": u[2], "y2": u[3]}))
    return out


def match_frame(det_boxes: np.ndarray, det_scores: np.ndarray, labels: list, min_height: float = 25.0,
                max_occlusion: int = 1, iou: float = 0.5, kinds: tuple[str, ...] = ("Car", "Van"),
                ignore: tuple[str, ...] = ("Truck", "Tram", "Misc")) -> dict:
    """Greedy matching of one frame's detections (of one class) to the KITTI labels of
    ``kinds``; labels of ``ignore`` kinds, and those too small or occluded, neither count
    nor make a detection on them false."""
    cars = [lb for lb in labels if lb.kind in kinds]
    valid = [lb for lb in cars if lb.height_px >= min_height and lb.occluded <= max_occlusion]
    ignored = [lb for lb in cars if lb not in valid] + [lb for lb in labels if lb.kind in ignore]
    dontcare = np.array([lb.box for lb in labels if lb.kind == "DontCare"]).reshape(-1, 4)
    order = np.argsort(-det_scores, kind="stable")
    iou_v = box_iou(det_boxes, [lb.box for lb in valid])
    iou_i = box_iou(det_boxes, [lb.box for lb in ignored])
    taken = np.zeros(len(valid), bool)
    matches, false = [], []
    for d in order:
        if len(valid):
            cand = np.where(~taken, iou_v[d], -1.0)
            g = int(np.argmax(cand))
            if cand[g] >= iou:
                taken[g] = True
                matches.append((int(d), valid[g]))
                continue
        if len(ignored) and iou_i[d].max() >= iou:
            continue
        if det_boxes[d, 3] - det_boxes[d, 1] < min_height:
            continue  # KITTI's devkit ignores detections smaller than the labels that count
        if len(dontcare):
            b = det_boxes[d]
            w = np.clip(np.minimum(b[2], dontcare[:, 2]) - np.maximum(b[0], dontcare[:, 0]), 0, None)
            h = np.clip(np.minimum(b[3], dontcare[:, 3]) - np.maximum(b[1], dontcare[:, 1]), 0, None)
            if (w * h).max() >= 0.5 * max((b[2] - b[0]) * (b[3] - b[1]), 1e-9):
                continue
        false.append(int(d))
    return {"matches": matches, "fp": len(false), "false": false, "gt": len(valid)}


def camera_range(camera, center_ego: list[float]) -> float:
    """Ground range in the camera frame of the point below an ego-frame centre."""
    p = camera.ego_to_cam(np.array([center_ego[0], center_ego[1], 0.0]))[0]
    return float(np.hypot(p[0], p[2]))


def range_errors(pairs: list[tuple[float, float]], max_range: float = 40.0) -> dict:
    out: dict = {}
    errs = np.array([abs(r - g) / g for r, g in pairs if g <= max_range])
    out["range_err_median"] = float(np.median(errs)) if len(errs) else None
    out["range_err_p90"] = float(np.percentile(errs, 90)) if len(errs) else None
    out["range_count"] = int(len(errs))
    for lo, hi in RANGE_BINS:
        e = np.array([abs(r - g) / g for r, g in pairs if lo <= g < hi])
        key = f"{int(lo)}_{int(hi)}m"
        out[f"range_err_median_{key}"] = float(np.median(e)) if len(e) else None
        out[f"range_count_{key}"] = int(len(e))
    return out


def run(args: argparse.Namespace) -> dict:
    from twin.errors import InputError
    from twin.kitti import read_object_labels
    from twin.runner import Runner
    from twin.sources import open_source
    from twin.stages import Detect, Lift
    from twin.stages.detect import DetectConfig

    data = Path(args.data_dir)
    labels_dir = data / "label_2"
    if not labels_dir.is_dir():
        raise InputError(f"{data}: no label_2/ folder (expected the KITTI object layout)")
    source = open_source(data, kind="kitti-object")
    if args.boxes == "gt":
        cfg = DetectConfig(backend="files", boxes=str(labels_dir), min_height=0.0)
    elif args.boxes != "detector":
        cfg = DetectConfig(backend="files", boxes=args.boxes)
    elif args.detector:
        cfg = DetectConfig(backend="yolo", model=args.detector)
    else:
        cfg = DetectConfig()
    if args.score is not None:
        cfg.score_threshold = args.score
    with tempfile.TemporaryDirectory() as tmp:
        summary = Runner(source, Path(tmp) / "run", [Detect(cfg), Lift()]).run(progress=not args.quiet)
        frames = [json.loads(p.read_text()) for p in sorted((Path(tmp) / "run" / "frames").glob("*.json"))]
    tp = fp = gt = 0
    pairs: list[tuple[float, float]] = []
    pairs_all: list[tuple[float, float]] = []
    per = {c: {"tp": 0, "fp": 0, "gt": 0, "pairs": []} for c in CLASSES}
    for i, frame in enumerate(frames):
        stem = Path(source.left[i]).stem
        labels = read_object_labels(labels_dir / f"{stem}.txt")
        cam = source.frame(i).calib.camera
        every = with_cyclists(frame["objects"])
        for name, (det_cls, kinds, ignore) in CLASSES.items():
            mine = [o for o in every if o["cls"] in det_cls]
            m = match_frame(boxes_of(mine), np.array([o["score"] for o in mine]), labels, kinds=kinds, ignore=ignore)
            acc = per[name]
            acc["tp"] += len(m["matches"])
            acc["fp"] += m["fp"]
            acc["gt"] += m["gt"]
            acc["pairs"] += [(camera_range(cam, mine[d]["center"]), float(np.hypot(lb.location[0], lb.location[2])))
                             for d, lb in m["matches"] if mine[d].get("center") and lb.truncated <= args.max_truncation]
        objs = [o for o in frame["objects"] if o["cls"] in VEHICLES]
        boxes = boxes_of(objs)
        scores = np.array([o["score"] for o in objs])
        m = match_frame(boxes, scores, labels)
        tp, fp, gt = tp + len(m["matches"]), fp + m["fp"], gt + m["gt"]
        for d, lb in m["matches"]:
            if objs[d].get("center"):
                pair = (camera_range(cam, objs[d]["center"]), float(np.hypot(lb.location[0], lb.location[2])))
                pairs_all.append(pair)
                if lb.truncated <= args.max_truncation:
                    pairs.append(pair)
    metrics = {"frames": len(frames), "gt_cars": gt, "recall": tp / gt if gt else None,
               "precision": tp / (tp + fp) if tp + fp else None, "fp_per_frame": fp / max(len(frames), 1),
               "boxes": args.boxes if args.boxes != "detector" else (args.detector or "nanodet")}
    metrics |= range_errors(pairs)
    everything = range_errors(pairs_all)
    metrics |= {f"{k}_incl_truncated": everything[k] for k in ("range_err_median", "range_err_p90", "range_count")}
    n = max(len(frames), 1)
    for name, acc in per.items():
        metrics |= {f"{name}_gt": acc["gt"],
                    f"{name}_recall": round(acc["tp"] / acc["gt"], 4) if acc["gt"] else None,
                    f"{name}_precision": round(acc["tp"] / (acc["tp"] + acc["fp"]), 4) if acc["tp"] + acc["fp"] else None,
                    f"{name}_fp_per_frame": round(acc["fp"] / n, 4),
                    f"{name}_range_err_median": range_errors(acc["pairs"])["range_err_median"]}
    metrics["ms_per_frame"] = {k: v["mean_ms"] for k, v in summary.timings.items()}
    return metrics
