"""Pose stage speed: MoveNet Lightning per person (crop, network, keypoints back to the frame).

    python3 benchmarks/bench_pose.py DATA_DIR [--repeat 20] [--threads 2]

DATA_DIR is a ``twin eval pose`` folder (COCO keypoint JSON and images); every labelled
person's box is posed ``--repeat`` times, one box a call as the stage does. Prints the
median and the best (uncontended) ms per person, and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> int:
    import cv2
    import numpy as np

    from twin.eval.pose import read_sets
    from twin.stages.detectors.movenet import MoveNet
    from twin.stages.pose import PoseConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data_dir")
    ap.add_argument("--repeat", type=int, default=20, help="passes over the people (default: %(default)s)")
    ap.add_argument("--threads", type=int, default=PoseConfig.threads,
                    help="onnxruntime threads (default: %(default)s)")
    args = ap.parse_args(argv)
    net, pad = MoveNet(threads=args.threads), PoseConfig().pad
    people = []
    for path, coco in read_sets(Path(args.data_dir)):
        files = {i["id"]: path.parent / i["file_name"] for i in coco["images"]}
        for a in coco["annotations"]:
            if a["num_keypoints"] and not a["iscrowd"]:
                x, y, w, h = a["bbox"]
                people.append((cv2.imread(str(files[a["image_id"]])), np.array([[x, y, x + w, y + h]])))
    net.poses(*people[0], pad)  # onnxruntime's first run allocates
    ms = []
    for _ in range(args.repeat):
        for image, box in people:
            t = time.perf_counter()
            net.poses(image, box, pad)
            ms.append((time.perf_counter() - t) * 1e3)
    out = {"people": len(people), "repeat": args.repeat, "threads": args.threads,
           "ms_per_person_median": round(statistics.median(ms), 2), "ms_per_person_best": round(min(ms), 2),
           "ms_per_person_p90": round(float(np.percentile(ms, 90)), 2)}
    print(f"pose: {out['ms_per_person_median']} ms a person (median), {out['ms_per_person_best']} uncontended (best)")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
