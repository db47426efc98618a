"""``twin eval signs DATA_DIR``: traffic signs found, kind and value, on the German
benchmarks' layouts (the layout is recognised by its files).

**Detection** (GTSDB: ``gt.txt`` lines ``NNNNN.ppm;x1;y1;x2;y2;ClassId``, pixel
coordinates inclusive, images ``images/NNNNN.jpg`` or ``.ppm``): every image runs
through the detect and signs stages as a run would (the frames are stills: no track
carries across them). A sign is found when a sign of the same kind covers its box with
IoU >= ``--iou`` (0.5). Metrics per kind (``stop_recall``, ``speed_limit_recall``,
``yield_recall``, ``no_entry_recall``, ``warning_recall``, ``end_of_limit_recall``,
``other_recall``, with ``*_gt``), ``recall`` over all, ``precision`` (signs of the right
kind on a labelled sign, over all signs called), ``precision_any`` (on a labelled sign
of any kind), ``fp_per_frame`` and ``speed_limit_value_accuracy`` (of the speed limits
found, the share read with the right value). Only the 43 GTSRB classes are labelled
there: a sign called ``other`` where no label is (a direction or information sign) is
left out of the precision, not counted false; a call of any other kind is.

**Classification** (GTSRB: ``gt.csv`` with ``Filename;Width;Height;Roi.X1;Roi.Y1;Roi.X2;
Roi.Y2;ClassId``): each crop's labelled box goes to the stage's classifier (as a proposal
from sign paint: GTSRB's classes are Germany's, none a US plate), its probabilities are
taken given that it is a sign, its text is read as the stage reads it, and the stage's
rule calls it (the kind first, then the value within it). ``accuracy``
is the share whose kind is right and, for speed limits, whose value is too; also
``kind_accuracy``, ``confusion`` (true class -> called class -> count) and
``ms_per_crop``.

ClassId -> kind (:data:`GTSRB_KINDS`): 0-5, 7, 8 speed limits 20, 30, 50, 60, 70, 80,
100, 120 km/h; 6 and 32 end of limit; 13 yield; 14 stop; 17 no entry; 22 uneven road
(speed_bump); 11, 18-21, 23-31 warning; the rest (no overtaking, priority road,
mandatory directions, ...) other.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from twin.errors import InputError

HELP = "traffic signs on the GTSDB (gt.txt + images/: recall, precision per kind, speed-limit value) or GTSRB " \
       "(gt.csv crops: kind and value accuracy) layouts"

SPEED_VALUES = {0: 20, 1: 30, 2: 50, 3: 60, 4: 70, 5: 80, 7: 100, 8: 120}
GTSRB_KINDS: dict[int, str] = {**{c: "speed_limit" for c in SPEED_VALUES}, 6: "end_of_limit", 32: "end_of_limit",
                               13: "yield", 14: "stop", 17: "no_entry", 22: "speed_bump",
                               **{c: "warning" for c in (11, *range(18, 22), *range(23, 32))}}
KINDS = ("stop", "speed_limit", "end_of_limit", "yield", "no_entry", "speed_bump", "warning", "other")
IMAGE_EXT = (".jpg", ".png", ".ppm", ".jpeg")


def kind_of(class_id: int) -> str:
    return GTSRB_KINDS.get(class_id, "other")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data_dir", help="GTSDB folder (gt.txt, images/) or GTSRB folder (gt.csv, crops)")
    p.add_argument("--iou", type=float, default=0.5, help="GTSDB: IoU a found sign needs (default: %(default)s)")
    p.add_argument("--calib", help="GTSDB: camera calibration (default: a level camera, fx = image width, at 1.5 m)")
    p.add_argument("--set", action="append", default=[], metavar="OPTION=VALUE", help="signs stage option")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def read_gtsdb(path: Path) -> dict[str, list[tuple[np.ndarray, int]]]:
    """Image stem -> [(xyxy box with exclusive right/bottom edges, ClassId)]."""
    out: dict[str, list] = defaultdict(list)
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        parts = line.strip().split(";")
        try:
            x1, y1, x2, y2, cid = (float(parts[1]), float(parts[2]), float(parts[3]), float(parts[4]), int(parts[5]))
        except (IndexError, ValueError):
            raise InputError(f"{path}:{n}: expected 'NAME;x1;y1;x2;y2;ClassId', got '{line.strip()}'") from None
        out[Path(parts[0]).stem].append((np.array([x1, y1, x2 + 1, y2 + 1]), cid))
    return out


def match(boxes: np.ndarray, labels: list[tuple[np.ndarray, int]], iou_min: float) -> dict:
    """Greedy one-to-one matching of a frame's signs to its labels by IoU (best first)."""
    from twin.objects import box_iou, greedy_pairs

    out = greedy_pairs(box_iou(boxes, np.array([b for b, _ in labels]).reshape(-1, 4)), iou_min)
    found = {i for i, _ in out}
    return {"pairs": out, "unmatched": [i for i in range(len(boxes)) if i not in found]}


