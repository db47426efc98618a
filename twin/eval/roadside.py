"""``twin eval roadside DATA_DIR``: traffic cones found by the detect stage, on two layouts
(recognised by their files).

**nuScenes** (a ``*mono3d*.json`` in COCO style: ``images`` with ``file_name``,
``cam_intrinsic``, ``cam2ego_rotation`` (w, x, y, z) and ``cam2ego_translation``;
``annotations`` with ``bbox`` x y w h, ``category_name`` and ``bbox_cam3d`` x y z (camera
frame) ...): every image on disk runs through the detect stage with its own calibrated
camera (nuScenes' ego frame is x forward, y left, z up on the ground, as twin's). A
labelled ``traffic_cone`` is found by a cone box with IoU >= ``--iou`` (0.3: the labels
are projected 3D boxes, looser than the paint). Keys: ``cone_recall``,
``cone_precision``, ``cone_fp_per_frame``, ``cone_gt``, and ``cone_range_err_median``
(|r - r_gt| / r_gt of the lifted range of the matched cones against the label's).

**KITTI object** (``label_2/``, ``image_2/``, ``calib/``): KITTI labels no cones, so every
cone called is counted false: ``cone_fp_per_frame`` and ``cones``.

**Synthetic** (``--synth-seed S``): a ``twin synth --cones`` sequence (``--frames``, KITTI
preset) runs through the detect and lift stages as a video; the truth's cones at least the
stage's ``cone_min_height`` tall, not cut by the image border and at least half seen past
nearer objects (their neighbours in the row included; the tracking evaluation's rule)
count, a cone called on another one is neither found nor false. Same keys as nuScenes.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from twin.errors import InputError
from twin.objects import box_iou, greedy_pairs

HELP = ("traffic cones: recall, precision and range on the nuScenes mono3d layout or a synthetic sequence "
        "(--synth-seed); false cones on KITTI object")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data_dir", nargs="?", help="nuScenes folder (*mono3d*.json + samples/) or KITTI object folder "
                   "(label_2/); omit with --synth-seed")
    p.add_argument("--synth-seed", type=int, help="evaluate on a synthetic sequence with cones of this seed")
    p.add_argument("--frames", type=int, default=90, help="synthetic: frames (default: %(default)s)")
    p.add_argument("--iou", type=float, default=0.3, help="nuScenes: IoU a found cone needs (default: %(default)s)")
    p.add_argument("--set", action="append", default=[], metavar="STAGE.OPTION=VALUE",
                   help="an option of the detect stage")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def nuscenes_camera(image: dict):
    """The twin camera of one nuScenes image record (intrinsics and mounting on the ego)."""
    from twin.geometry import Camera, Intrinsics, transform

    K = np.asarray(image["cam_intrinsic"], np.float64)
    w, x, y, z = (float(v) for v in image["cam2ego_rotation"])
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    k = Intrinsics(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], width=int(image["width"]),
                   height=int(image["height"]))
    return Camera(k, transform(R, image["cam2ego_translation"]))


def cones_of(detect, image: np.ndarray, camera) -> tuple[np.ndarray, np.ndarray]:
    """The detect stage's cone boxes in one still image and their lifted ranges (m, camera frame)."""
    from twin.calib import Calibration
    from twin.lifting import lift_ground, size_priors
    from twin.objects import boxes_of
    from twin.stage import Context, FrameInput

    frame = FrameInput(0, 0.0, Calibration(camera), load_image=lambda: image, still=True)
    cones = [o for o in detect.process(Context(frame, None, {}))["objects"] if o["cls"] == "cone"]
    if not cones:
        return np.zeros((0, 4)), np.zeros(0)
    boxes = boxes_of(cones)
    res = lift_ground(camera, boxes, size_priors(["cone"] * len(cones)), np.zeros(len(cones), bool))
    cam = camera.ego_to_cam(res["center"])
    return boxes, np.hypot(cam[:, 0], cam[:, 2])


