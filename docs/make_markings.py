"""Draw ``docs/markings-synth.jpg``: a synthetic drive with painted markings through the
detect, ego, lanes and markings stages, two of its frames as ``twin render`` draws them (camera
and bird's-eye view) above the markings stage's own bird's-eye view of the paint.

    python docs/make_markings.py [--seed 0] [--out docs/markings-synth.jpg]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np

from twin.cli import build_stages
from twin.runner import Runner
from twin.sources import open_source
from twin.synth import synthesize
from twin.viewer.run_folder import RunFolder
from twin.viewer.video import FrameRenderer, Layout

FRAMES = (20, 36)  # arrows in every lane at 11 m; a stop line at 19 m and a crosswalk behind it
WIDTH = 1600


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("markings-synth.jpg"))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data = synthesize(Path(tmp) / "synth", frames=max(FRAMES) + 1, seed=args.seed, preset="kitti", markings=True)
        names = "detect,ego,lanes,markings"
        stages = [s for s in build_stages(names, []) if s.name in names.split(",")]
        source = open_source(data)
        source.choose_ego("images")  # as a run does: the ego stage estimates it
        Runner(source, Path(tmp) / "run", stages, debug=True).run(progress=False)
        run = RunFolder(Path(tmp) / "run")
        k = run[0].camera.intrinsics
        renderer = FrameRenderer(run, Layout.fit(k.width, k.height, WIDTH))
        drawn = {f.index: renderer.draw(f) for f in run.frames() if f.index <= max(FRAMES)}
        rows = []
        for i in FRAMES:
            frame = drawn[i]
            view = cv2.imread(str(next(p for n, p in run.debug_paths(run[i]).items() if "markings" in n)))
            view = cv2.resize(view, (round(view.shape[1] * frame.shape[0] / view.shape[0]), frame.shape[0]))
            rows.append(np.hstack((frame, view)))
    cv2.imwrite(str(args.out), np.vstack(rows), [cv2.IMWRITE_JPEG_QUALITY, 88])
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
