"""``twin eval lane-stability RUN``: how plausible a run's lanes are, without ground truth.

Read from the run's scene frames (``RUN/frames/*.json``, or ``truth/`` of a synthetic
sequence), in the ego frame (x forward, y left, metres):

- ``lanes_per_frame_max``: the most lanes one frame reports;
- ``new_ids_per_100_frames``: distinct lane ids per 100 frames (a stable lane keeps its id,
  so a road of four lines driven for any length gives about four);
- ``through_vehicles``: the share of placed vehicles (car, truck, bus with a centre) within
  ``--range`` m whose middle half (half the length and half the width of the box around
  its centre, with its yaw, in the bird's-eye view) a lane line runs through;
- ``crossings``: pairs of lanes of one frame that cross (their lateral order changes over
  the forward range they share), summed over the run.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

HELP = "plausibility of a run's lanes (lanes per frame, new ids, lanes through vehicles, crossings); no ground truth"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", help="run folder (frames/*.json) written by 'twin run'")
    p.add_argument("--range", type=float, default=40.0, help="vehicles nearer than this count, m (default: %(default)s)")


def through_box(points: np.ndarray, center, size, yaw: float | None) -> bool:
    """Whether a lane polyline (``(N, 2)`` ego x, y) enters the middle half of a box."""
    c, s = np.cos(yaw or 0.0), np.sin(yaw or 0.0)
    d = points[:, :2] - np.asarray(center[:2])
    # box frame: along the heading and across it; the polyline sampled densely enough
    # that a 0.5 m wide half-box cannot slip between two samples
    seg = np.linalg.norm(np.diff(d, axis=0), axis=1)
    n = np.maximum(1, np.ceil(seg / 0.1)).astype(int)
    t = np.concatenate([np.linspace(0, 1, k, endpoint=False) for k in n] + [[1.0]])
    i = np.concatenate([np.full(k, j) for j, k in enumerate(n)] + [[len(d) - 2]])
    dense = d[i] + t[:, None] * (d[np.minimum(i + 1, len(d) - 1)] - d[i])
    along = dense[:, 0] * c + dense[:, 1] * s
    across = -dense[:, 0] * s + dense[:, 1] * c
    return bool(((np.abs(along) <= size[0] / 4) & (np.abs(across) <= size[1] / 4)).any())


def crossing(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two lane polylines (``(N, 2)`` ego x, y, x increasing) swap sides over the
    forward range they share."""
    lo, hi = max(a[0, 0], b[0, 0]), min(a[-1, 0], b[-1, 0])
    if hi - lo < 1.0:
        return False
    xs = np.linspace(lo, hi, 50)
    d = np.interp(xs, a[:, 0], a[:, 1]) - np.interp(xs, b[:, 0], b[:, 1])
    return bool(d.max() > 0.05 and d.min() < -0.05)


def run(args: argparse.Namespace) -> dict:
    from twin.errors import InputError
    from twin.schema import load_frame
    from twin.vocab import VEHICLES

    root = Path(args.run_dir)
    frames_dir = next((root / d for d in ("frames", "truth") if any((root / d).glob("*.json"))), None)
    if frames_dir is None:
        raise InputError(f"{root} holds no scene frames (frames/*.json)")
    paths = sorted(p for p in frames_dir.glob("*.json") if not p.name.startswith("."))
    ids: set[int] = set()
    per_frame, vehicles, through, crossings = [], 0, 0, 0
    for p in paths:
        try:
            f = load_frame(p)
        except ValueError as e:
            raise InputError(f"{p} is not a valid scene frame: {str(e).splitlines()[0]}") from None
        lines = [np.asarray(ln.points, np.float64)[:, :2] for ln in f.lanes if len(ln.points) >= 2]
        lines = [ln[np.argsort(ln[:, 0], kind="stable")] for ln in lines]
        per_frame.append(len(f.lanes))
        ids.update(ln.id for ln in f.lanes if ln.id is not None)
        for o in f.objects:
            if o.cls not in VEHICLES or o.center is None or o.size is None:
                continue
            if np.hypot(o.center[0], o.center[1]) > args.range:
                continue
            vehicles += 1
            through += any(through_box(ln, o.center, o.size, o.yaw) for ln in lines)
        crossings += sum(crossing(a, b) for i, a in enumerate(lines) for b in lines[i + 1:])
    n = len(paths)
    return {"frames": n, "lanes_per_frame_max": max(per_frame, default=0),
            "lanes_per_frame_mean": round(float(np.mean(per_frame)), 2) if per_frame else 0.0,
            "lane_ids": len(ids), "new_ids_per_100_frames": round(100.0 * len(ids) / max(n, 1), 2),
            "vehicles": vehicles, "through_vehicles": round(through / vehicles, 4) if vehicles else 0.0,
            "crossings": int(crossings)}
