"""Motion time per frame pair (ms): flow + ego motion + classification, on real frames.

    python benchmarks/bench_motion.py DATA_DIR [--repeats 5] [--boxes 8] [--method dis] [--preset fast]

DATA_DIR is a KITTI odometry sequence (``image_2/``, ``image_3/``, ``calib.txt``,
``times.txt``; e.g. ../shared/data/kitti-odometry/sequences/02, 1242x375) or any source
``twin run`` opens. Frames are decoded before timing. Per consecutive pair it times:

- **flow**: dense flow (the flow stage's engine) plus the DBSCAN ego flow and the
  fundamental-matrix background (:func:`stages.flow.analyse`), and the grey images the
  stage keeps for box tracks;
- **ego**: metric ego motion (stereo odometry on the flow when the source is stereo,
  else the road's homography from the previous frame's);
- **classify**: corner tracks in the boxes (:func:`stages.flow.box_tracks`), box scoring
  (:func:`stages.flow.box_motion`) and the per-track test for
  ``--boxes`` synthetic road objects spread over the road ahead (the odometry layout has
  no labels; the work per box does not depend on what is in it).

Prints per part and for the total the median ms over all pair timings, the "uncontended"
ms (median over the pairs of each pair's fastest repeat: as ``timeit`` advises, slower
repeats of the same work measure other processes, and on this shared host they swing the
plain median by up to 2x) and the best, with the load average. Not a test.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import cv2
import numpy as np


def main() -> None:
    from twin.flowfield import EgoMotion, grey
    from twin.geometry import box_mask
    from twin.lifting import lift_ground, measurement_cov
    from twin.sources import open_source
    from twin.stages.box_flow import box_motion, box_tracks
    from twin.stages.ego import (DenseGuess, EgoConfig, camera_to_ego, road_mask, road_motion,
                                 stereo_odometry)
    from twin.stages.flow import FlowConfig, FlowEngine, analyse
    from twin.stages.motion import MotionClassifier, MotionConfig, flow_velocity
    from twin.vocab import SIZE_PRIORS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data_dir")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--pairs", type=int, default=9)
    ap.add_argument("--boxes", type=int, default=8)
    ap.add_argument("--method", default="dis")
    ap.add_argument("--preset", default=FlowConfig.dis_preset)
    ap.add_argument("--scale", type=float, default=FlowConfig.scale)
    args = ap.parse_args()

    src = open_source(Path(args.data_dir))
    n = min(len(src), args.pairs + 1)
    frames = [src.frame(i) for i in range(n)]
    imgs = [(f.image, f.right) for f in frames]
    cal = src.calib
    cam = cal.camera
    k = cam.intrinsics
    cfg = FlowConfig(method=args.method, dis_preset=args.preset, scale=args.scale)
    engine = FlowEngine(cfg.method, cfg.scale, cfg.dis_preset)
    guess = DenseGuess()
    # road objects: boxes of cars on the road ahead at 8 to 40 m, across three lanes
    xs = np.linspace(8, 40, args.boxes)
    ys = np.resize([-3.5, 0.0, 3.5], args.boxes)
    boxes = []
    for x, y in zip(xs, ys):
        c = np.array([[x + dx, y + dy, z] for dx in (-1.95, 1.95) for dy in (-0.8, 0.8) for z in (0.0, 1.5)])
        uv, _ = cam.project_ego(c)
        boxes.append([max(uv[:, 0].min(), 0), max(uv[:, 1].min(), 0), min(uv[:, 0].max(), k.width - 1),
                      min(uv[:, 1].max(), k.height - 1)])
    boxes = np.array(boxes)
    lifted = lift_ground(cam, boxes, np.tile(SIZE_PRIORS["car"], (len(boxes), 1)), np.zeros(len(boxes), bool))

    parts: dict[str, list[float]] = {"flow": [], "ego": [], "classify": [], "total": []}
    ecfg = EgoConfig()
    masks = road_mask(cam, ecfg.road_range, ecfg.road_width / 2), road_mask(cam, 3 * ecfg.road_range, ecfg.road_width / 2)
    outside = box_mask(masks[0].shape, boxes)
    for _ in range(args.repeats):
        clf = MotionClassifier(MotionConfig())
        prior = None
        for i in range(1, n):
            (p, _), (c, cr) = imgs[i - 1], imgs[i]
            dt = frames[i].timestamp - frames[i - 1].timestamp or 0.1
            t0 = time.perf_counter()
            fr = analyse(engine.compute(p, c), engine.scale, k.width, k.height, boxes, cfg)
            fr.grey, fr.prev_grey = grey(c), grey(p)  # as the flow stage keeps them for the box tracks
            t1 = time.perf_counter()
            if cr is not None and cal.baseline:
                est = stereo_odometry(c, cr, p, cal, dt, ecfg, boxes, fr, guess)
                speed, yaw_rate = (est.speed, est.yaw_rate) if est is not None else (0.0, 0.0)
            else:  # the mono method on the road outside the boxes, as the ego stage runs it
                road, reach = masks if outside is None else (cv2.bitwise_and(m, outside) for m in masks)
                rm = road_motion(fr.prev_grey, fr.grey, cam, road, reach, [] if prior is None else [prior], ecfg,
                                 np.random.default_rng(i))
                prior = rm.H if rm is not None else None
                speed, yaw_rate = camera_to_ego(cam, rm.motion, dt) if rm is not None else (0.0, 0.0)
            t2 = time.perf_counter()
            clf.advance(frames[i].timestamp, {"speed": speed, "yaw_rate": yaw_rate})
            motion = EgoMotion.from_ego(cam, dt, speed, yaw_rate)
            tracks = box_tracks(fr.grey, fr.prev_grey, boxes, fr.flow, fr.scale)
            for j, b in enumerate(boxes):
                ctr, size = lifted["center"][j], lifted["size"][j]
                bm = box_motion(fr.flow, fr.scale, b, cam, fr.ego.mean, fr.F, motion, None, (ctr, size, 0.0),
                                MotionConfig.flow_rel_sigma, tracks=tracks[j])
                xy = ctr[:2]
                clf.update(j, "car", frames[i].timestamp, xy, measurement_cov(xy, cam.t[:2], 0.05),
                           flow_velocity(bm, cam, dt) if bm is not None else None)
            t3 = time.perf_counter()
            for name, a, b in (("flow", t0, t1), ("ego", t1, t2), ("classify", t2, t3), ("total", t0, t3)):
                parts[name].append((b - a) * 1e3)
    print(f"{args.data_dir}: {n - 1} pairs x {args.repeats}, {k.width}x{k.height}, flow {cfg.method} "
          f"{cfg.dis_preset} at scale {cfg.scale}, {args.boxes} boxes; load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    for name, v in parts.items():
        # timings run pair by pair inside each repeat: pair i of repeat r is v[r * (n - 1) + i]
        fastest = [min(v[i::n - 1]) for i in range(n - 1)]
        print(f"  {name:<9} median {statistics.median(v):7.2f} ms   uncontended {statistics.median(fastest):7.2f} ms"
              f"   best {min(v):7.2f} ms")


if __name__ == "__main__":
    main()
