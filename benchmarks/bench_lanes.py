"""Lane stage speed on TuSimple-style 1280x720 frames.

    python3 benchmarks/bench_lanes.py DATA_DIR [--repeat 20] [--threads N] [--set OPTION=VALUE ...]

DATA_DIR holds the frames (``image/`` of the TuSimple-mask layout, or the images
themselves). Each frame gets the evaluation's derived camera (``twin eval lanes``); the
per-camera tables are built once before timing, as the stage does for a calibrated
source. Timed: ``Lanes.detect`` (mask + ground fit + colour/style) and the whole
``Lanes.process`` without debug drawing (adds tracking and the scene documents), wall and
process CPU time per frame. Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> int:
    import cv2
    import numpy as np

    from twin.calib import Calibration
    from twin.eval.lanes import lane_stage, tusimple_camera
    from twin.sources import list_images, read_image
    from twin.stage import Context, FrameInput

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data_dir")
    ap.add_argument("--repeat", type=int, default=20, help="passes over the frames (default: %(default)s)")
    ap.add_argument("--threads", type=int, default=0, help="cv2.setNumThreads (0 = OpenCV's default)")
    ap.add_argument("--set", action="append", default=[], metavar="OPTION=VALUE")
    args = ap.parse_args(argv)
    if args.threads:
        cv2.setNumThreads(args.threads)
    root = Path(args.data_dir)
    folder = root / "image" if (root / "image").is_dir() else root
    images = [read_image(p) for p in list_images(folder)]
    cams = [tusimple_camera(im, 1000.0, 1.5)[0] for im in images]
    stages = [lane_stage(args.set, track=True) for _ in images]  # one camera each
    for st, im, cam in zip(stages, images, cams):  # build the per-camera tables
        st.detect(im, cam)

    ctxs = [Context(FrameInput(0, 0.0, Calibration(cam), load_image=lambda im=im: im)) for im, cam in zip(images, cams)]

    def timed(fn):
        wall, cpu = [], []
        for _ in range(args.repeat):
            for i in range(len(images)):
                w0, c0 = time.perf_counter(), time.process_time()
                fn(i)
                wall.append((time.perf_counter() - w0) * 1e3)
                cpu.append((time.process_time() - c0) * 1e3)
        return wall, cpu

    dw, dc = timed(lambda i: stages[i].detect(images[i], cams[i]))
    pw, pc = timed(lambda i: stages[i].process(ctxs[i]))
    mw, _ = timed(lambda i: stages[i].lane_mask(images[i], cams[i]))
    h, w = images[0].shape[:2]
    out = {
        "frames": len(images), "size": f"{w}x{h}", "repeat": args.repeat,
        "work_width": stages[0].config.work_width, "cv2_threads": cv2.getNumThreads(),
        "mask_ms_median": round(statistics.median(mw), 2),
        "detect_ms_median": round(statistics.median(dw), 2),
        "detect_ms_p90": round(float(np.percentile(dw, 90)), 2),
        "detect_cpu_ms_median": round(statistics.median(dc), 2),
        "stage_ms_median": round(statistics.median(pw), 2),
        "stage_ms_p90": round(float(np.percentile(pw, 90)), 2),
        "stage_cpu_ms_median": round(statistics.median(pc), 2),
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
