"""``twin eval pose DATA_DIR``: pedestrian keypoints of the pose stage against COCO-style
keypoint labels.

Layout: every ``*.json`` under ``DATA_DIR`` whose category lists ``keypoints`` (COCO's 17,
or another set such as CrowdPose's 14: the names COCO shares are kept, the others, head
and neck, dropped), with its images at ``file_name`` beside it. The people are posed by
the stage as a run would (its crop and model), on the labelled boxes (``--boxes gt``) or
on the person boxes of the detect stage (``--boxes detector``).

Metrics:
- ``pck_0_5``: the share of labelled keypoints (COCO ``v`` > 0) of the people at least
  ``--min-height`` px tall (80) that lie within **0.1 of the person's labelled box
  diagonal** (``pck_rule``; the labels hold no head size); a keypoint the stage leaves out
  (scored under its ``min_score``) is missed. With detector boxes, a person
  takes the detected box of highest IoU >= 0.5 (one each), and the keypoints of a person no
  box matches count as missed. Also per data file (``pck_FOLDER``).
- ``oks_ap`` and ``oks_ap50``: COCO keypoint AP over all labelled people (pycocotools,
  COCO's sigmas; CrowdPose's people on the names shared with COCO). A pose's score is the
  mean of its keypoint scores, times the box's score with the detector.
- ``people``, ``keypoints``, ``ms_per_person`` (the network and its crop).

**Synthetic** (``--synth-seed S``): a ``twin synth`` sequence (``--frames``, KITTI preset)
with exact 2D and 3D keypoints runs through the detect (or, with ``--boxes gt``, the
truth's boxes replayed), lift and pose stages as a video. People at least ``--min-height``
tall, not cut by the image border and at least half seen past nearer objects count;
``pck_0_5`` as above, and in 3D: ``xyz_err_median`` (m) and ``xyz_err_rel_median`` (over
the person's range) of the lifted keypoints, ``ankle_z_err_median`` (m, the feet's height
against the truth's).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import time
from pathlib import Path

import cv2
import numpy as np

from twin.errors import InputError
from twin.objects import box_iou, greedy_pairs
from twin.vocab import COCO_KEYPOINTS

HELP = "pedestrian keypoints on COCO-style keypoint JSON (pck_0_5, COCO keypoint AP), labelled or detected boxes"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data_dir", nargs="?", help="folder with COCO keypoint JSON files and their images; "
                   "omit with --synth-seed")
    p.add_argument("--synth-seed", type=int, help="evaluate on a synthetic sequence of this seed")
    p.add_argument("--frames", type=int, default=90, help="synthetic: frames (default: %(default)s)")
    p.add_argument("--boxes", choices=("gt", "detector"), default="gt",
                   help="pose the labelled person boxes (default) or the detect stage's")
    p.add_argument("--min-height", type=float, default=80.0,
                   help="px: people counted in pck_0_5 (default: %(default)s)")
    p.add_argument("--set", action="append", default=[], metavar="STAGE.OPTION=VALUE",
                   help="an option of the pose (or, with --boxes detector, detect) stage")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def read_sets(data: Path) -> list[tuple[Path, dict]]:
    """The keypoint label files under ``data`` with their JSON, labels mapped to COCO's 17
    keypoints (names COCO lacks dropped, ``num_keypoints`` recounted)."""
    sets = []
    for path in sorted(data.rglob("*.json")):
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise InputError(f"{path}: not readable as JSON ({e})") from None
        cats = doc.get("categories") if isinstance(doc, dict) else None
        names = next((c.get("keypoints") for c in cats or [] if isinstance(c, dict) and c.get("keypoints")), None)
        if not names:
            continue
        try:
            sets.append((path, to_coco(doc, names)))
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"{path}: not COCO keypoint JSON ({type(e).__name__}: {e})") from None
    if not sets:
        raise InputError(f"{data}: no COCO keypoint JSON (a *.json whose categories list keypoints)")
    return sets


def to_coco(doc: dict, names: list[str]) -> dict:
    """``doc`` with every annotation's keypoints in COCO's 17-name order."""
    index = [names.index(n) if n in names else -1 for n in COCO_KEYPOINTS]
    anns = []
    for a in doc["annotations"]:
        kp = np.asarray(a["keypoints"], np.float64).reshape(len(names), 3)
        out = np.zeros((17, 3))
        for k, i in enumerate(index):
            if i >= 0:
                out[k] = kp[i]
        x, y, w, h = (float(v) for v in a["bbox"])
        anns.append({"id": int(a["id"]), "image_id": int(a["image_id"]), "category_id": 1, "bbox": [x, y, w, h],
                     "area": float(a.get("area") or w * h), "iscrowd": int(a.get("iscrowd", 0)),
                     "keypoints": out.reshape(-1).tolist(), "num_keypoints": int((out[:, 2] > 0).sum())})
    images = [{"id": int(i["id"]), "file_name": str(i["file_name"]), "width": int(i.get("width", 0)),
               "height": int(i.get("height", 0))} for i in doc["images"]]
    cat = {"id": 1, "name": "person", "keypoints": list(COCO_KEYPOINTS), "skeleton": []}
    return {"images": images, "annotations": anns, "categories": [cat]}


def match_people(gt_xyxy: np.ndarray, det_xyxy: np.ndarray, min_iou: float = 0.5) -> np.ndarray:
    """For each labelled person, the index of its detected box (greedy by IoU, one each), -1 for none."""
    out = np.full(len(gt_xyxy), -1)
    for g, d in greedy_pairs(box_iou(gt_xyxy, det_xyxy), min_iou):
        out[g] = d
    return out


def pck_hits(pred: np.ndarray, truth: np.ndarray, diag: float) -> tuple[int, int]:
    """Labelled keypoints of ``truth`` ``(17, 3)`` and how many of ``pred`` ``(17, 2)`` lie
    within 0.1 of ``diag``."""
    labelled = truth[:, 2] > 0
    near = np.hypot(*(pred[:, :2] - truth[:, :2]).T) <= 0.1 * diag
    return int(labelled.sum()), int((near & labelled).sum())


def oks_ap(coco_gt: dict, results: list[dict]) -> tuple[float | None, float | None]:
    """COCO keypoint AP and AP at OKS 0.5 (pycocotools), or None without results."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    if not results:
        return 0.0, 0.0
    with contextlib.redirect_stdout(io.StringIO()):  # pycocotools prints as it goes
        gt = COCO()
        gt.dataset = coco_gt
        gt.createIndex()
        ev = COCOeval(gt, gt.loadRes(results), "keypoints")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return round(float(ev.stats[0]), 4), round(float(ev.stats[1]), 4)


