"""Stereo stage time per rectified pair (ms), on real pairs from a data folder.

    python benchmarks/bench_stereo.py DATA_DIR [--repeats 20] [--set scale=1 ...]

DATA_DIR is a KITTI 2015 folder (image_2/ image_3/), a KITTI odometry sequence
(image_2/ image_3/) or any folder with left/ and right/ images. Images are decoded before
timing. Prints, per configuration, the disparity alone (matching) and the whole stage
(disparity, depth, point cloud, debug images) as median and best ms per pair, with the
machine's load average and the stage's CPU time (all threads together: on a busy
machine the best wall time is the better guide to an idle one); not a test (timings depend on the machine and its load).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import cv2
import numpy as np

from twin.calib import Calibration
from twin.geometry import Camera, Intrinsics
from twin.stage import Context, FrameInput, make_config
from twin.stages.stereo import Stereo, StereoConfig


def pairs(root: Path, limit: int) -> list[tuple[np.ndarray, np.ndarray]]:
    for left_dir, right_dir in (("image_2", "image_3"), ("left", "right"), ("training/image_2", "training/image_3")):
        ld, rd = root / left_dir, root / right_dir
        if ld.is_dir() and rd.is_dir():
            names = sorted(p.name for p in ld.iterdir() if p.suffix.lower() == ".png" and (rd / p.name).is_file())
            out = [(cv2.imread(str(ld / n)), cv2.imread(str(rd / n))) for n in names[:limit]]
            if out:
                return out
    raise SystemExit(f"{root}: no left/right pairs (image_2/ image_3/ or left/ right/)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data_dir")
    ap.add_argument("--repeats", type=int, default=20, help="timed runs per pair")
    ap.add_argument("--pairs", type=int, default=3, help="pairs used from the folder")
    ap.add_argument("--set", action="append", default=[], metavar="OPTION=VALUE", help="stereo option")
    args = ap.parse_args()
    data = pairs(Path(args.data_dir), args.pairs)
    h, w = data[0][0].shape[:2]
    # KITTI-like rig; the numbers do not change the work done
    cal = Calibration(Camera.mounted(Intrinsics(721.5, 721.5, w / 2, h / 2, w, h), 1.65), 0.54)
    cfg = make_config(StereoConfig, dict(s.split("=", 1) for s in args.set))
    stage = Stereo(cfg)
    m = stage.matcher(w)
    match, whole, cpu = [], [], []
    for left, right in data:
        stage.compute(left, right, cal)  # warm-up
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            m.compute(left, right, cfg.scale)
            match.append((time.perf_counter() - t0) * 1e3)
            f = FrameInput(0, 0.0, cal, load_image=lambda: left, load_right=lambda: right)
            f.image, f.right  # decoded (here: given) before timing, as the runner's cache does
            t0, c0 = time.perf_counter(), time.process_time()
            stage.process(Context(f))
            whole.append((time.perf_counter() - t0) * 1e3)
            cpu.append((time.process_time() - c0) * 1e3)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    opts = ", ".join(args.set) or "defaults"
    print(f"stereo {w}x{h}, {len(data)} pairs x {args.repeats}, {opts}, cv2 threads {cv2.getNumThreads()}, "
          f"load {load:.2f} on {os.cpu_count()} cores")
    print(f"  disparity : median {statistics.median(match):6.1f} ms/pair, best {min(match):6.1f}")
    print(f"  stage     : median {statistics.median(whole):6.1f} ms/pair, best {min(whole):6.1f}, "
          f"CPU time median {statistics.median(cpu):6.1f} ms/pair (all threads)")


if __name__ == "__main__":
    main()