def nominal_calibration(images: Path, out: Path) -> Path:
    """A calibration for a benchmark that has none: a level camera 1.5 m above the road,
    fx = fy = the image width (a 53 degree field of view), principal point at the centre;
    only where the horizon lies matters to the signs stage."""
    import yaml

    from twin.sources import image_size, list_images

    files = list_images(images)
    if not files:
        raise InputError(f"{images}: no images")
    w, h = image_size(files[0])
    out.write_text(yaml.safe_dump({"camera": {"fx": float(w), "fy": float(w), "cx": w / 2, "cy": h / 2, "width": w,
                                              "height": h}, "mounting": {"height": 1.5}}))
    return out


def run_gtsdb(data: Path, args: argparse.Namespace) -> dict:
    import json

    from twin.cli import build_stages
    from twin.objects import boxes_of
    from twin.runner import Runner
    from twin.sources import open_source

    labels = read_gtsdb(data / "gt.txt")
    images = data / "images"
    if not images.is_dir():
        raise InputError(f"{data}: gt.txt but no images/ folder (expected the GTSDB layout)")
    stages = build_stages("detect,signs", [f"signs.{s}" if "." not in s.split("=")[0] else s for s in args.set])
    stages = [s for s in stages if s.name in ("detect", "signs")]
    with tempfile.TemporaryDirectory() as tmp:
        calib = args.calib or nominal_calibration(images, Path(tmp) / "nominal.yaml")
        source = open_source(images, calib)
        source.as_stills()  # GTSDB's frames are unrelated pictures: no track or look carries over
        summary = Runner(source, Path(tmp) / "run", stages).run(progress=not args.quiet)
        frames = [json.loads(p.read_text()) for p in sorted((Path(tmp) / "run" / "frames").glob("*.json"))]
    per = {k: Counter() for k in KINDS}
    right = on_sign = fp = 0
    values = Counter()
    for i, frame in enumerate(frames):
        stem = Path(source.left[i]).stem
        gt = labels.get(stem, [])
        signs = frame["signs"]
        m = match(boxes_of(signs), gt, args.iou)
        for _, cid in gt:
            per[kind_of(cid)]["gt"] += 1
        for d, g in m["pairs"]:
            truth = kind_of(gt[g][1])
            on_sign += 1
            if signs[d]["kind"] == truth:
                right += 1
                per[truth]["found"] += 1
                if truth == "speed_limit":
                    values["found"] += 1
                    values["right"] += int(signs[d].get("value") == SPEED_VALUES[gt[g][1]])
        for d in m["unmatched"]:
            if signs[d]["kind"] == "other":
                continue  # may be a sign of a class GTSDB does not label
            fp += 1
    called = on_sign + fp
    gt_all = sum(c["gt"] for c in per.values())
    found = sum(c["found"] for c in per.values())
    metrics: dict = {"layout": "gtsdb", "frames": len(frames), "gt": gt_all,
                     "recall": round(found / gt_all, 4) if gt_all else None,
                     "precision": round(right / called, 4) if called else None,
                     "precision_any": round(on_sign / called, 4) if called else None,
                     "fp_per_frame": round(fp / max(len(frames), 1), 4),
                     "speed_limit_value_accuracy": (round(values["right"] / values["found"], 4) if values["found"]
                                                    else None)}
    for k in KINDS:
        metrics[f"{k}_gt"] = per[k]["gt"]
        metrics[f"{k}_recall"] = round(per[k]["found"] / per[k]["gt"], 4) if per[k]["gt"] else None
    metrics["ms_per_frame"] = {k: v["mean_ms"] for k, v in summary.timings.items()}
    return metrics


