"""``twin eval lanes DATA_DIR``: the lane stage on the TuSimple-mask layout, and
``twin eval lanes --straight DATA_DIR``: ego-lane parallelism on flat straight roads.

TuSimple-mask layout: ``image/NAME.png`` (or .jpg), ``gt_instance_image/NAME.png`` (one
grey level per lane, 0 = background), ``gt_binary_image/NAME.png`` (255 = lane pixel).

The frames carry no calibration, so each frame's camera is derived from the image: a
typical TuSimple dash camera (``--fx`` 1000 px at 1280x720, scaled with the width;
principal point at the image centre; ``--height`` 1.5 m above the road), its pitch and yaw
from the forward vanishing point. The vanishing point is first estimated from the
image's slanted line segments (Canny + Hough + RANSAC), then refined once from the
lanes the stage fits with that camera (their near parts, intersected in the image).

Metrics (the last stdout line), TuSimple's benchmark rules on our per-row lanes:

- ground-truth lanes are the per-row centres of each instance, on the rows ``v`` with
  ``v % 10 == 0`` (TuSimple's h_samples) the instance covers;
- predicted lanes are the fitted ground lanes projected back into the image and sampled
  on the same rows, from the image bottom up to the horizon (their polynomial is
  extrapolated over the ground-truth rows' range);
- a ground-truth point is hit when the prediction on its row is within
  ``20 px / cos(angle)`` horizontally (TuSimple's ``pixel_thresh`` with its angle
  correction, ``angle`` = the lane's lean from vertical; ``accuracy_strict`` uses a flat
  20 px); a lane's accuracy is its best prediction's share of hit points; ``accuracy`` is
  the mean over frames of the mean over its ground-truth lanes (at most 4 counted, as
  TuSimple: with more, the worst is dropped);
- a ground-truth lane is matched when that share is >= 85 %; ``fn`` and ``fp`` are the
  per-frame rates of unmatched ground-truth lanes and of predictions matching no
  ground-truth lane, averaged over frames;
- ``mask_precision/recall/f1``: the raw lane mask against ``gt_binary_image`` with a 5 px
  tolerance (pixels pooled over frames). The ground truth draws each lane as one
  continuous curve through dash gaps and occluders, so recall is bounded well below 1.

``--straight``: on images of a flat straight road (default
``test_images_1280/straight_lines*.jpg``) the two ego-lane lines must come out parallel
on the ground. Intrinsics come from ``--calib`` or, without it, from chessboard images in
``DATA_DIR/camera_cal``; pitch and yaw from the vanishing point of the line segments of
all the images (median: one mounting for the camera), height ``--height``. Reports the
ego-lane width at the near end and 30 m farther, and the relative change.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

HELP = ("lane stage on TuSimple-style lane masks (accuracy, fp, fn, mask F1); with --straight, "
        "ego-lane parallelism on flat straight roads (width change over 30 m)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data_dir", help="folder with image/, gt_instance_image/, gt_binary_image/; with --straight "
                                    "a folder holding the road images (or test_images_1280/ with them) and camera_cal/")
    p.add_argument("--straight", action="store_true", help="straight-road parallelism check instead of TuSimple")
    p.add_argument("--fx", type=float, default=1000.0, help="TuSimple: focal length at 1280 px width (default: %(default)s)")
    p.add_argument("--height", type=float, default=1.5, help="camera height above the road, m (default: %(default)s)")
    p.add_argument("--no-refine", action="store_true", help="TuSimple: keep the vanishing point of the line segments")
    p.add_argument("--per-frame-yaw", action="store_true", help="TuSimple: yaw from each frame's vanishing point "
                                                                  "instead of the data set's median")
    p.add_argument("--refine", type=int, default=1, help="TuSimple: vanishing-point refinements from the lanes (default: %(default)s)")
    p.add_argument("--glob", default="straight_lines*.jpg", help="--straight: image pattern (default: %(default)s)")
    p.add_argument("--calib", help="--straight: twin calibration file for the intrinsics (default: calibrate from camera_cal/)")
    p.add_argument("--span", type=float, default=30.0, help="--straight: distance over which the width is compared, m")
    p.add_argument("--limit", type=int, help="evaluate only the first N frames")
    p.add_argument("--save", help="write mask / bev / overlay images of every frame to this folder")
    p.add_argument("--set", action="append", default=[], metavar="OPTION=VALUE", help="lane stage option")
    p.add_argument("--no-boxes", action="store_true", help="do not run the bundled detector: the lane stage then "
                                                           "reads paint inside vehicles too (as with no detect stage)")


def lane_stage(sets: list[str], **fixed):
    from twin.errors import InputError
    from twin.stage import make_config
    from twin.stages.lanes import LaneConfig, Lanes

    overrides = {}
    for s in sets:
        k, sep, v = s.partition("=")
        if not sep:
            raise InputError(f"--set takes OPTION=VALUE, got '{s}'")
        overrides[k.strip()] = v.strip()
    try:
        cfg = make_config(LaneConfig, overrides)
    except ValueError as e:
        raise InputError(f"lanes: {e}") from None
    for k, v in fixed.items():
        setattr(cfg, k, v)
    return Lanes(cfg)


def object_boxes(args: argparse.Namespace):
    """``boxes(image) -> (N, 4)`` x1 y1 x2 y2 of the bundled detector's objects, which the
    lane stage keeps out of its evidence as in a run; None-returning with ``--no-boxes``."""
    if args.no_boxes:
        return lambda image: None
    from twin.stages.detect import Detect, DetectConfig

    det = Detect(DetectConfig())
    return lambda image: det.detect(image).xyxy


def _find(folder: Path, stem: str) -> Path | None:
    for ext in (".png", ".jpg", ".jpeg"):
        p = folder / f"{stem}{ext}"
        if p.is_file():
            return p
    return None


# -- ground truth and predictions in the image -------------------------------------------------

def gt_lanes(instance, step: int = 10) -> list[tuple]:
    """Per-row centres ``(v, u)`` of each instance (grey level) on rows ``v % step == 0``."""
    import numpy as np

    lanes = []
    rows = np.arange(0, instance.shape[0], step)
    sub = instance[rows]
    for g in np.unique(sub):
        if g == 0:
            continue
        r, c = np.nonzero(sub == g)
        if len(r) == 0:
            continue
        cnt = np.bincount(r, minlength=len(rows))
        tot = np.bincount(r, weights=c, minlength=len(rows))
        have = cnt > 0
        v = rows[have].astype(np.float64)
        u = tot[have] / cnt[have]
        if len(v) >= 2:
            lanes.append((v, u))
    return lanes


def lane_ground_points(coeffs, x_end: float, x_from: float = 0.5, x_to: float = 1000.0, n: int = 800):
    """Ground points of a lane: its polynomial up to ``x_end`` (the farthest paint), then
    straight on along the tangent there (a parabola is not extrapolated to the horizon)."""
    import numpy as np

    c = np.asarray(coeffs, np.float64)
    xs = np.geomspace(x_from, x_to, n)
    xe = max(float(x_end), x_from)
    xc = np.minimum(xs, xe)
    ys = c[0] + c[1] * xc + c[2] * xc * xc + (c[1] + 2 * c[2] * xe) * (xs - xc)
    return np.column_stack((xs, ys, np.zeros_like(xs)))


def lane_u_at_rows(coeffs, camera, rows, x_end: float = 1000.0):
    """u of a ground lane on image rows (NaN where it does not reach the row)."""
    import numpy as np

    uv, ok = camera.project_ego(lane_ground_points(coeffs, x_end))
    uv = uv[ok]
    out = np.full(len(rows), np.nan)
    if len(uv) < 2:
        return out
    v, u = uv[:, 1], uv[:, 0]
    # keep the monotone part (rows climb towards the horizon as x grows)
    mono = np.concatenate(([True], np.diff(v) < 0))
    stop = np.argmin(mono) if not mono.all() else len(v)
    v, u = v[:stop], u[:stop]
    if len(v) < 2:
        return out
    vr, ur = v[::-1], u[::-1]
    inside = (rows >= vr[0]) & (rows <= vr[-1])
    out[inside] = np.interp(rows[inside], vr, ur)
    return out


def score_frame(gts: list[tuple], preds: list, thresh_px: float = 20.0, pt_thresh: float = 0.85,
                angle_correct: bool = True) -> dict:
    """TuSimple-style accuracy / fp / fn of one frame (see module docstring); ``preds`` are
    arrays of u per ground-truth row, aligned with each gt's rows via ``pred(v)``."""
    import numpy as np

    accs, matched_pred = [], set()
    fn = 0
    for v, u in gts:
        k = np.polyfit(v, u, 1)[0] if len(v) > 1 else 0.0
        th = thresh_px / np.cos(np.arctan(k)) if angle_correct else thresh_px
        best, best_j = 0.0, None
        for j, pu in enumerate(preds):
            pv = pu(v)
            hit = np.isfinite(pv) & (np.abs(pv - u) < th)
            a = float(hit.mean())
            if a > best:
                best, best_j = a, j
        accs.append(best)
        if best < pt_thresh:
            fn += 1
        elif best_j is not None:
            matched_pred.add(best_j)
    # a prediction counts as matched when it matches some ground-truth lane by itself
    matched_any = set()
    for j, pu in enumerate(preds):
        for v, u in gts:
            k = np.polyfit(v, u, 1)[0] if len(v) > 1 else 0.0
            th = thresh_px / np.cos(np.arctan(k)) if angle_correct else thresh_px
            pv = pu(v)
            if (np.isfinite(pv) & (np.abs(pv - u) < th)).mean() >= pt_thresh:
                matched_any.add(j)
                break
    n_gt = len(gts)
    s = sum(accs)
    if n_gt > 4:
        s -= min(accs)
        fn = max(0, fn - 1)
    denom = max(min(4, n_gt), 1)
    return {"accuracy": s / denom, "fn": fn / denom,
            "fp": (len(preds) - len(matched_any)) / len(preds) if preds else 0.0,
            "gt": n_gt, "pred": len(preds), "matched": len(matched_any), "line_acc": accs}


