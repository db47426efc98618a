"""Ego stage time per frame (ms) on real frames: monocular (the road's homography) and,
where the source has right images, stereo odometry.

    python benchmarks/bench_ego.py DATA_DIR [--repeats 5] [--pairs 9] [--first 0] [--method mono]
                                   [--calib CALIB.yaml] [--fps FPS]

DATA_DIR is a KITTI odometry sequence (e.g. ../shared/data/kitti-odometry/sequences/02,
1241x376) or any source ``twin run`` opens (``--calib``/``--fps`` as for ``twin run``;
e.g. the Tesla front camera from ``--first 20``, where the road's corners fail and the
direct road alignment measures). Frames are decoded before timing; the stage
runs over the sequence as in a run (each frame starts from the last one's homography;
the first pair, which searches for its start, is reported apart as ``start``).

Prints the median ms over all pair timings, the "uncontended" ms (median over the pairs
of each pair's fastest repeat: on a shared host slower repeats of the same work measure
other processes) and the best, with the load average. Not a test.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path


def main() -> None:
    from twin.sources import open_source
    from twin.stage import Context
    from twin.stages.ego import Ego, EgoConfig

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data_dir")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--pairs", type=int, default=9)
    ap.add_argument("--first", type=int, default=0, help="first frame")
    ap.add_argument("--method", default="mono", choices=("mono", "stereo"))
    ap.add_argument("--calib", type=Path)
    ap.add_argument("--fps", type=float)
    args = ap.parse_args()

    src = open_source(Path(args.data_dir), calib_file=args.calib, fps=args.fps)
    n = min(len(src) - args.first, args.pairs + 1)
    frames = [src.frame(args.first + i) for i in range(n)]
    for f in frames:
        f.image, f.right  # decoded before timing  # noqa: B018
    start: list[float] = []
    steady: list[list[float]] = [[] for _ in range(n - 2)]
    for _ in range(args.repeats):
        stage = Ego(EgoConfig(method=args.method, force=True))
        for i in range(1, n):
            ctx = Context(frames[i], frames[i - 1], {"objects": []}, {}, stage="ego")
            t0 = time.perf_counter()
            stage.process(ctx)
            ms = (time.perf_counter() - t0) * 1e3
            (start.append(ms) if i == 1 else steady[i - 2].append(ms))
    k = src.calib.camera.intrinsics
    print(f"{args.data_dir}: {n - 1} pairs x {args.repeats}, {k.width}x{k.height}, method {args.method}; "
          f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    flat = [x for v in steady for x in v]
    print(f"  per frame median {statistics.median(flat):7.2f} ms   uncontended "
          f"{statistics.median(min(v) for v in steady):7.2f} ms   best {min(flat):7.2f} ms")
    print(f"  start     median {statistics.median(start):7.2f} ms   best {min(start):7.2f} ms")


if __name__ == "__main__":
    main()
