"""``twin eval depth DATA_DIR``: per-object depth against ground truth, box by box.

Boxes come from a pluggable source: the bundled detector (``twin.stages.detect``,
NanoDet) by default, or ``--boxes FILE.jsonl`` with lines
``{"image": "000046_10", "cls": "car", "box": [x1, y1, x2, y2]}`` (``"frame": N``
instead of ``"image"`` matches the number ending the image file name). ``--save-boxes``
writes the boxes used in that format, so a run can be repeated with the same boxes.

The truth of a box is the **median** of the ground-truth depths inside it (at least
``--min-truth`` of them, else the box is skipped). A box whose ground truth holds no
single depth can be skipped with ``--max-truth-spread F`` (interquartile range above
``F`` times the median: a false detection on the road, a box mostly background; counted in
``skipped_spread``; off by default, and too strict for LiDAR truth, which also sees
through windows and around the object). Each estimate's relative error is ``|Z - Z_true| / Z_true``; an
estimate that gives nothing counts as an infinite error.

Layouts (detected from the folder):

- **KITTI 2015** (``image_2/``, ``image_3/``, ``disp_occ_0/``): our stereo depth
  (stage ``stereo``, options with ``--set``) against the ground-truth disparity of the
  same box, both turned to depth with the same ``f·B`` (which then cancels: the relative
  errors are those of the disparities' inverses). Keys ``box_depth_rel_err_median``
  (robust estimate: random pixels inside the box, invalid dropped, sorted, middle part
  averaged), ``center_rel_err_median`` (the centre pixel) and
  ``median_rel_err_median`` (the median of every valid pixel in the box).
- **KITTI raw** (a ``DATE/DRIVE_sync`` folder with ``image_02/data`` and
  ``velodyne_points/data``; calibration ``calib_tracking_format.txt`` or
  ``calib_cam_to_cam.txt`` + ``calib_velo_to_cam.txt`` beside the drive): the monocular
  lifted near-face depth of each road object (the ground point under the midpoint of its
  box's bottom edge, camera height and pitch from calibration, fused with the class
  height cue as the lifting stage does) against the LiDAR points projected into the box. Key ``box_depth_rel_err_median``. Boxes cut
  by the bottom image border, and boxes whose bottom-edge midpoint lies inside another
  road object's box that reaches lower (occluded by a nearer object), are left out:
  their bottom edge is not where they meet the road (``skipped_bottom_cut``,
  ``skipped_occluded``).
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import InputError
from ..vocab import ROAD_CLASSES
from .layouts import detect_layout

HELP = ("object depth per box: robust stereo box depth (KITTI 2015) or monocular ground-plane "
        "range vs LiDAR (KITTI raw)")

KITTI2015_FOCAL, KITTI2015_BASELINE = 721.5377, 0.54  # colour cameras; cancels in the metrics


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data_dir", help="KITTI 2015 stereo folder or a KITTI raw drive folder with velodyne_points/")
    p.add_argument("--boxes", help="JSONL boxes instead of the bundled detector")
    p.add_argument("--save-boxes", help="write the boxes used to this JSONL file")
    p.add_argument("--classes", default=",".join(ROAD_CLASSES),
                   help="comma-separated classes to evaluate (default: %(default)s)")
    p.add_argument("--score", type=float, default=0.35, help="detector score threshold (default: %(default)s)")
    p.add_argument("--samples", type=int, default=256, help="pixels drawn per box (default: %(default)s)")
    p.add_argument("--keep", type=float, default=0.5, help="middle fraction averaged (default: %(default)s)")
    p.add_argument("--min-truth", type=int, default=20,
                   help="ground-truth pixels a box needs to count (default: %(default)s)")
    p.add_argument("--max-truth-spread", type=float, default=0.0,
                   help="skip boxes whose ground-truth IQR exceeds this fraction of its median, "
                        "e.g. 0.15 (default: 0, every box counts)")
    p.add_argument("--set", action="append", default=[], metavar="OPTION=VALUE", help="stereo stage option")
    p.add_argument("--limit", type=int, help="evaluate only the first N images")
    p.add_argument("--ground", choices=("measured", "calibrated"), default="measured",
                   help="KITTI raw: the road plane objects are put on: measured per frame by the ego stage "
                        "from the frame before (the road's homography), or the calibrated one (default: %(default)s)")


# -- box sources -------------------------------------------------------------------------

@dataclass
class Box:
    cls: str
    box: tuple[float, float, float, float]
    score: float = 1.0


BoxSource = Callable[[str, np.ndarray], list[Box]]
"""``boxes(image_name, image_bgr) -> boxes``: the image name is its file stem."""


def detector_boxes(score_threshold: float = 0.35) -> BoxSource:
    """The bundled detector (NanoDet through the detect stage), loaded on first use."""
    from twin.stages.detect import Detect, DetectConfig

    det = Detect(DetectConfig(score_threshold=score_threshold))

    def boxes(name: str, image: np.ndarray) -> list[Box]:
        d = det.detect(image)
        return [Box(c, tuple(float(x) for x in b), float(s))
                for b, s, c in zip(d.xyxy.tolist(), d.score.tolist(), d.cls.tolist())]

    return boxes


def _stem_number(name: str) -> int | None:
    import re

    m = re.search(r"(\d+)$", name)
    return int(m.group(1)) if m else None


def jsonl_boxes(path: str | Path) -> BoxSource:
    """Boxes from JSONL lines ``{"image": STEM | "frame": N, "cls", "box", ["score"]}``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"boxes file not found: {path}")
    by_image: dict[str, list[Box]] = {}
    by_frame: dict[int, list[Box]] = {}
    for n, line in enumerate(path.read_text().splitlines()):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
            b = Box(str(d["cls"]), tuple(float(x) for x in d["box"]), float(d.get("score", 1.0)))
            if len(b.box) != 4:
                raise ValueError
            if "image" in d:
                by_image.setdefault(str(d["image"]), []).append(b)
            else:
                by_frame.setdefault(int(d["frame"]), []).append(b)
        except (ValueError, KeyError, TypeError):
            raise InputError(f"{path}:{n + 1}: expected {{\"image\" or \"frame\", \"cls\", "
                             "\"box\": [x1, y1, x2, y2]}") from None

    def boxes(name: str, image: np.ndarray) -> list[Box]:
        if name in by_image:
            return by_image[name]
        k = _stem_number(name)
        return by_frame.get(k, []) if k is not None else []

    return boxes