def run_nuscenes(data: Path, labels: Path, detect, quiet: bool, iou_min: float) -> dict:
    from tqdm import tqdm

    try:
        doc = json.loads(labels.read_text())
        images = [i for i in doc["images"] if (data / i["file_name"]).is_file()]
        anns = doc["annotations"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise InputError(f"{labels}: not a nuScenes mono3d COCO file ({type(e).__name__}: {e})") from None
    if not images:
        raise InputError(f"{labels}: none of its images is under {data}")
    gt_n = tp = fp = 0
    errors = []
    for img in tqdm(images, desc="cones", disable=quiet):
        image = cv2.imread(str(data / img["file_name"]), cv2.IMREAD_COLOR)
        if image is None:
            raise InputError(f"{data / img['file_name']}: not readable as an image")
        cones = [a for a in anns if a["image_id"] == img["id"] and a.get("category_name") == "traffic_cone"]
        gt = np.array([[x, y, x + w, y + h] for x, y, w, h in (a["bbox"] for a in cones)]).reshape(-1, 4)
        boxes, ranges = cones_of(detect, image, nuscenes_camera(img))
        pairs, false = match_cones(boxes, gt, np.ones(len(gt), bool), iou_min)
        for d, g in pairs:
            x, _, z = cones[g]["bbox_cam3d"][:3]
            r_gt = float(np.hypot(x, z))
            errors.append(abs(ranges[d] - r_gt) / r_gt)
        gt_n, tp, fp = gt_n + len(gt), tp + len(pairs), fp + false
    return {"layout": "nuscenes", "frames": len(images), "cone_gt": gt_n,
            "cone_recall": round(tp / gt_n, 4) if gt_n else None,
            "cone_precision": round(tp / (tp + fp), 4) if tp + fp else None,
            "cone_fp_per_frame": round(fp / len(images), 4),
            "cone_range_err_median": round(float(np.median(errors)), 4) if errors else None}


def run_kitti(data: Path, detect, quiet: bool) -> dict:
    from tqdm import tqdm

    from twin.sources import open_source

    source = open_source(data, kind="kitti-object")
    cones = 0
    for i in tqdm(range(len(source)), desc="cones", disable=quiet):
        frame = source.frame(i)
        cones += len(cones_of(detect, frame.image, frame.calib.camera)[0])  # every frame a still
    return {"layout": "kitti-object", "frames": len(source), "cones": cones,
            "cone_fp_per_frame": round(cones / max(len(source), 1), 4)}


def match_cones(boxes: np.ndarray, truth: np.ndarray, counted: np.ndarray, iou_min: float) -> tuple[list, int]:
    """Pairs ``(found, truth)`` of cone boxes by IoU (greedy, best first) with the truth
    cones that count (``counted``), and the number of false cones: those matching no truth
    cone at all (one matching an uncounted cone is neither)."""
    matched = greedy_pairs(box_iou(boxes, truth), iou_min)
    return [(d, g) for d, g in matched if counted[g]], len(boxes) - len(matched)


def run_synthetic(args: argparse.Namespace, detect) -> dict:
    import tempfile

    from twin.objects import boxes_of
    from twin.runner import Runner
    from twin.sources import open_source
    from twin.eval.tracking import visible_share
    from twin.stages import Lift
    from twin.synth import synthesize

    with tempfile.TemporaryDirectory() as tmp:
        data = synthesize(Path(tmp) / "synth", frames=args.frames, seed=args.synth_seed, preset="kitti",
                          progress=not args.quiet, cones=True)
        source = open_source(data / "left", data / "calib.yaml", fps=10.0)
        Runner(source, Path(tmp) / "run", [detect, Lift()]).run(progress=not args.quiet)
        frames = [json.loads(p.read_text()) for p in sorted((Path(tmp) / "run" / "frames").glob("*.json"))]
        truth = [json.loads(p.read_text()) for p in sorted((data / "truth").glob("*.json"))]
    gt_n = tp = fp = 0
    errors = []
    for frame, tr in zip(frames, truth):
        found = [o for o in frame["objects"] if o["cls"] == "cone"]
        every = [o for o in tr["objects"] if o.get("box") and o.get("center")]
        seen = visible_share(boxes_of(every), np.array([np.hypot(*o["center"][:2]) for o in every]))
        cones = [o for o in every if o["cls"] == "cone"]
        seen = seen[[o["cls"] == "cone" for o in every]]
        tb = boxes_of(cones)
        counted = np.array([(b[3] - b[1]) >= detect.config.cone_min_height and not o.get("truncated") and v >= 0.5
                            for o, b, v in zip(cones, tb, seen)], bool)
        pairs, false = match_cones(boxes_of(found), tb, counted, args.iou)
        gt_n, tp, fp = gt_n + int(counted.sum()), tp + len(pairs), fp + false
        for d, g in pairs:
            if found[d].get("center"):
                r, r_gt = np.hypot(*found[d]["center"][:2]), np.hypot(*cones[g]["center"][:2])
                errors.append(abs(r - r_gt) / r_gt)
    return {"layout": "synthetic", "seed": args.synth_seed, "frames": len(frames), "cone_gt": gt_n,
            "cone_recall": round(tp / gt_n, 4) if gt_n else None,
            "cone_precision": round(tp / (tp + fp), 4) if tp + fp else None,
            "cone_fp_per_frame": round(fp / max(len(frames), 1), 4),
            "cone_range_err_median": round(float(np.median(errors)), 4) if errors else None}


def run(args: argparse.Namespace) -> dict:
    from twin.cli import build_stages

    detect = next(s for s in build_stages("detect", args.set) if s.name == "detect")
    if not detect.config.cones:
        raise InputError("--set detect.cones=false leaves no cones to evaluate")
    if args.synth_seed is not None:
        if args.data_dir is not None:
            raise InputError("give a data folder or --synth-seed, not both")
        if args.frames < 1:
            raise InputError("--frames must be at least 1")
        return run_synthetic(args, detect)
    if args.data_dir is None:
        raise InputError("give a data folder or --synth-seed S")
    data = Path(args.data_dir)
    if not data.is_dir():
        raise InputError(f"no such folder: {data}")
    labels = sorted(data.glob("*mono3d*.json"))
    if labels:
        return run_nuscenes(data, labels[0], detect, args.quiet, args.iou)
    if (data / "label_2").is_dir():
        return run_kitti(data, detect, args.quiet)
    raise InputError(f"{data}: neither a nuScenes *mono3d*.json nor label_2/ (KITTI object layout) found")
