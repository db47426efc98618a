"""End-to-end frames/s of ``twin run`` with all default stages, and each stage's share of the wall time.

    python benchmarks/bench_pipeline.py                      # synthetic 1242x375, mono and stereo
    python benchmarks/bench_pipeline.py --mono ../shared/data/tesla-front/scene4 --calib tesla.yaml \\
        --stereo ../shared/data/kitti-odometry/sequences/02 --frames 30 --repeats 3

Each source is run ``--repeats`` times into a fresh run folder. The host may be shared and
noisy: the best repeat (the uncontended figure) is printed beside the median. A stage's
share is its time over the run's wall time, in the main thread (a stage's time there
includes waiting for its work done ahead) and in the runner's second thread (``prefetch``:
the detector's network and stereo matching of the next frame); "runner" is the frame's
time outside stages (merging, schema check, writing), "other" what is outside frames.
Prints a table, then one JSON line. Not a test: timings depend on the machine.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from twin.cli import build_stages
from twin.runner import Runner
from twin.sources import open_source
from twin.synth import synthesize


def measure(source_args: dict, frames: int, repeats: int, stages: str | None, tmp: Path, name: str) -> dict:
    runs = []
    for r in range(repeats):
        source = open_source(**source_args)
        source.choose_ego("images")
        runner = Runner(source, tmp / f"{name}-{r}", build_stages(stages, []))
        t0 = time.perf_counter()
        summary = runner.run(progress=False, limit=frames)
        wall = time.perf_counter() - t0
        runs.append((summary.frames / wall, wall, summary))
    fps = [f for f, _, _ in runs]
    best = max(runs, key=lambda x: x[0])
    _, wall, summary = best
    busy = {k: v["mean_ms"] * v["frames"] / (wall * 1e3) for k, v in summary.timings.items()}
    share = {k: v for k, v in busy.items() if not k.endswith(" ahead")}
    share["other"] = max(0.0, 1.0 - sum(share.values()))
    ahead = {k: v for k, v in busy.items() if k.endswith(" ahead")}
    k = source.calib.camera.intrinsics
    return {"name": name, "size": f"{k.width}x{k.height}", "stereo": source.right is not None,
            "frames": summary.frames, "fps_median": round(float(np.median(fps)), 3),
            "fps_best": round(float(max(fps)), 3), "fps_all": [round(f, 3) for f in fps],
            "share": {k: round(v, 4) for k, v in sorted(share.items(), key=lambda kv: -kv[1])},
            "second_thread": {k: round(v, 4) for k, v in sorted(ahead.items(), key=lambda kv: -kv[1])},
            "ms": {k: v["mean_ms"] for k, v in summary.timings.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mono", help="a mono source (default: the left images of a synthetic 1242x375 sequence)")
    ap.add_argument("--calib", help="calibration of --mono where its layout has none")
    ap.add_argument("--fps", type=float, help="frame rate of --mono where it has no frame times")
    ap.add_argument("--stereo", help="a stereo source (default: a synthetic 1242x375 sequence)")
    ap.add_argument("--frames", type=int, default=30, help="frames per run (default: %(default)s)")
    ap.add_argument("--repeats", type=int, default=3, help="runs per source (default: %(default)s)")
    ap.add_argument("--stages", help="comma-separated stages (default: all)")
    ap.add_argument("--only", choices=("mono", "stereo"), help="measure one of the two sources")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if (args.mono is None and args.only != "stereo") or (args.stereo is None and args.only != "mono"):
            synth = synthesize(tmp / "synth", frames=args.frames, seed=0, preset="kitti", progress=False)
        mono = {"path": args.mono, "calib_file": args.calib, "fps": args.fps} if args.mono else \
            {"path": synth / "left", "calib_file": synth / "calib.yaml", "kind": "images", "fps": 10.0} \
            if args.only != "stereo" else None
        stereo = {"path": args.stereo} if args.stereo else {"path": synth} if args.only != "mono" else None
        rows = [measure(src, args.frames, args.repeats, args.stages, tmp, name)
                for name, src in (("mono", mono), ("stereo", stereo)) if args.only in (None, name)]
    for r in rows:
        print(f"{r['name']:<7} {r['size']:>9}  {r['frames']} frames: {r['fps_best']:.2f} frames/s uncontended "
              f"(best of {len(r['fps_all'])}), median {r['fps_median']:.2f}")
        print("    main thread, share of wall time: "
              + ", ".join(f"{k} {100 * v:.0f}%" for k, v in r["share"].items() if v >= 0.005))
        if r["second_thread"]:
            print("    second thread (work ahead): " + ", ".join(f"{k} {100 * v:.0f}%" for k, v in r["second_thread"].items()))
    print(json.dumps({r["name"]: r for r in rows}, sort_keys=True))


if __name__ == "__main__":
    main()
