"""Draw ``docs/signs-gtsdb.jpg``: GTSDB frames through the signs stage, each sign found
with the kind and value it was read as, cut out around the signs and tiled.

    python docs/make_signs.py ../shared/data/gtsdb [--out docs/signs-gtsdb.jpg]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from twin.stages.signs import Signs, describe

FRAMES = ("00012", "00115", "00123", "00292", "00548", "00200")  # speed limits and stop signs, day and dusk
TILE = (360, 240)  # w, h of each cut-out


def tile(image: np.ndarray, box: np.ndarray, label: str) -> np.ndarray:
    """The part of ``image`` around one sign, its box and label drawn, at :data:`TILE`."""
    out = image.copy()
    x1, y1, x2, y2 = np.round(box).astype(int)
    cv2.rectangle(out, (x1, y1), (x2, y2), (0, 255, 255), 2)
    for colour, width in (((0, 0, 0), 4), ((0, 255, 255), 1)):
        cv2.putText(out, label, (x1, max(y1 - 6, 12)), cv2.FONT_HERSHEY_SIMPLEX, 0.6, colour, width, cv2.LINE_AA)
    w, h = TILE
    x0 = int(np.clip((x1 + x2) / 2 - w / 2, 0, image.shape[1] - w))
    y0 = int(np.clip((y1 + y2) / 2 - h / 2, 0, image.shape[0] - h))
    return out[y0:y0 + h, x0:x0 + w]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("gtsdb", type=Path)
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("signs-gtsdb.jpg"))
    args = ap.parse_args()
    tiles = []
    for stem in FRAMES:
        image = cv2.imread(str(args.gtsdb / "images" / f"{stem}.jpg"))
        stage = Signs()  # a still: nothing carried from the frame before
        boxes, probs, _, _ = stage.find(image)
        if not len(boxes):
            continue
        best, _, _ = stage.net.decide(probs)
        for box, b in list(zip(boxes, best))[:2]:
            d = describe(stage.net.classes[int(b)], stage.net.kinds)
            tiles.append(tile(image, box, d["kind"].replace("_", " ") + (f" {d['value']:.0f}" if d["value"] else "")))
    tiles = tiles[:6]
    rows = [np.hstack(tiles[i:i + 3]) for i in range(0, len(tiles) - len(tiles) % 3, 3)]
    cv2.imwrite(str(args.out), np.vstack(rows), [cv2.IMWRITE_JPEG_QUALITY, 88])
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
