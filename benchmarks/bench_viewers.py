"""Viewer costs on a synthetic run: Rerun recording size and write time per frame, and the
Viser scene update rate.

    python benchmarks/bench_viewers.py [--frames 300] [--source sample|synth|RUN_DIR] [--repeats 3]

Rerun: the whole run is written as an .rrd (camera images as JPEG, and without images);
reported are KiB per frame and the write time per frame (frames plus their share of the
column flushes; the static meshes and blueprint are written once and counted in "total").
Viser: a headless websocket client (it receives and decodes every message as a browser
does) is connected, then every frame is shown as fast as possible — updates/s is frames
per second through the server including the transmission; and playback through the GUI's
own loop at 4x real time (10 fps source = 40 frames/s asked for) for a few seconds.
Timings depend on the machine and its load (printed with them); best of ``--repeats``.
Not a test: tests/test_viewer_viser.py asserts the acceptance bar (>= 20 updates/s).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from twin.viewer.rerun_view import record_run
from twin.viewer.screenshots import free_port, sample_run
from twin.viewer.viser_view import HeadlessClient, ViserTwin


def make_run(source: str, frames: int, tmp: Path) -> tuple[Path, str | None]:
    if source == "sample":
        return sample_run(tmp / "sample", frames), "frames"
    if source == "synth":
        from twin.synth import synthesize

        return Path(synthesize(tmp / "synth", frames=frames, seed=0, preset="small")), "truth"
    return Path(source), None


def bench_rerun(run: Path, frames_dir: str | None, tmp: Path, repeats: int) -> dict:
    out = {}
    for fmt in ("jpeg", "none"):
        best = None
        for _ in range(repeats):
            s = record_run(run, tmp / f"bench_{fmt}.rrd", frames_dir=frames_dir, image_format=fmt)
            if best is None or s.ms_per_frame < best.ms_per_frame:
                best = s
        out[fmt] = {"frames": best.frames, "kib_per_frame": round(best.kib_per_frame, 2),
                    "write_ms_per_frame": round(best.ms_per_frame, 3), "total_s": round(best.seconds, 3),
                    "mib": round(best.bytes / 2**20, 2)}
    return out


def bench_viser(run: Path, frames_dir: str | None, repeats: int) -> dict:
    twin = ViserTwin(run, port=free_port(), frames_dir=frames_dir)
    client = HeadlessClient(twin.url)
    try:
        end = time.monotonic() + 30
        while not twin.server.get_clients() and time.monotonic() < end:
            time.sleep(0.05)
        client.wait_quiet()
        n = len(twin.frames)
        out: dict = {"frames": n, "initial_kib": round(client.bytes / 1024, 1)}
        for image in (False, True):
            twin.layers["camera image"].value = image
            best = None
            for _ in range(repeats):
                twin.show(0)
                client.wait_quiet(0.2)
                b0, u0 = client.bytes, twin.updates
                t0, c0 = time.perf_counter(), time.process_time()
                for i in range(1, n):
                    twin.show(i)
                twin.server.flush()
                client.wait_quiet(0.2)
                wall = time.perf_counter() - t0 - 0.2
                r = {"updates_per_s": round((n - 1) / wall, 1),
                     "server_cpu_ms_per_frame": round(1e3 * (time.process_time() - c0) / (n - 1), 2),
                     "kib_per_frame": round((client.bytes - b0) / 1024 / (n - 1), 2),
                     "scene_updates_per_frame": round((twin.updates - u0) / (n - 1), 1)}
                if best is None or r["updates_per_s"] > best["updates_per_s"]:
                    best = r
            out["with_camera_image" if image else "scene_only"] = best
        # the GUI's playback loop, paced by the timestamps at 4x speed
        twin.show(0)
        twin.speed.value = 4.0
        start, t0 = twin.current, time.perf_counter()
        twin.set_playing(True)
        time.sleep(5.0)
        twin.set_playing(False)
        shown = twin.current - start
        out["playback_4x"] = {"asked_fps": 40.0, "achieved_fps": round(shown / (time.perf_counter() - t0), 1)}
        return out
    finally:
        client.close()
        twin.stop()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--source", default="sample", help="sample (built-in scene), synth (twin synth) or a run folder")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="twin-bench-viewers-") as tmp:
        tmp = Path(tmp)
        run, frames_dir = make_run(args.source, args.frames, tmp)
        load = os.getloadavg()[0]
        rerun = bench_rerun(run, frames_dir, tmp, args.repeats)
        viser = bench_viser(run, frames_dir, args.repeats)
    print(f"machine: {os.cpu_count()} cores, load average {load:.2f}; run: {args.source}, {rerun['jpeg']['frames']} frames")
    for fmt, r in rerun.items():
        print(f"rerun ({'camera as JPEG' if fmt == 'jpeg' else 'no images'}): {r['kib_per_frame']:8.1f} KiB/frame, "
              f"{r['write_ms_per_frame']:6.2f} ms/frame written, {r['mib']} MiB in {r['total_s']} s")
    for key in ("scene_only", "with_camera_image"):
        r = viser[key]
        print(f"viser ({key.replace('_', ' ')}): {r['updates_per_s']:7.1f} updates/s, "
              f"{r['server_cpu_ms_per_frame']:.2f} ms CPU/frame, {r['kib_per_frame']:.2f} KiB/frame sent, "
              f"{r['scene_updates_per_frame']} node updates/frame")
    p = viser["playback_4x"]
    print(f"viser playback at 4x: {p['achieved_fps']} of {p['asked_fps']} frames/s")
    print(json.dumps({"rerun": rerun, "viser": viser, "load_average": round(load, 2)}, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
