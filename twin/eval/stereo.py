"""``twin eval stereo DATA_DIR``: disparity accuracy of the stereo stage.

Layouts (detected from the folder):

- **KITTI 2015** (``image_2/``, ``image_3/``, ``disp_occ_0/`` holding ``NNNNNN_10.png``,
  or its ``training/`` parent): the devkit's metrics. Pixels the method leaves unknown
  are first filled as the devkit does (each row's gaps take the smaller, i.e. farther,
  of the two neighbouring disparities; borders extend the nearest value), then over the
  ground-truth pixels: ``d1_all`` = fraction with error > 3 px and > 5 % of the true
  disparity, ``epe`` = mean absolute error (px), ``density`` = fraction of them the
  method estimated before filling. Averaged over the pairs.
- **Middlebury 2014** (a scene folder with ``im0.png``, ``im1.png``, ``disp0GT.pfm``,
  ``calib.txt``, ``mask0nocc.png``, or a folder of such scenes): over the non-occluded
  pixels with known ground truth (``mask0nocc == 255``, finite ``disp0GT``), after the
  same hole filling: ``bad2`` = fraction with error > 2 px at the resolution of the given
  images (the trainingQ images are quarter size), ``epe``. The search range comes from
  ``ndisp`` in calib.txt, and matching runs at full resolution unless ``--set scale=..``
  says otherwise (half-resolution matching loses accuracy on these small images).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

from ..errors import InputError
from .layouts import detect_layout

HELP = "stereo disparity accuracy on KITTI 2015 (d1_all, epe, density) or Middlebury 2014 (bad2, epe)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data_dir", help="KITTI 2015 folder (image_2/ image_3/ disp_occ_0/) or a Middlebury "
                                    "2014 scene folder (im0.png im1.png disp0GT.pfm) or a folder of scenes")
    p.add_argument("--set", action="append", default=[], metavar="OPTION=VALUE",
                   help="stereo stage option, e.g. --set scale=1 --set wls=true")
    p.add_argument("--limit", type=int, help="evaluate only the first N pairs")


# -- file readers ------------------------------------------------------------------------

def read_pfm(path: str | Path) -> np.ndarray:
    """A single-channel PFM image as float32, top row first (inf stays inf)."""
    path = Path(path)
    with open(path, "rb") as f:
        kind = f.readline().strip()
        if kind not in (b"Pf", b"PF"):
            raise InputError(f"{path}: not a PFM file")
        try:
            w, h = (int(x) for x in f.readline().split())
            scale = float(f.readline())
        except ValueError:
            raise InputError(f"{path}: malformed PFM header") from None
        ch = 3 if kind == b"PF" else 1
        data = np.frombuffer(f.read(), dtype="<f4" if scale < 0 else ">f4")
    if data.size != w * h * ch:
        raise InputError(f"{path}: PFM holds {data.size} values, expected {w * h * ch}")
    img = data.reshape(h, w, ch)[::-1]  # PFM rows run bottom to top
    return np.ascontiguousarray(img[..., 0] if ch == 1 else img, dtype=np.float32)


def read_kitti_disparity(path: str | Path) -> np.ndarray:
    """KITTI disparity PNG (uint16 / 256) as float32, NaN where 0 (no ground truth)."""
    import cv2

    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
        raise InputError(f"{path}: not a KITTI uint16 disparity image")
    d = raw.astype(np.float32) / 256.0
    d[raw == 0] = np.nan
    return d


def read_middlebury_calib(path: str | Path) -> dict[str, float]:
    """``calib.txt``: f (px, from cam0), cx, cy, baseline (m), doffs (px), ndisp, width, height."""
    path = Path(path)
    kv: dict[str, str] = {}
    for line in path.read_text().splitlines():
        if "=" in line:
            k, v = line.split("=", 1)
            kv[k.strip()] = v.strip()
    try:
        cam0 = [float(x) for x in kv["cam0"].strip("[]").replace(";", " ").split()]
        return {"f": cam0[0], "cx": cam0[2], "cy": cam0[5], "baseline": float(kv["baseline"]) / 1000.0,
                "doffs": float(kv.get("doffs", 0.0)), "ndisp": float(kv.get("ndisp", 0) or 0),
                "width": int(kv.get("width", 0) or 0), "height": int(kv.get("height", 0) or 0)}
    except (KeyError, ValueError, IndexError):
        raise InputError(f"{path}: malformed Middlebury calib.txt") from None


# -- protocol ------------------------------------------------------------------------------

def fill_background(disparity: np.ndarray) -> np.ndarray:
    """The KITTI devkit's ``interpolateBackground``: within each row a run of unknown
    (non-finite or <= 0) pixels between two known ones takes the smaller of them; runs at
    the row ends take the nearest known value; rows with none known take their column's
    nearest known value above or below. All-unknown input returns zeros."""
    d = np.asarray(disparity, dtype=np.float32)
    valid = np.isfinite(d) & (d > 0)
    if not valid.any():
        return np.zeros_like(d)
    h, w = d.shape
    cols = np.broadcast_to(np.arange(w), (h, w))
    prev = np.maximum.accumulate(np.where(valid, cols, -1), axis=1)
    nxt = np.minimum.accumulate(np.where(valid, cols, w)[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(h)[:, None]
    pv = np.where(prev >= 0, d[rows, np.clip(prev, 0, w - 1)], np.inf)
    nv = np.where(nxt < w, d[rows, np.clip(nxt, 0, w - 1)], np.inf)
    out = np.where(valid, d, np.minimum(pv, nv))
    empty = ~valid.any(axis=1)
    if empty.any():  # whole rows unknown: extend the nearest row that has values
        good = np.flatnonzero(~empty)
        nearest = good[np.clip(np.searchsorted(good, np.arange(h)), 0, len(good) - 1)]
        below = good[np.clip(np.searchsorted(good, np.arange(h)) - 1, 0, len(good) - 1)]
        pick = np.where(np.abs(nearest - np.arange(h)) <= np.abs(below - np.arange(h)), nearest, below)
        out[empty] = out[pick[empty]]
    return out.astype(np.float32)


def kitti_metrics(estimate: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """d1_all, epe and density of one estimate against KITTI ground truth (NaN = none)."""
    gt = np.isfinite(truth) & (truth > 0)
    if not gt.any():
        raise InputError("ground truth has no valid pixel")
    est_valid = np.isfinite(estimate) & (estimate > 0)
    filled = fill_background(estimate)
    err = np.abs(filled[gt] - truth[gt])
    bad = (err > 3.0) & (err > 0.05 * truth[gt])
    return {"d1_all": float(bad.mean()), "epe": float(err.mean()), "density": float(est_valid[gt].mean())}


def middlebury_metrics(estimate: np.ndarray, truth: np.ndarray, nonocc: np.ndarray,
                       threshold: float = 2.0) -> dict[str, float]:
    """bad2 (error > ``threshold`` px), epe and density over non-occluded known pixels."""
    gt = nonocc & np.isfinite(truth)
    if not gt.any():
        raise InputError("ground truth has no valid non-occluded pixel")
    est_valid = np.isfinite(estimate) & (estimate > 0)
    filled = fill_background(estimate)
    err = np.abs(filled[gt] - truth[gt])
    return {"bad2": float((err > threshold).mean()), "epe": float(err.mean()),
            "density": float(est_valid[gt].mean())}


# -- layouts -------------------------------------------------------------------------------

def kitti_pairs(root: Path) -> list[tuple[str, Path, Path, Path]]:
    """``(name, left, right, ground truth)`` of every pair with ground truth."""
    out = []
    for gt in sorted((root / "disp_occ_0").glob("*.png")):
        left, right = root / "image_2" / gt.name, root / "image_3" / gt.name
        if left.is_file() and right.is_file():
            out.append((gt.stem, left, right, gt))
    if not out:
        raise InputError(f"{root}: no pair in image_2/ image_3/ has ground truth in disp_occ_0/")
    return out


def middlebury_scenes(root: Path) -> list[Path]:
    if (root / "im0.png").is_file():
        return [root]
    scenes = sorted(q for q in root.iterdir() if q.is_dir() and (q / "im0.png").is_file()
                    and (q / "disp0GT.pfm").is_file())
    if not scenes:
        raise InputError(f"{root}: no Middlebury scene folders")
    return scenes


def stereo_config(overrides: list[str], defaults: dict[str, str] | None = None):
    from twin.stages.stereo import StereoConfig
    from twin.stage import make_config

    values = dict(defaults or {})
    for item in overrides:
        if "=" not in item:
            raise InputError(f"--set takes OPTION=VALUE, got '{item}'")
        k, v = item.split("=", 1)
        values[k.strip()] = v.strip()
    try:
        return make_config(StereoConfig, values)
    except ValueError as e:
        raise InputError(f"stereo option: {e}") from None


def _read(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"cannot decode image: {path}")
    return img


def _mean(rows: list[dict], key: str) -> float:
    return float(np.mean([r[key] for r in rows]))


def evaluate_kitti(root: Path, overrides: list[str], limit: int | None = None) -> dict:
    from twin.stages.stereo import Matcher

    cfg = stereo_config(overrides)
    pairs = kitti_pairs(root)[:limit]
    rows, ms = [], []
    matcher, matcher_width = None, None
    for name, lp, rp, gp in pairs:
        left, right, gt = _read(lp), _read(rp), read_kitti_disparity(gp)
        if matcher is None or matcher_width != left.shape[1]:
            matcher, matcher_width = Matcher(cfg, left.shape[1]), left.shape[1]
        t0 = time.perf_counter()
        disp = matcher.compute(left, right, cfg.scale)
        ms.append((time.perf_counter() - t0) * 1e3)
        if disp.shape != gt.shape:
            raise InputError(f"{gp}: ground truth is {gt.shape[1]}x{gt.shape[0]}, "
                             f"images {disp.shape[1]}x{disp.shape[0]}")
        rows.append(kitti_metrics(disp, gt) | {"pair": name})
    return {"layout": "kitti2015", "pairs": len(rows), "d1_all": round(_mean(rows, "d1_all"), 5),
            "epe": round(_mean(rows, "epe"), 4), "density": round(_mean(rows, "density"), 4),
            "match_ms_mean": round(float(np.mean(ms)), 1), "scale": cfg.scale, "wls": cfg.wls}


def evaluate_middlebury(root: Path, overrides: list[str], limit: int | None = None) -> dict:
    import cv2

    from twin.stages.stereo import Matcher

    rows, ms = [], []
    cfg = None
    for scene in middlebury_scenes(root)[:limit]:
        cal = read_middlebury_calib(scene / "calib.txt")
        defaults = {"scale": "1"}
        if cal["ndisp"] > 0:
            defaults["num_disparities"] = str(int(math.ceil(cal["ndisp"] / 16.0) * 16))
        cfg = stereo_config(overrides, defaults)
        left, right = _read(scene / "im0.png"), _read(scene / "im1.png")
        gt = read_pfm(scene / "disp0GT.pfm")
        mask_path = scene / "mask0nocc.png"
        nonocc = (cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE) == 255) if mask_path.is_file() \
            else np.ones(gt.shape, bool)
        t0 = time.perf_counter()
        disp = Matcher(cfg, left.shape[1]).compute(left, right, cfg.scale)
        ms.append((time.perf_counter() - t0) * 1e3)
        if disp.shape != gt.shape or nonocc.shape != gt.shape:
            raise InputError(f"{scene}: images, disp0GT.pfm and mask0nocc.png differ in size")
        rows.append(middlebury_metrics(disp, gt, nonocc) | {"scene": scene.name})
    out = {"layout": "middlebury", "pairs": len(rows), "bad2": round(_mean(rows, "bad2"), 5),
           "epe": round(_mean(rows, "epe"), 4), "density": round(_mean(rows, "density"), 4),
           "match_ms_mean": round(float(np.mean(ms)), 1), "scale": cfg.scale, "wls": cfg.wls}
    if len(rows) > 1:
        out["per_scene"] = {r["scene"]: round(r["bad2"], 5) for r in rows}
    return out


def run(args: argparse.Namespace) -> dict:
    layout, root = detect_layout(Path(args.data_dir), ("kitti2015", "middlebury"))
    if args.limit is not None and args.limit < 1:
        raise InputError("--limit must be at least 1")
    if layout == "kitti2015":
        return evaluate_kitti(root, args.set, args.limit)
    return evaluate_middlebury(root, args.set, args.limit)