def mask_counts(pred, gt, tol: float = 5.0) -> tuple[int, int, int, int]:
    """(pred pixels near gt, pred pixels, gt pixels near pred, gt pixels) with ``tol`` px."""
    import cv2
    import numpy as np

    pred = pred > 0
    gt = gt > 0
    d_gt = cv2.distanceTransform((~gt).astype(np.uint8), cv2.DIST_L2, 5)
    d_pr = cv2.distanceTransform((~pred).astype(np.uint8), cv2.DIST_L2, 5)
    return (int((pred & (d_gt <= tol)).sum()), int(pred.sum()),
            int((gt & (d_pr <= tol)).sum()), int(gt.sum()))


def tusimple_camera(image, fx_1280: float, height: float, vp=None):
    """The derived camera of a TuSimple-style frame (see module docstring) and its VP."""
    from twin.geometry import Intrinsics
    from twin.stages.lanes_geometry import camera_from_vanishing_point, vanishing_point

    h, w = image.shape[:2]
    f = fx_1280 * w / 1280.0
    intr = Intrinsics(f, f, (w - 1) / 2.0, (h - 1) / 2.0, w, h)
    if vp is None:
        vp = vanishing_point(image)
    if vp is None:
        vp = (intr.cx, intr.cy - 0.17 * h)  # typical dash camera: horizon a sixth above centre
    return camera_from_vanishing_point(intr, vp, height), vp


