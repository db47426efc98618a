"""Detection + lifting + tracking ms per frame on KITTI frames (1242x375).

    python benchmarks/bench_objects.py DATA_DIR [--repeat 3]

DATA_DIR is a KITTI object folder (image_2/, calib/), e.g. ../shared/data/kitti-object/training.
Not a test: prints per-stage mean ms/frame measured by the runner.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from twin.runner import Runner
from twin.sources import open_source
from twin.stages import Detect, Lift, Track


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data_dir")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    source = open_source(args.data_dir)
    stages = [Detect(), Lift(), Track()]
    stages[0]._network()  # load the model outside the timed loop
    totals: dict[str, list[float]] = {}
    for r in range(args.repeat):
        with tempfile.TemporaryDirectory() as tmp:
            s = Runner(source, Path(tmp) / "run", stages).run(progress=False)
        for k, v in s.timings.items():
            totals.setdefault(k, []).append(v["mean_ms"])
    best = {k: min(v) for k, v in totals.items()}
    for k, v in best.items():
        print(f"{k:<8} {v:8.2f} ms/frame")
    work = sum(v for k, v in best.items() if k != "runner")
    print(f"detect+lift+track {work:.1f} ms/frame at {source.calib.camera.intrinsics.width}x"
          f"{source.calib.camera.intrinsics.height} (best of {args.repeat} runs of {len(source)} frames)")


if __name__ == "__main__":
    main()