def read_gtsrb(path: Path) -> list[tuple[str, np.ndarray, int]]:
    """[(file name, xyxy ROI with exclusive right/bottom edges, ClassId)] of a GTSRB gt.csv."""
    rows = []
    lines = path.read_text().splitlines()
    if not lines or not lines[0].startswith("Filename;"):
        raise InputError(f"{path}: expected a GTSRB header 'Filename;Width;Height;Roi.X1;...;ClassId'")
    head = lines[0].split(";")
    try:
        cols = [head.index(k) for k in ("Filename", "Roi.X1", "Roi.Y1", "Roi.X2", "Roi.Y2", "ClassId")]
    except ValueError:
        raise InputError(f"{path}: the header lacks one of Filename, Roi.X1..Roi.Y2, ClassId") from None
    for n, line in enumerate(lines[1:], 2):
        if not line.strip():
            continue
        p = line.split(";")
        try:
            name, x1, y1, x2, y2, cid = (p[cols[0]], *(float(p[c]) for c in cols[1:5]), int(p[cols[5]]))
        except (IndexError, ValueError):
            raise InputError(f"{path}:{n}: cannot read '{line}'") from None
        rows.append((name, np.array([x1, y1, x2 + 1, y2 + 1]), cid))
    return rows


def run_gtsrb(data: Path, args: argparse.Namespace) -> dict:
    import cv2

    from twin.stage import make_config
    from twin.stages.sign_proposals import PAINT
    from twin.stages.signs import Signs, SignsConfig, describe

    stage = Signs(make_config(SignsConfig, dict(s.split("=", 1) for s in args.set)))
    net = stage.net
    rows = read_gtsrb(data / "gt.csv")
    confusion: dict[str, Counter] = defaultdict(Counter)
    right = kind_right = 0
    took = 0.0
    for name, roi, cid in rows:
        path = data / name if (data / name).is_file() else data / "images" / name
        img = cv2.imread(str(path))
        if img is None:
            raise InputError(f"{path}: not a readable image")
        t = time.perf_counter()
        # GTSRB's classes are Germany's: no US white plate among them, as for a proposal from sign paint
        probs = stage.classify(img, roi[None], np.array([PAINT]))
        probs[:, net.background] = 0.0  # the crop is a sign: which one
        probs = stage.read_text(img, roi[None], probs / np.maximum(probs.sum(axis=1, keepdims=True), 1e-12))
        took += time.perf_counter() - t
        called = net.classes[int(net.decide(probs)[0][0])]
        d = describe(called, net.kinds)
        truth = kind_of(cid)
        ok_kind = d["kind"] == truth
        ok = ok_kind and (truth != "speed_limit" or d["value"] == SPEED_VALUES[cid])
        kind_right += ok_kind
        right += ok
        confusion[str(cid)][called] += 1
    n = max(len(rows), 1)
    return {"layout": "gtsrb", "crops": len(rows), "accuracy": round(right / n, 4),
            "kind_accuracy": round(kind_right / n, 4), "ms_per_crop": round(1000 * took / n, 3),
            "confusion": {k: dict(v) for k, v in sorted(confusion.items(), key=lambda kv: int(kv[0]))}}


def run(args: argparse.Namespace) -> dict:
    data = Path(args.data_dir)
    if not data.is_dir():
        raise InputError(f"no such folder: {data}")
    if (data / "gt.txt").is_file():
        return run_gtsdb(data, args)
    if (data / "gt.csv").is_file():
        return run_gtsrb(data, args)
    raise InputError(f"{data}: neither gt.txt (GTSDB layout) nor gt.csv (GTSRB layout) found")
