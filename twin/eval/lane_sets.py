"""The official lane benchmarks' layouts and metrics, for ``twin eval lanes DIR``.

**TuSimple** (``DIR/label_data.json``, else ``test_label.json``, else ``label_data_*.json``;
images at ``DIR/raw_file``, any resolution): one JSON object a line with ``raw_file``,
``h_samples`` (image rows) and ``lanes`` (x per row, ``-2`` = no lane there). The metric is
TuSimple's ``LaneEval.bench``: on every ``h_samples`` row a prediction and a ground-truth
lane agree when both are absent or when their x differ by less than ``20 px`` (scaled with
the image width from 1280 px) divided by the cosine of the ground-truth lane's lean; a
lane's accuracy is its best prediction's share of agreeing rows, a lane with less than
85 % is a false negative, ``fp`` counts predictions left over after the matched lanes; with
more than four lanes the worst one is dropped. Ground-truth lanes without a single point
are not lanes and are skipped (the official code would count them as misses).

**OpenLane** (``DIR/lane3d/SEGMENT/ID.json``, images ``DIR/images/SEGMENT/ID.jpg``): the
camera ``intrinsic`` and ``extrinsic`` (Waymo camera frame -> vehicle, camera frame x
forward, y left, z up) and ``lane_lines`` with ``xyz`` (camera frame) and ``visibility``.
The metric is OpenLane's 3D protocol (``eval_3D_lane.py``): lanes are resampled at 100
forward distances 3..103 m, a point matches within 1.5 m (lateral and height), pairs are
assigned by minimum total distance (a pair is valid below 1.5 m on average), a
ground-truth lane is recalled and a prediction is precise when 75 % of its visible points
match; ``x_err_near``/``z_err_near`` average the pairs' errors nearer than 40 m, ``_far``
beyond. Predicted lanes lie on the ground plane (z = 0) and span the stage's reported
points; curbs (categories 20, 21) are ground-truth lanes as in OpenLane.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from twin.errors import InputError
from twin.geometry import Camera, Intrinsics

# ---------------------------------------------------------------------------------------
# TuSimple


@dataclass
class TuSimpleFrame:
    image: Path
    rows: np.ndarray  # h_samples, image rows
    lanes: list[np.ndarray]  # x per row, NaN where absent


TUSIMPLE_LABELS = ("label_data.json", "test_label.json")


def tusimple_label_files(root: Path) -> list[Path]:
    """The label files of a TuSimple folder (empty when it is none)."""
    for name in TUSIMPLE_LABELS:
        if (root / name).is_file():
            return [root / name]
    return sorted(root.glob("label_data_[0-9]*.json"))


def read_tusimple(root: Path, files: list[Path]) -> list[TuSimpleFrame]:
    frames = []
    for f in files:
        for n, line in enumerate(f.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                d = json.loads(line)
                rows = np.asarray(d["h_samples"], np.float64)
                lanes = [np.asarray(x, np.float64) for x in d["lanes"]]
                raw = str(d["raw_file"])
            except (ValueError, KeyError, TypeError):
                raise InputError(f"{f}:{n}: not a TuSimple label line (raw_file, h_samples, lanes)") from None
            if any(len(x) != len(rows) for x in lanes):
                raise InputError(f"{f}:{n}: a lane has not one x per h_samples row")
            lanes = [np.where(x >= 0, x, np.nan) for x in lanes]
            lanes = [x for x in lanes if np.isfinite(x).any()]
            image = root / raw
            if not image.is_file():
                raise InputError(f"{f}:{n}: image {raw} not found under {root}")
            frames.append(TuSimpleFrame(image, rows, lanes))
    return frames


def tusimple_bench(preds: list[np.ndarray], gts: list[np.ndarray], rows: np.ndarray,
                   thresh_px: float = 20.0, pt_thresh: float = 0.85) -> dict:
    """TuSimple's per-frame accuracy, fp and fn (module docstring). Lanes are x per row
    of ``rows``, NaN where absent."""
    accs, fn, matched = [], 0, 0
    p = [np.nan_to_num(x, nan=-100.0) for x in preds]
    for g in gts:
        ok = np.isfinite(g)
        k = np.polyfit(rows[ok], g[ok], 1)[0] if ok.sum() > 1 else 0.0
        th = thresh_px / np.cos(np.arctan(k))
        gg = np.nan_to_num(g, nan=-100.0)
        best = max((float((np.abs(x - gg) < th).mean()) for x in p), default=0.0)
        if best < pt_thresh:
            fn += 1
        else:
            matched += 1
        accs.append(best)
    s = sum(accs)
    if len(gts) > 4:
        s -= min(accs)
        fn = max(0, fn - 1) if fn else 0
    denom = max(min(4, len(gts)), 1)
    return {"accuracy": s / denom, "fp": (len(preds) - matched) / len(preds) if preds else 0.0,
            "fn": fn / denom, "gt": len(gts), "pred": len(preds), "line_acc": accs}


# ---------------------------------------------------------------------------------------
# OpenLane

#: OpenCV camera axes in the Waymo camera frame (x forward, y left, z up)
_WAYMO_FROM_CV = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
Y_SAMPLES = np.linspace(3.0, 103.0, 100, endpoint=False)
DIST_TH, RATIO_TH, NEAR = 1.5, 0.75, 40.0


@dataclass
class OpenLaneFrame:
    image: Path
    K: np.ndarray  # 3x3 intrinsics
    T_ego_cam: np.ndarray  # 4x4, ego origin on the ground straight below the camera
    lanes: list[np.ndarray]  # (N, 3) visible points, ego frame (x forward, y left, z up)

    def camera(self, width: int, height: int) -> Camera:
        K = self.K
        return Camera(Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height), self.T_ego_cam)


def openlane_frames(root: Path) -> list[OpenLaneFrame]:
    files = sorted((root / "lane3d").rglob("*.json"))
    frames = []
    for f in files:
        try:
            d = json.loads(f.read_text())
            K = np.asarray(d["intrinsic"], np.float64)
            E = np.asarray(d["extrinsic"], np.float64)
            lines = d["lane_lines"]
        except (ValueError, KeyError, TypeError):
            raise InputError(f"{f}: not an OpenLane lane3d file (intrinsic, extrinsic, lane_lines)") from None
        if K.shape != (3, 3) or E.shape != (4, 4):
            raise InputError(f"{f}: intrinsic must be 3x3 and extrinsic 4x4")
        seg = f.parent.name
        image = next((p for p in (root / "images" / seg / f"{f.stem}.jpg", root / "images" / seg / f"{f.stem}.png")
                      if p.is_file()), None)
        if image is None:
            raise InputError(f"{f}: no image {seg}/{f.stem}.jpg under {root / 'images'}")
        T = np.eye(4)
        T[:3, :3] = E[:3, :3] @ _WAYMO_FROM_CV
        T[2, 3] = E[2, 3]  # ego origin straight below the camera, as OpenLane's evaluation puts it
        lanes = []
        for ln in lines:
            xyz = np.asarray(ln["xyz"], np.float64)
            vis = np.asarray(ln.get("visibility", np.ones(xyz.shape[1])), np.float64)
            if xyz.ndim != 2 or xyz.shape[0] != 3 or len(vis) != xyz.shape[1]:
                raise InputError(f"{f}: a lane's xyz is not 3xN with one visibility per point")
            pts = (E[:3, :3] @ xyz).T + [0.0, 0.0, E[2, 3]]
            pts = pts[vis > 0.5]
            if len(pts) > 1:
                lanes.append(pts)
        frames.append(OpenLaneFrame(image, K, T, lanes))
    return frames


def _resample(lane: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lateral offset, height and visibility of an ego-frame lane at :data:`Y_SAMPLES`
    forward distances (OpenLane's ``resample_laneline_in_y``: linear, extrapolated, seen
    within the lane's own forward range)."""
    fwd, lat, z = lane[:, 0], -lane[:, 1], lane[:, 2]  # OpenLane's ground frame: x right, y forward
    o = np.argsort(fwd, kind="stable")
    fwd, lat, z = fwd[o], lat[o], z[o]
    fwd, keep = np.unique(fwd, return_index=True)
    lat, z = lat[keep], z[keep]
    if len(fwd) < 2:
        return np.zeros(len(Y_SAMPLES)), np.zeros(len(Y_SAMPLES)), np.zeros(len(Y_SAMPLES), bool)

    def lin(v):
        out = np.interp(Y_SAMPLES, fwd, v)
        lo, hi = Y_SAMPLES < fwd[0], Y_SAMPLES > fwd[-1]
        out[lo] = v[0] + (Y_SAMPLES[lo] - fwd[0]) * (v[1] - v[0]) / (fwd[1] - fwd[0])
        out[hi] = v[-1] + (Y_SAMPLES[hi] - fwd[-1]) * (v[-1] - v[-2]) / (fwd[-1] - fwd[-2])
        return out

    x, zz = lin(lat), lin(z)
    vis = (x >= -10) & (x <= 10) & (Y_SAMPLES >= fwd[0]) & (Y_SAMPLES <= fwd[-1])
    return x, zz, vis


