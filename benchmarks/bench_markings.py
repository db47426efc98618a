"""Markings stage speed on a synthetic drive with painted markings, or on a real one.

    python3 benchmarks/bench_markings.py [SOURCE --calib CALIB] [--frames 40] [--repeat 3]

Without SOURCE, a ``twin synth --markings`` drive (KITTI size) is rendered and its labelled
objects' boxes are what the stage leaves out (as the detector's would be); with SOURCE
(an image folder or video and its calibration) no boxes. Timed: ``Markings.process``
without debug drawing, wall time per frame; prints the median and the fastest pass's
median (the uncontended figure on a shared host) as one JSON line.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> int:
    from twin.sources import open_source
    from twin.stage import Context
    from twin.stages import Markings
    from twin.synth import synthesize

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("source", nargs="?", help="image folder or video (default: a synthetic drive)")
    ap.add_argument("--calib", help="calibration of SOURCE")
    ap.add_argument("--frames", type=int, default=40, help="frames timed (default: %(default)s)")
    ap.add_argument("--repeat", type=int, default=3, help="passes over the frames (default: %(default)s)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        if args.source:
            source = open_source(args.source, args.calib)
            boxes = [[] for _ in range(args.frames)]
        else:
            data = synthesize(Path(tmp) / "synth", frames=args.frames, seed=0, preset="kitti", markings=True)
            source = open_source(data)
            boxes = [[o | {"key": i} for i, o in enumerate(json.loads(p.read_text())["objects"])]
                     for p in sorted((data / "truth").glob("*.json"))]
        frames = [source.frame(i) for i in range(min(args.frames, len(source)))]
        for f in frames:
            f.image  # decoded before timing
        stage = Markings()
        passes = []
        for _ in range(args.repeat):
            ms = []
            for f, objs in zip(frames, boxes):
                t0 = time.perf_counter()
                stage.process(Context(f, None, {"objects": objs}))
                ms.append((time.perf_counter() - t0) * 1e3)
            passes.append(statistics.median(ms))
    h, w = frames[0].image.shape[:2]
    print(json.dumps({"frames": len(frames), "size": f"{w}x{h}", "ms_median": round(statistics.median(passes), 2),
                      "ms_uncontended": round(min(passes), 2), "passes": [round(p, 2) for p in passes]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