# -- ground truth --------------------------------------------------------------------------

def sparse_depth_image(uv: np.ndarray, z: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A depth image (NaN elsewhere) from points at pixels ``uv`` with depths ``z``; the
    nearest point wins where several fall on one pixel."""
    h, w = shape
    u = np.floor(uv[:, 0] + 0.5).astype(np.int64)
    v = np.floor(uv[:, 1] + 0.5).astype(np.int64)
    ok = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h) & np.isfinite(z)
    u, v, z = u[ok], v[ok], z[ok]
    order = np.argsort(-z, kind="stable")  # far first, near written last
    img = np.full((h, w), np.nan, np.float32)
    img[v[order], u[order]] = z[order]
    return img


def velodyne_projection(calib_dir: Path) -> tuple[np.ndarray, Path]:
    """``(3, 4)`` matrix taking homogeneous Velodyne points to camera-2 pixels·depth
    (``P2 · R_rect · Tr_velo_cam``), and the calibration file it came from."""
    from twin.calib import read_kv

    tf = calib_dir / "calib_tracking_format.txt"
    if tf.is_file():
        kv = read_kv(tf)
        try:
            P, R, Tr = kv["P2"].reshape(3, 4), kv["R_rect"].reshape(3, 3), kv["Tr_velo_cam"].reshape(3, 4)
        except (KeyError, ValueError):
            raise InputError(f"{tf}: needs P2, R_rect and Tr_velo_cam") from None
        src = tf
    else:
        c2c, v2c = calib_dir / "calib_cam_to_cam.txt", calib_dir / "calib_velo_to_cam.txt"
        if not (c2c.is_file() and v2c.is_file()):
            raise InputError(f"{calib_dir}: no calib_tracking_format.txt nor "
                             "calib_cam_to_cam.txt + calib_velo_to_cam.txt")
        a, b = read_kv(c2c), read_kv(v2c)
        try:
            P, R = a["P_rect_02"].reshape(3, 4), a["R_rect_00"].reshape(3, 3)
            Tr = np.column_stack((b["R"].reshape(3, 3), b["T"].reshape(3)))
        except (KeyError, ValueError):
            raise InputError(f"{calib_dir}: malformed KITTI raw calibration") from None
        src = c2c
    R4 = np.eye(4)
    R4[:3, :3] = R
    T4 = np.vstack((Tr, [0, 0, 0, 1]))
    return P @ R4 @ T4, src


def lidar_depth_image(scan: np.ndarray, proj: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Camera-2 depth image of a Velodyne scan ``(N, >=3)`` (NaN where no point)."""
    p = np.column_stack((scan[:, :3].astype(np.float64), np.ones(len(scan))))
    q = p @ proj.T
    z = q[:, 2]
    front = z > 0.5
    uv = q[front, :2] / z[front, None]
    return sparse_depth_image(uv, z[front], shape)


def box_truth(truth: np.ndarray, box, min_pixels: int) -> tuple[float, float]:
    """Median ground-truth depth inside the box and its spread (interquartile range over
    the median); NaNs with fewer than ``min_pixels`` known pixels."""
    from twin.stages.box_depth import box_pixel_range

    r = box_pixel_range(box, truth.shape)
    if r is None:
        return float("nan"), float("nan")
    u0, v0, u1, v1 = r
    z = truth[v0:v1, u0:u1]
    z = z[np.isfinite(z) & (z > 0)]
    if z.size < max(min_pixels, 1):
        return float("nan"), float("nan")
    q1, q2, q3 = np.percentile(z, [25, 50, 75])
    return float(q2), float((q3 - q1) / q2)


# -- metrics -------------------------------------------------------------------------------

def rel_errors(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``|est - truth| / truth``; inf where the estimate is missing."""
    est, truth = np.asarray(est, np.float64), np.asarray(truth, np.float64)
    err = np.abs(est - truth) / truth
    return np.where(np.isfinite(est), err, np.inf)


def summarise(records: list[dict], variants: dict[str, str]) -> dict:
    """Median / mean relative error and missing count of each variant (key -> prefix)."""
    out: dict = {"boxes": len(records)}
    truth = np.array([r["truth"] for r in records], np.float64)
    for key, prefix in variants.items():
        est = np.array([r[key] for r in records], np.float64)
        err = rel_errors(est, truth) if len(records) else np.zeros(0)
        fin = err[np.isfinite(err)]
        out[f"{prefix}_rel_err_median"] = round(float(np.median(err)), 5) if len(err) else None
        out[f"{prefix}_rel_err_mean"] = round(float(fin.mean()), 5) if len(fin) else None
        out[f"{prefix}_missing"] = int(np.sum(~np.isfinite(err)))
    counts: dict[str, int] = {}
    for r in records:
        counts[r["cls"]] = counts.get(r["cls"], 0) + 1
    out["classes"] = dict(sorted(counts.items()))
    return out


# -- layouts -------------------------------------------------------------------------------

def _read(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"cannot decode image: {path}")
    return img


def evaluate_stereo_boxes(pairs, boxes_for: BoxSource, classes: set[str], stereo_set: list[str],
                          samples: int = 256, keep: float = 0.5, min_truth: int = 20,
                          max_spread: float = 0.0, focal: float = KITTI2015_FOCAL, baseline: float = KITTI2015_BASELINE,
                          used: list | None = None, skipped: dict | None = None) -> list[dict]:
    """Records of every box with enough ground truth: robust / centre / median stereo depth.
    ``pairs``: ``(name, left, right, truth disparity)`` arrays."""
    from twin.stages.box_depth import center_depth, median_box_depth, robust_box_depth, surface_depth
    from twin.stages.stereo import Matcher, depth_from_disparity

    from .stereo import stereo_config

    cfg = stereo_config(stereo_set)
    records: list[dict] = []
    matcher = None
    for name, left, right, gt_disp in pairs:
        if matcher is None:
            matcher = Matcher(cfg, left.shape[1])
        disp = matcher.compute(left, right, cfg.scale)
        depth = depth_from_disparity(disp, focal, baseline)
        truth = depth_from_disparity(gt_disp, focal, baseline)
        for i, b in enumerate(boxes_for(name, left)):
            if used is not None:
                used.append({"image": name, "cls": b.cls, "score": round(b.score, 4),
                             "box": [round(x, 2) for x in b.box]})
            if b.cls not in classes:
                continue
            t, spread = box_truth(truth, b.box, min_truth)
            if not math.isfinite(t):
                continue
            if max_spread > 0 and spread > max_spread:
                if skipped is not None:
                    skipped["spread"] = skipped.get("spread", 0) + 1
                continue
            records.append({"image": name, "cls": b.cls, "box": b.box, "truth": t, "spread": spread,
                            "robust": robust_box_depth(depth, b.box, samples, keep, rng=i),
                            "surface": surface_depth(depth, b.box, samples, keep, rng=i),
                            "center": center_depth(depth, b.box),
                            "median": median_box_depth(depth, b.box)})
    return records


def evaluate_kitti2015(root: Path, args: argparse.Namespace, boxes_for: BoxSource, used: list) -> dict:
    from .stereo import kitti_pairs, read_kitti_disparity

    def pairs():
        for name, lp, rp, gp in kitti_pairs(root)[:args.limit]:
            yield name, _read(lp), _read(rp), read_kitti_disparity(gp)

    skipped: dict = {}
    recs = evaluate_stereo_boxes(pairs(), boxes_for, _classes(args), args.set, args.samples, args.keep,
                                 args.min_truth, args.max_truth_spread, used=used, skipped=skipped)
    out = {"layout": "kitti2015"} | summarise(recs, {"robust": "box_depth", "surface": "surface",
                                                     "center": "center", "median": "median"})
    out["skipped_spread"] = skipped.get("spread", 0)
    return out


def evaluate_kitti_raw(root: Path, args: argparse.Namespace, boxes_for: BoxSource, used: list) -> dict:
    from twin.calib import load as load_calib
    from twin.lifting import height_sigmas, lift_ground, occluded_bottom, plane_pitch_sigma, size_priors
    from twin.stages.lift import LiftConfig

    proj, cal_file = velodyne_projection(root.parent)
    images = sorted((root / "image_02" / "data").glob("*.png"))
    scans = root / "velodyne_points" / "data"
    frames = [(p, scans / f"{p.stem}.bin") for p in images if (scans / f"{p.stem}.bin").is_file()][:args.limit]
    if not frames:
        raise InputError(f"{root}: no frame has both image_02/data/*.png and velodyne_points/data/*.bin")
    classes = _classes(args)
    records: list[dict] = []
    cut = occluded = spread_skips = 0
    camera = None
    planes = measured_ground(root, {p.stem for p, _ in frames}, boxes_for) if args.ground == "measured" else {}
    for img_path, scan_path in frames:
        image = _read(img_path)
        h, w = image.shape[:2]
        if camera is None:
            camera = load_calib(cal_file, w, h).camera
        scan = np.fromfile(scan_path, dtype=np.float32)
        if scan.size % 4:
            raise InputError(f"{scan_path}: not a float32 x y z r Velodyne scan")
        truth = lidar_depth_image(scan.reshape(-1, 4), proj, (h, w))
        bxs = boxes_for(img_path.stem, image)
        for b in bxs:
            used.append({"image": img_path.stem, "cls": b.cls, "score": round(b.score, 4),
                         "box": [round(x, 2) for x in b.box]})
        bxs = [b for b in bxs if b.cls in classes]
        if not bxs:
            continue
        arr = np.array([b.box for b in bxs])
        # the lifting stage's near-face depth: ground plane and class height, fused
        plane = planes.get(img_path.stem)
        cls = [b.cls for b in bxs]
        # a drive, not stills: no pitch pooled from the frame's vehicles (as the lift stage)
        lc = LiftConfig()
        pitch_sigma = plane_pitch_sigma(plane.pitch_sigma if plane else None, lc.pitch_sigma, lc.pitch_spread)
        lifted = lift_ground(plane.camera if plane else camera, arr, size_priors(cls), arr[:, 3] >= h - 2,
                             pitch_sigma=pitch_sigma, height_sigma=height_sigmas(cls))
        z = lifted["near_depth"]
        ok = np.isfinite(z) & (z > 0)
        occ = occluded_bottom(arr)
        for b, zi, oki, oc in zip(bxs, z, ok, occ):
            if b.box[3] >= h - 2:
                cut += 1
                continue
            if oc:
                occluded += 1
                continue
            t, spread = box_truth(truth, b.box, args.min_truth)
            if not math.isfinite(t):
                continue
            if args.max_truth_spread > 0 and spread > args.max_truth_spread:
                spread_skips += 1
                continue
            records.append({"image": img_path.stem, "cls": b.cls, "box": b.box, "truth": t, "spread": spread,
                            "ground": float(zi) if oki else float("nan")})
    out = {"layout": "kitti-raw", "frames": len(frames), "ground": args.ground,
           "measured_ground_frames": len(planes)} | summarise(records, {"ground": "box_depth"})
    out |= {"skipped_bottom_cut": cut, "skipped_occluded": occluded, "skipped_spread": spread_skips}
    return out


def measured_ground(root: Path, stems: set[str], boxes_for: BoxSource) -> dict:
    """The road plane under the ego at each frame named in ``stems``, as the ego stage
    measures it (mono: the road's homography from the frame before, smoothed over the
    drive; the objects' boxes left out): frame stem -> :class:`twin.products.GroundPlane`;
    a frame without a measure (the first, or one after a gap) is absent."""
    from twin.calibrate import road_planes
    from twin.sources import open_source
    from twin.stages.ego import Ego, EgoConfig

    source = open_source(root)
    source.choose_ego("images")
    stem = [p.stem for p in source.left]
    last = max((i for i, s in enumerate(stem) if s in stems), default=-1)

    def objects(f) -> list[dict]:
        return [{"box": dict(zip(("x1", "y1", "x2", "y2"), map(float, b.box)))} for b in boxes_for(stem[f.index], f.image)]

    planes = road_planes(source, Ego(EgoConfig(method="mono")), objects, last) if last >= 0 else {}
    return {stem[i]: p for i, p in planes.items() if stem[i] in stems}


def _classes(args: argparse.Namespace) -> set[str]:
    return {c.strip() for c in args.classes.split(",") if c.strip()}


def run(args: argparse.Namespace) -> dict:
    layout, root = detect_layout(Path(args.data_dir), ("kitti2015", "kitti-raw"))
    if args.limit is not None and args.limit < 1:
        raise InputError("--limit must be at least 1")
    if not 0 < args.keep <= 1:
        raise InputError("--keep must be in (0, 1]")
    boxes_for = jsonl_boxes(args.boxes) if args.boxes else detector_boxes(args.score)
    used: list[dict] = []
    if layout == "kitti2015":
        out = evaluate_kitti2015(root, args, boxes_for, used)
    else:
        out = evaluate_kitti_raw(root, args, boxes_for, used)
    out["box_source"] = "file" if args.boxes else "nanodet"
    if args.save_boxes:
        from ..io import atomic_write_text

        atomic_write_text(args.save_boxes, "".join(json.dumps(u, sort_keys=True) + "\n" for u in used))
    return out