def detect_with_refine(stage, image, fx_1280: float, height: float, refine: int = 1,
                       vp_u: float | None = None, boxes=None):
    """Lanes of one uncalibrated frame: camera from the segments' VP, then ``refine`` times
    with the VP of the image lines of the lanes found with the previous camera. With
    ``vp_u`` (the data set's forward column, i.e. its camera yaw) only the row is taken
    from the frame: on a curve the lanes' near tangents meet off the forward direction."""
    import numpy as np

    from twin.stages.lanes_geometry import vanishing_point, vanishing_point_from_lanes

    def with_u(vp):
        return None if vp is None else (np.array([vp_u, vp[1]]) if vp_u is not None else np.asarray(vp))

    cam, vp = tusimple_camera(image, fx_1280, height, with_u(vanishing_point(image)))
    det = stage.detect(image, cam, boxes)
    for _ in range(refine):
        s = det.region.scale
        rr, cc = det.pixels
        uv = np.column_stack(((cc + 0.5) / s - 0.5, (rr + 0.5) / s - 0.5))
        vp2 = with_u(vanishing_point_from_lanes(det.fits, uv, det.points[0], cam.intrinsics))
        if vp2 is None or np.hypot(*(np.asarray(vp2) - vp)) > 0.06 * image.shape[1]:
            break
        cam, vp = tusimple_camera(image, fx_1280, height, vp2)
        det = stage.detect(image, cam, boxes)
    return det, cam, vp


