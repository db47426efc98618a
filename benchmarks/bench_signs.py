"""Milliseconds per frame of the signs stage on 1280-wide frames (target: <= 15 ms).

    python benchmarks/bench_signs.py FRAMES_DIR [--frames 30] [--repeat 3]

FRAMES_DIR: any folder of images (e.g. ../shared/data/gtsdb/images or
../shared/data/tesla-front/scene4); each frame is resized to 1280 px wide. Reported:
``propose`` (colour masks, components, holes), ``classify`` (crops and the CNN on every
proposal), ``stills`` (the whole :meth:`Signs.find` on each frame alone: both, and one box
per sign), ``video`` (the same over the frames in order, where a proposal in nearly the
same place as one a frame ago keeps its class: the amortised cost in a run), the
proposals per frame and how many of them the classifier read in the video pass. Wall time (the classifier uses two threads); the median and the
best frame, since a shared host swings. Not a test.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("frames_dir")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-read", action="store_true", help="leave the numbers unread (the classifier's values)")
    args = ap.parse_args()

    from twin.sources import list_images, read_image
    from twin.stages.sign_proposals import crops, propose
    from twin.stages.signs import Signs, SignsConfig

    files = list_images(Path(args.frames_dir))[:args.frames]
    if not files:
        raise SystemExit(f"{args.frames_dir}: no images")
    images = []
    for f in files:
        img = read_image(f)
        images.append(cv2.resize(img, (1280, round(img.shape[0] * 1280 / img.shape[1])), interpolation=cv2.INTER_AREA))
    stage = Signs(SignsConfig(ocr=not args.no_read))
    c = stage.config
    times: dict[str, list[float]] = {"propose": [], "classify": [], "stills": [], "video": []}
    counts, read = [], []
    for _ in range(args.repeat):
        looks = None
        for img in images:
            t0 = time.perf_counter()
            cand, _ = propose(img, c.min_px, c.max_px, c.chroma, c.share, None, c.limit)
            t1 = time.perf_counter()
            stage.net(crops(img, cand, stage.net.size, c.pad))
            t2 = time.perf_counter()
            stage.find(img)
            t3 = time.perf_counter()
            *_, looks = stage.find(img, known=looks)
            t4 = time.perf_counter()
            times["propose"].append(t1 - t0)
            times["classify"].append(t2 - t1)
            times["stills"].append(t3 - t2)
            times["video"].append(t4 - t3)
            counts.append(len(cand))
            read.append(int((looks.age == 0).sum()))
    out = {"frames": len(images), "width": 1280, "proposals_per_frame": round(float(np.mean(counts)), 1),
           "classified_per_frame_video": round(float(np.mean(read)), 1)}
    for k, v in times.items():
        out[f"{k}_ms_median"] = round(1e3 * float(np.median(v)), 2)
        out[f"{k}_ms_best"] = round(1e3 * float(np.min(v)), 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