def run_synthetic(args: argparse.Namespace) -> dict:
    import tempfile

    from twin.cli import build_stages
    from twin.eval.tracking import visible_share
    from twin.objects import boxes_of
    from twin.runner import Runner
    from twin.sources import open_source
    from twin.synth import synthesize

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = synthesize(tmp / "synth", frames=args.frames, seed=args.synth_seed, preset="kitti",
                          progress=not args.quiet)
        truth = [json.loads(p.read_text()) for p in sorted((data / "truth").glob("*.json"))]
        sets = list(args.set)
        if args.boxes == "gt":  # the truth's boxes replayed as the detector's
            lines = [json.dumps({"frame": i, "cls": o["cls"], "score": 1.0, "box": [o["box"][k] for k in
                                                                                    ("x1", "y1", "x2", "y2")]})
                     for i, t in enumerate(truth) for o in t["objects"] if o.get("box")]
            (tmp / "boxes.jsonl").write_text("\n".join(lines) + "\n")
            sets += ["detect.backend=files", f"detect.boxes={tmp / 'boxes.jsonl'}"]
        stages = build_stages("detect,lift,pose", sets)
        Runner(open_source(data / "left", data / "calib.yaml", fps=10.0), tmp / "run", stages).run(
            progress=not args.quiet)
        frames = [json.loads(p.read_text()) for p in sorted((tmp / "run" / "frames").glob("*.json"))]
    total = hits = people = 0
    err, rel, ankle = [], [], []
    for frame, t in zip(frames, truth):
        every = [o for o in t["objects"] if o.get("box") and o.get("center")]
        seen = visible_share(boxes_of(every), np.array([np.hypot(*o["center"][:2]) for o in every]))
        gts = [o for o, v in zip(every, seen) if o["cls"] == "person" and o.get("keypoints") and v >= 0.5
               and not o.get("truncated") and o["box"]["y2"] - o["box"]["y1"] >= args.min_height]
        found = [o for o in frame["objects"] if o["cls"] == "person" and o.get("box")]
        which = match_people(boxes_of(gts), boxes_of(found))
        for g, d in zip(gts, which):
            kp = {k["name"]: k for k in (found[d].get("keypoints") or [])} if d >= 0 else {}
            diag = float(np.hypot(g["box"]["x2"] - g["box"]["x1"], g["box"]["y2"] - g["box"]["y1"]))
            rng = float(np.hypot(*g["center"][:2]))
            people += 1
            truth, pred = np.zeros((17, 3)), np.full((17, 2), np.inf)  # what the stage leaves out is missed
            for k in g["keypoints"]:
                i = COCO_KEYPOINTS.index(k["name"])
                truth[i] = [*k["uv"], 1.0]
                p = kp.get(k["name"])
                if p is None:
                    continue
                pred[i] = p["uv"]
                if p.get("xyz") is not None and k.get("xyz") is not None:
                    e = float(np.linalg.norm(np.subtract(p["xyz"], k["xyz"])))
                    err.append(e)
                    rel.append(e / rng)
                    if k["name"] in ("left_ankle", "right_ankle"):
                        ankle.append(abs(p["xyz"][2] - k["xyz"][2]))
            n, h = pck_hits(pred, truth, diag)
            total, hits = total + n, hits + h
    med = lambda v: round(float(np.median(v)), 4) if v else None  # noqa: E731
    return {"data": "synthetic", "seed": args.synth_seed, "frames": len(frames), "boxes": args.boxes,
            "min_height": args.min_height, "people": people, "keypoints": total,
            "pck_0_5": round(hits / total, 4) if total else None, "pck_rule": "within 0.1 of the labelled box diagonal",
            "xyz_err_median": med(err), "xyz_err_rel_median": med(rel), "ankle_z_err_median": med(ankle)}