def dataset_vp_u(images: list) -> float | None:
    """Median forward column of the frames' segment vanishing points: the camera's yaw is
    one for the whole data set (one car), its pitch changes with the road."""
    import numpy as np

    from twin.sources import read_image
    from twin.stages.lanes_geometry import vanishing_point

    us = []
    for p in images:
        vp = vanishing_point(read_image(p))
        if vp is not None:
            us.append(float(vp[0]))
    return float(np.median(us)) if us else None


def _save(folder: Path, name: str, stage, image, cam, det) -> None:
    import cv2

    from twin.io import write_image
    from twin.stages.lanes import draw_overlay
    from twin.stages.lanes_geometry import track_from

    lanes = [stage.lane_doc(track_from(f, i, f.coeffs, 1, 0)) for i, f in enumerate(det.fits)]
    k = cam.intrinsics
    write_image(folder / f"{name}_mask.png", cv2.resize(det.mask, (k.width, k.height), interpolation=cv2.INTER_NEAREST))
    write_image(folder / f"{name}_bev.png", stage.draw_bev(image, cam, det, lanes))
    write_image(folder / f"{name}_overlay.png", draw_overlay(image, cam, lanes))


def run(args: argparse.Namespace) -> dict:
    from twin.eval import lane_sets

    root = Path(args.data_dir)
    if args.straight:
        return run_straight(args)
    if lane_sets.tusimple_label_files(root):
        return run_tusimple_official(args)
    if (root / "lane3d").is_dir():
        return run_openlane(args)
    return run_tusimple(args)


def run_tusimple_official(args: argparse.Namespace) -> dict:
    """The official TuSimple layout and metric (:mod:`twin.eval.lane_sets`)."""
    import numpy as np

    from twin.eval import lane_sets
    from twin.sources import read_image

    root = Path(args.data_dir)
    frames = lane_sets.read_tusimple(root, lane_sets.tusimple_label_files(root))
    if args.limit:
        frames = frames[: args.limit]
    stage = lane_stage(args.set, track=False)
    boxes = object_boxes(args)
    save = Path(args.save) if args.save else None
    vp_u = None if args.per_frame_yaw else dataset_vp_u([f.image for f in frames])
    per, ms = [], []
    for fr in frames:
        image = read_image(fr.image)
        hidden = boxes(image)
        t0 = time.perf_counter()
        det, cam, vp = detect_with_refine(stage, image, args.fx, args.height, 0 if args.no_refine else args.refine, vp_u,
                                          hidden)
        ms.append((time.perf_counter() - t0) * 1e3)
        preds = [lane_u_at_rows(f.coeffs, cam, fr.rows, f.x_end) for f in det.fits]
        preds = [np.where((u >= 0) & (u < image.shape[1]), u, np.nan) for u in preds]  # in the image only, as labelled
        sc = lane_sets.tusimple_bench(preds, fr.lanes, fr.rows, 20.0 * image.shape[1] / 1280.0)
        per.append(sc)
        name = str(fr.image.relative_to(root))
        print(json.dumps({"frame": name, "gt": sc["gt"], "pred": sc["pred"], "accuracy": round(sc["accuracy"], 4),
                          "line_acc": [round(a, 3) for a in sc["line_acc"]],
                          "lanes": [f"{f.side}:{f.color}:{f.style}:{f.coeffs[0]:+.2f}m" for f in det.fits]}))
        if save is not None:
            _save(save, name.replace("/", "_").rsplit(".", 1)[0], stage, image, cam, det)
    n = max(len(per), 1)
    return {"layout": "tusimple", "frames": len(per),
            "accuracy": round(sum(p["accuracy"] for p in per) / n, 4),
            "fp": round(sum(p["fp"] for p in per) / n, 4),
            "fn": round(sum(p["fn"] for p in per) / n, 4),
            "gt_lanes": int(sum(p["gt"] for p in per)), "pred_lanes": int(sum(p["pred"] for p in per)),
            "ms_per_frame": round(float(np.mean(ms)) if ms else 0.0, 2)}