def openlane_bench(preds: list[np.ndarray], gts: list[np.ndarray]) -> dict:
    """OpenLane's per-frame counts and errors (module docstring) of ego-frame lanes."""
    from scipy.optimize import linear_sum_assignment

    gts = [g for g in gts if g[:, 0].min() < Y_SAMPLES[-1] and g[:, 0].max() > Y_SAMPLES[0]]
    gts = [g[np.abs(g[:, 1]) <= 30.0] for g in gts]
    gts = [g for g in gts if len(g) > 1]
    G = [_resample(g) for g in gts]
    P = [_resample(p) for p in preds]
    out = {"gt": len(G), "pred": len(P), "recalled": 0, "precise": 0, "x_near": [], "x_far": [],
           "z_near": [], "z_far": []}
    if not G or not P:
        return out
    near = Y_SAMPLES < NEAR
    cost = np.zeros((len(G), len(P)))
    n_match = np.zeros((len(G), len(P)))
    errs = {}
    for i, (gx, gz, gv) in enumerate(G):
        for j, (px, pz, pv) in enumerate(P):
            dx, dz = np.abs(gx - px), np.abs(gz - pz)
            d = np.hypot(dx, dz)
            d[~(gv & pv)] = DIST_TH
            n_match[i, j] = float((d < DIST_TH).sum())
            cost[i, j] = np.floor(d.sum())
            both = gv & pv
            errs[i, j] = tuple(float(e[both & part].mean()) if (both & part).any() else DIST_TH
                               for part in (near, ~near) for e in (dx, dz))
    for i, j in zip(*linear_sum_assignment(cost)):
        if cost[i, j] >= DIST_TH * len(Y_SAMPLES):
            continue
        if n_match[i, j] / max(G[i][2].sum(), 1) >= RATIO_TH:
            out["recalled"] += 1
        if n_match[i, j] / max(P[j][2].sum(), 1) >= RATIO_TH:
            out["precise"] += 1
        xn, zn, xf, zf = errs[i, j]
        out["x_near"].append(xn)
        out["z_near"].append(zn)
        out["x_far"].append(xf)
        out["z_far"].append(zf)
    return out