def run(args: argparse.Namespace) -> dict:
    from tqdm import tqdm

    from twin.cli import build_stages
    from twin.stages.pose import pose_people

    if args.synth_seed is not None:
        if args.data_dir is not None:
            raise InputError("give a data folder or --synth-seed, not both")
        if args.frames < 1:
            raise InputError("--frames must be at least 1")
        return run_synthetic(args)
    if args.data_dir is None:
        raise InputError("give a data folder or --synth-seed S")
    data = Path(args.data_dir)
    if not data.is_dir():
        raise InputError(f"no such folder: {data}")
    sets = read_sets(data)
    names = "pose,detect" if args.boxes == "detector" else "pose"
    stages = {s.name: s for s in build_stages(names, args.set) if s.name in ("pose", "detect")}
    pose = stages["pose"]
    total = hits = people = 0
    ms: list[float] = []
    per_set, aps = {}, {}
    merged = {"images": [], "annotations": [], "categories": sets[0][1]["categories"]}
    merged_results: list[dict] = []
    for k, (path, coco) in enumerate(sets):
        set_total = set_hits = 0
        results = []
        by_image: dict[int, list[dict]] = {}
        for a in coco["annotations"]:
            by_image.setdefault(a["image_id"], []).append(a)
        for img in tqdm(coco["images"], desc=path.parent.name, disable=args.quiet, leave=False):
            file = path.parent / img["file_name"]
            image = cv2.imread(str(file), cv2.IMREAD_COLOR)
            if image is None:
                raise InputError(f"{path}: image {img['file_name']} not readable at {file}")
            anns = [a for a in by_image.get(img["id"], []) if not a["iscrowd"]]
            gt_xyxy = np.array([[x, y, x + w, y + h] for x, y, w, h in (a["bbox"] for a in anns)]).reshape(-1, 4)
            if args.boxes == "detector":
                det, _ = stages["detect"].find(image)
                det = det[det.cls == "person"]
                boxes, scores = det.xyxy, det.score
            else:
                boxes, scores = gt_xyxy, np.ones(len(anns))
            t = time.perf_counter()
            kps = pose_people(pose.net, image, boxes, pose.config) if len(boxes) else np.zeros((0, 17, 3))
            if len(boxes):
                ms.append((time.perf_counter() - t) * 1000 / len(boxes))
            for kp, s in zip(kps, scores):
                results.append({"image_id": img["id"], "category_id": 1, "score": float(s * kp[:, 2].mean()),
                                "keypoints": np.column_stack((kp[:, :2], np.ones(17))).reshape(-1).tolist()})
            which = match_people(gt_xyxy, boxes) if args.boxes == "detector" else np.arange(len(anns))
            for a, d in zip(anns, which):
                if a["bbox"][3] < args.min_height or not a["num_keypoints"]:
                    continue
                truth = np.asarray(a["keypoints"]).reshape(17, 3)
                pred = np.full((17, 2), np.inf)  # what the stage leaves out is missed
                if d >= 0:
                    sure = kps[d, :, 2] >= pose.config.min_score
                    pred[sure] = kps[d, sure, :2]
                n, h = pck_hits(pred, truth, float(np.hypot(*a["bbox"][2:])))
                set_total, set_hits, people = set_total + n, set_hits + h, people + 1
        total, hits = total + set_total, hits + set_hits
        per_set[f"pck_{path.parent.name}"] = round(set_hits / set_total, 4) if set_total else None
        aps[path.parent.name] = oks_ap(coco, results)[0]
        offset = (k + 1) * 10_000_000  # the files' ids apart in one merged set
        merged["images"] += [i | {"id": i["id"] + offset} for i in coco["images"]]
        merged["annotations"] += [a | {"id": a["id"] + offset, "image_id": a["image_id"] + offset}
                                  for a in coco["annotations"]]
        merged_results += [r | {"image_id": r["image_id"] + offset} for r in results]
    ap, ap50 = oks_ap(merged, merged_results)
    return {"data": str(data), "boxes": args.boxes, "pck_0_5": round(hits / total, 4) if total else None,
            "pck_rule": "within 0.1 of the labelled box diagonal", "min_height": args.min_height,
            "people": people, "keypoints": total, **per_set, "oks_ap": ap, "oks_ap50": ap50,
            **{f"oks_ap_{k}": v for k, v in aps.items()},
            "ms_per_person": round(float(np.median(ms)), 2) if ms else None}