def run_openlane(args: argparse.Namespace) -> dict:
    """The OpenLane layout and its 3D metric (:mod:`twin.eval.lane_sets`)."""
    import numpy as np

    from twin.errors import InputError
    from twin.eval import lane_sets
    from twin.sources import read_image

    root = Path(args.data_dir)
    frames = lane_sets.openlane_frames(root)
    if not frames:
        raise InputError(f"{root / 'lane3d'} holds no OpenLane .json files")
    if args.limit:
        frames = frames[: args.limit]
    stage = lane_stage(args.set, track=False)
    boxes = object_boxes(args)
    save = Path(args.save) if args.save else None
    tot = {"gt": 0, "pred": 0, "recalled": 0, "precise": 0}
    errs: dict[str, list] = {"x_near": [], "x_far": [], "z_near": [], "z_far": []}
    ms = []
    for fr in frames:
        image = read_image(fr.image)
        cam = fr.camera(image.shape[1], image.shape[0])
        hidden = boxes(image)
        t0 = time.perf_counter()
        det = stage.detect(image, cam, hidden)
        ms.append((time.perf_counter() - t0) * 1e3)
        preds = [np.asarray(stage.lane_doc(lg_track(f))["points"], np.float64) for f in det.fits]
        sc = lane_sets.openlane_bench(preds, fr.lanes)
        for k in tot:
            tot[k] += sc[k]
        for k in errs:
            errs[k] += sc[k]
        name = str(fr.image.relative_to(root))
        print(json.dumps({"frame": name, "gt": sc["gt"], "pred": sc["pred"], "recalled": sc["recalled"],
                          "precise": sc["precise"],
                          "lanes": [f"{f.side}:{f.color}:{f.style}:{f.coeffs[0]:+.2f}m" for f in det.fits]}))
        if save is not None:
            _save(save, name.replace("/", "_").rsplit(".", 1)[0], stage, image, cam, det)
    rec = tot["recalled"] / tot["gt"] if tot["gt"] else 0.0
    prec = tot["precise"] / tot["pred"] if tot["pred"] else 0.0
    out = {"layout": "openlane", "frames": len(frames),
           "f_score": round(2 * rec * prec / (rec + prec), 4) if rec + prec > 0 else 0.0,
           "recall": round(rec, 4), "precision": round(prec, 4), "gt_lanes": tot["gt"], "pred_lanes": tot["pred"]}
    for k, v in errs.items():
        out[f"{k[0]}_err_{k[2:]}"] = round(float(np.mean(v)), 4) if v else None
    out["ms_per_frame"] = round(float(np.mean(ms)) if ms else 0.0, 2)
    return out


def lg_track(f):
    from twin.stages.lanes_geometry import track_from

    return track_from(f, 0, f.coeffs, 1, 0)


