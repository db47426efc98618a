"""Frames per second of ``twin synth`` (stereo pair rendered, truth built, PNGs and JSON
written) for each preset; the one-off setup (static ground maps, textures) is reported
separately. CPU seconds are printed too: on a shared machine they vary less than wall time.

    python benchmarks/bench_synth.py [--frames 60] [--seed 0] [--preset small --preset kitti]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from twin.synth import synthesize


def bench(preset: str, frames: int, seed: int) -> tuple[float, float, float]:
    with tempfile.TemporaryDirectory() as tmp:
        w0, c0 = time.perf_counter(), time.process_time()
        synthesize(Path(tmp) / "setup", frames=0, seed=seed, preset=preset)
        setup = time.perf_counter() - w0
        w1, c1 = time.perf_counter(), time.process_time()
        synthesize(Path(tmp) / "run", frames=frames, seed=seed, preset=preset)
        wall = time.perf_counter() - w1 - setup
        cpu = time.process_time() - c1 - (c1 - c0)
        return frames / wall, cpu / frames, setup


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--preset", action="append", choices=["small", "kitti"])
    args = ap.parse_args()
    for preset in args.preset or ["small", "kitti"]:
        fps, cpu, setup = bench(preset, args.frames, args.seed)
        print(f"{preset:6s} {fps:6.1f} frames/s  ({1000 * cpu:5.1f} ms CPU per frame, "
              f"setup {setup:.2f} s, {args.frames} frames)")


if __name__ == "__main__":
    main()
