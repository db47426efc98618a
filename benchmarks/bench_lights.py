"""Milliseconds per object of each light heuristic (target: <= 1 ms per object).

    python benchmarks/bench_lights.py [--crops DATA_DIR] [--frames 40] [--repeat 3]

- ``traffic_light``: :func:`classify_crop` (colour, facing, arrow) per crop, on the
  labelled crops (``--crops``, e.g. ../shared/data/traffic-lights) or on drawn ones;
  ``light_tracker``: association + colour filter + flashing, per light;
- ``brake``: lit-red ratio (YCbCr) + baseline/hysteresis (with its blink check) per
  vehicle, ``indicator``: lamp energies + blink fit over a 2 s history per vehicle, both
  on the vehicles of a synthetic sequence (true boxes).

Times are CPU time (``time.process_time``) so that other work on a shared machine
counts less; the best of ``--repeat`` passes. Not a test.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np


def best_ms(fn, items, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.process_time()
        for it in items:
            fn(it)
        best = min(best, time.process_time() - t0)
    return 1e3 * best / max(len(items), 1)


def drawn_crops(n: int = 200) -> list[np.ndarray]:
    import cv2

    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        w = int(rng.integers(15, 60))
        h = int(w * rng.uniform(1.8, 2.6))
        img = np.full((h, w, 3), (190, 180, 170), np.uint8)
        cv2.rectangle(img, (1, 1), (w - 2, h - 2), (40, 42, 40), -1)
        k = i % 3
        cv2.circle(img, (w // 2, int(h * (k + 0.5) / 3)), int(w * 0.33),
                   ((40, 40, 255), (0, 200, 255), (200, 255, 60))[k], -1)
        out.append(np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--crops", help="folder with red/ yellow/ green/ traffic-light crops")
    ap.add_argument("--frames", type=int, default=40, help="synthetic frames for the vehicle lamps")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    from twin.sources import open_source, read_image
    from twin.stages.brake import Brake, BrakeConfig, BrakeFilter, brake_ratio
    from twin.stages.indicator import IndicatorConfig
    from twin.stages.lamp_signals import LampHistory, classify_indicator, lamp_energy, lamp_regions
    from twin.stages.traffic_lights import LightTracker, TrafficLightsConfig, classify_crop
    from twin.synth import synthesize
    from twin.vocab import VEHICLES

    if args.crops:
        from twin.eval.lights import list_crops

        crops = [read_image(p) for p, _ in list_crops(Path(args.crops))]
        source = f"{len(crops)} labelled crops"
    else:
        crops = drawn_crops()
        source = f"{len(crops)} drawn crops"
    cfg = TrafficLightsConfig()
    results = {"traffic_light": best_ms(lambda c: classify_crop(c, cfg), crops, args.repeat)}
    readings = [classify_crop(c, cfg) for c in crops[:50]]
    boxes = [np.array([[100.0 + i, 50.0, 110.0 + i, 75.0]]) for i in range(len(readings))]

    def track_lights(_):
        tr = LightTracker(cfg)
        for i, (r, b) in enumerate(zip(readings, boxes)):
            tr.step([r], b, i * 0.1)

    t_track = best_ms(track_lights, [0], args.repeat) / len(readings)
    results["light_tracker"] = t_track

    with tempfile.TemporaryDirectory() as tmp:
        folder = synthesize(Path(tmp) / "s", frames=args.frames, seed=35, preset="small")
        src = open_source(folder)
        frames = []
        for i in range(len(src)):
            truth = json.loads((folder / "truth" / f"{i:06d}.json").read_text())
            vehicles = [o for o in truth["objects"] if o["cls"] in VEHICLES
                        and o["box"]["y2"] - o["box"]["y1"] >= 12]
            frames.append((src.frame(i).image, truth["timestamp"], vehicles))
    n_obj = sum(len(v) for _, _, v in frames)
    bcfg, icfg = BrakeConfig(), IndicatorConfig()

    def brake_pass(_):
        filters: dict[int, BrakeFilter] = {}
        for image, t, vehicles in frames:
            H, W = image.shape[:2]
            for o in vehicles:
                ratio, _ = brake_ratio(image, o["box"], bcfg)
                rects = lamp_regions(o["box"], W, H)
                e = (lamp_energy(image, rects["left"]), lamp_energy(image, rects["right"]))
                if ratio is not None:
                    filters.setdefault(o["track_id"], BrakeFilter()).update(t, ratio, bcfg, e)

    def indicator_pass(_):
        hist: dict[int, LampHistory] = {}
        for image, t, vehicles in frames:
            H, W = image.shape[:2]
            for o in vehicles:
                rects = lamp_regions(o["box"], W, H)
                h = hist.setdefault(o["track_id"], LampHistory())
                h.push(t, lamp_energy(image, rects["left"]), lamp_energy(image, rects["right"]), icfg.window)
                if len(h.t) >= 5:
                    classify_indicator(np.array(h.t), np.array(h.left), np.array(h.right), icfg)

    results["brake"] = best_ms(brake_pass, [0], args.repeat) / n_obj
    results["indicator"] = best_ms(indicator_pass, [0], args.repeat) / n_obj
    assert Brake.name == "brake"
    for k, v in results.items():
        print(f"{k:<14} {v:7.3f} ms/object")
    print(f"({source}; {n_obj} vehicle observations over {len(frames)} synthetic frames; "
          f"CPU time, best of {args.repeat})")


if __name__ == "__main__":
    main()