def run_tusimple(args: argparse.Namespace) -> dict:
    import cv2
    import numpy as np

    from twin.errors import InputError
    from twin.sources import list_images, read_image

    root = Path(args.data_dir)
    img_dir, inst_dir, bin_dir = root / "image", root / "gt_instance_image", root / "gt_binary_image"
    for d in (img_dir, inst_dir):
        if not d.is_dir():
            raise InputError(f"{root} is not a TuSimple-mask folder: {d.name}/ is missing")
    images = list_images(img_dir)
    if args.limit:
        images = images[: args.limit]
    stage = lane_stage(args.set, track=False)
    boxes = object_boxes(args)
    save = Path(args.save) if args.save else None
    vp_u = None if args.per_frame_yaw else dataset_vp_u(images)
    per, ms = [], []
    strict = []
    mc = np.zeros(4, np.int64)
    for path in images:
        inst_path = _find(inst_dir, path.stem)
        if inst_path is None:
            raise InputError(f"no ground truth for {path.name} in {inst_dir}")
        image = read_image(path)
        inst = cv2.imread(str(inst_path), cv2.IMREAD_GRAYSCALE)
        if inst is None or inst.shape != image.shape[:2]:
            raise InputError(f"{inst_path}: unreadable or not the size of {path.name}")
        hidden = boxes(image)
        t0 = time.perf_counter()
        det, cam, vp = detect_with_refine(stage, image, args.fx, args.height, 0 if args.no_refine else args.refine, vp_u,
                                          hidden)
        ms.append((time.perf_counter() - t0) * 1e3)
        gts = gt_lanes(inst)
        preds = [lambda v, f=f: lane_u_at_rows(f.coeffs, cam, v, f.x_end) for f in det.fits]
        sc = score_frame(gts, preds)
        per.append(sc)
        strict.append(score_frame(gts, preds, angle_correct=False)["accuracy"])
        bin_path = _find(bin_dir, path.stem) if bin_dir.is_dir() else None
        if bin_path is not None:
            gtb = cv2.imread(str(bin_path), cv2.IMREAD_GRAYSCALE)
            full = cv2.resize(det.mask, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_NEAREST)
            mc += np.array(mask_counts(full, gtb))
        print(json.dumps({"frame": path.name, "vp": [round(float(vp[0]), 1), round(float(vp[1]), 1)],
                          "pitch": round(cam.pitch, 4), "gt": sc["gt"], "pred": sc["pred"],
                          "matched": sc["matched"], "accuracy": round(sc["accuracy"], 4),
                          "line_acc": [round(a, 3) for a in sc["line_acc"]],
                          "lanes": [f"{f.side}:{f.color}:{f.style}:{f.coeffs[0]:+.2f}m" for f in det.fits]}))
        if save is not None:
            _save(save, path.stem, stage, image, cam, det)
    n = max(len(per), 1)
    prec = mc[0] / mc[1] if mc[1] else 0.0
    rec = mc[2] / mc[3] if mc[3] else 0.0
    return {
        "frames": len(per),
        "accuracy": round(sum(p["accuracy"] for p in per) / n, 4),
        "accuracy_strict": round(sum(strict) / n, 4),
        "fp": round(sum(p["fp"] for p in per) / n, 4),
        "fn": round(sum(p["fn"] for p in per) / n, 4),
        "gt_lanes": int(sum(p["gt"] for p in per)),
        "pred_lanes": int(sum(p["pred"] for p in per)),
        "mask_precision": round(float(prec), 4),
        "mask_recall": round(float(rec), 4),
        "mask_f1": round(float(2 * prec * rec / (prec + rec)) if prec + rec > 0 else 0.0, 4),
        "ms_per_frame": round(float(np.mean(ms)) if ms else 0.0, 2),
    }


# -- straight road ----------------------------------------------------------------------------------

def _straight_images(root: Path, pattern: str) -> list[Path]:
    for folder in (root, root / "test_images_1280"):
        files = sorted(folder.glob(pattern)) if folder.is_dir() else []
        if files:
            return files
    from twin.errors import InputError

    raise InputError(f"no images matching '{pattern}' in {root} or {root / 'test_images_1280'}")


