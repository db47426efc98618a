"""Runner overhead per frame with no stages, and `twin synth --preset kitti` frames/s.

    python benchmarks/bench_runner.py [--frames 100]

Prints ms/frame; not a test (timings depend on the machine).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from twin.runner import Runner
from twin.sources import open_source
from twin.synth import synthesize


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "synth"
        t0 = time.perf_counter()
        synthesize(data, frames=args.frames, seed=0, preset="kitti")
        synth_s = time.perf_counter() - t0
        print(f"twin synth --preset kitti: {args.frames / synth_s:.2f} frames/s "
              f"({1e3 * synth_s / args.frames:.1f} ms per stereo frame incl. PNG writes)")
        summary = Runner(open_source(data), Path(tmp) / "run", []).run(progress=False)
        t = summary.timings["runner"]
        print(f"runner overhead, no stages, 1242x375: mean {t['mean_ms']:.3f} ms/frame, "
              f"p50 {t['p50_ms']:.3f}, p90 {t['p90_ms']:.3f} over {t['frames']} frames")


if __name__ == "__main__":
    main()
