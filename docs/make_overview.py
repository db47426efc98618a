"""Render docs/overview.png: one synthetic frame through the stages, as their debug images.

    python docs/make_overview.py [--out docs/overview.png]

Synthesises a short KITTI-size stereo sequence, runs detection, lifting, stereo, tracking
and lanes with debug images on, and tiles frame 20's images: tracked boxes, lanes,
disparity and the bird's-eye view of the tracked objects.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np

from twin.runner import Runner
from twin.sources import open_source
from twin.stages import STAGES
from twin.synth import synthesize

FRAME = 20


def tile(images: list[np.ndarray], titles: list[str], width: int = 1242) -> np.ndarray:
    rows = []
    for img, title in zip(images, titles):
        img = cv2.resize(img, (width, round(img.shape[0] * width / img.shape[1])))
        cv2.putText(img, title, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2, cv2.LINE_AA)
        rows.append(img)
    return np.vstack(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).with_name("overview.png")))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data = synthesize(Path(tmp) / "synth", frames=FRAME + 1, seed=0, preset="kitti")
        stages = [STAGES[n]() for n in ("detect", "lift", "stereo", "track", "lanes")]
        run = Path(tmp) / "run"
        Runner(open_source(data), run, stages, debug=True).run(progress=False)
        name = f"{FRAME:06d}.png"
        read = lambda rel: cv2.imread(str(run / "debug" / rel / name))  # noqa: E731
        top = tile([read("track/ids"), read("lanes/overlay"), read("stereo/disparity")],
                   ["detect + lift + track", "lanes", "stereo disparity"])
        bev = read("track/bev")
        bev = cv2.resize(bev, (round(bev.shape[1] * top.shape[0] / bev.shape[0]), top.shape[0]))
        cv2.putText(bev, "bird's-eye view", (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2, cv2.LINE_AA)
        cv2.imwrite(args.out, np.hstack([top, bev]))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