def straight_intrinsics(args: argparse.Namespace, root: Path, size: tuple[int, int]):
    import tempfile

    from twin import calib as calib_io
    from twin.calibrate import calibrate_chessboard
    from twin.errors import InputError

    if args.calib:
        return calib_io.load(args.calib, *size).camera.intrinsics
    cal_dir = root / "camera_cal"
    if not cal_dir.is_dir():
        raise InputError(f"pass --calib FILE or put chessboard images in {cal_dir}")
    with tempfile.TemporaryDirectory() as tmp:
        cal = calibrate_chessboard([str(cal_dir)], "9x6", 0.025, Path(tmp) / "cal.yaml", progress=False)
    k = cal.camera.intrinsics
    if (k.width, k.height) != size:
        raise InputError(f"{cal_dir}: chessboards are {k.width}x{k.height} but the road images {size[0]}x{size[1]}")
    return k


def straight_width(fits, span: float, x_near: float):
    """Ego-lane width at x_near and x_near + span from the ego_left/ego_right fits."""
    left = next((f for f in fits if f.side == "ego_left"), None)
    right = next((f for f in fits if f.side == "ego_right"), None)
    if left is None or right is None:
        return None
    x0 = max(x_near, left.x_start, right.x_start)
    w0 = float(left.y(x0) - right.y(x0))
    w1 = float(left.y(x0 + span) - right.y(x0 + span))
    return x0, w0, w1


def run_straight(args: argparse.Namespace) -> dict:
    import numpy as np

    from twin.errors import InputError
    from twin.sources import read_image
    from twin.stages.lanes_geometry import camera_from_vanishing_point, vanishing_point

    root = Path(args.data_dir)
    files = _straight_images(root, args.glob)
    images = [read_image(p) for p in files]
    h, w = images[0].shape[:2]
    intr = straight_intrinsics(args, root, (w, h))
    vps = [vp for vp in (vanishing_point(im, intr) for im in images) if vp is not None]
    if not vps:
        raise InputError("no vanishing point found in the straight-road images")
    vp = np.median(np.array(vps), axis=0)
    cam = camera_from_vanishing_point(intr, vp, args.height)
    yaw = float(np.arctan2(cam.R[1, 2], cam.R[0, 2]))
    print(json.dumps({"vanishing_point": [round(float(vp[0]), 1), round(float(vp[1]), 1)],
                      "pitch": round(cam.pitch, 4), "yaw": round(yaw, 4), "height": args.height,
                      "fx": round(intr.fx, 1), "fy": round(intr.fy, 1)}))
    stage = lane_stage(args.set, track=False)
    save = Path(args.save) if args.save else None
    changes = []
    widths = []
    for p, im in zip(files, images):
        det = stage.detect(im, cam)
        r = straight_width(det.fits, args.span, stage.config.x_min)
        if r is None:
            print(json.dumps({"image": p.name, "ego_lane": "not found",
                              "lanes": [f"{f.side}:{f.coeffs[0]:+.2f}" for f in det.fits]}))
            changes.append(1.0)
            continue
        x0, w0, w1 = r
        ch = abs(w1 - w0) / max(abs(w0), 1e-6)
        changes.append(ch)
        widths.append(w0)
        left = next(f for f in det.fits if f.side == "ego_left")
        right = next(f for f in det.fits if f.side == "ego_right")
        print(json.dumps({"image": p.name, "x_near": round(x0, 2), "width_near": round(w0, 3),
                          "width_far": round(w1, 3), "width_change": round(ch, 4),
                          "left": f"{left.color}:{left.style}", "right": f"{right.color}:{right.style}"}))
        if save is not None:
            _save(save, p.stem, stage, im, cam, det)
    return {"images": len(files), "span_m": args.span,
            "width_change_max": round(float(max(changes)), 4),
            "width_change_mean": round(float(np.mean(changes)), 4),
            "ego_lane_width_m": round(float(np.mean(widths)), 3) if widths else None,
            "pitch": round(cam.pitch, 4)}
