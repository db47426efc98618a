"""MobileNetV3 CenterNet (COCO-80, 512x512) on onnxruntime: the second opinion on people.

The bundled NanoDet reads tail lights, headrests, fire hydrants and signs on posts as
people at scores (0.35-0.55) where it also finds real, small ones. A differently built
and trained network errs elsewhere: CenterNet, run on a crop around such a box, confirms
the real people and finds nothing in the parts and props (see
:func:`stages.detect.confirm_unsure`).

Convention: boxes ``(x1, y1, x2, y2)`` in the pixels of the image given; scores in
[0, 1]; class ids index the 80 COCO names of the provenance JSON.
Model: ``assets/models/centernet-mbv3.onnx`` (export: ``assets/models/export_centernet.py``).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from twin.vocab import COCO80

from .nanodet import open_checked

DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "assets" / "models" / "centernet-mbv3.onnx"


class CenterNet:
    """CenterNet detector on one image (or crop) resized to the 512x512 input."""

    def __init__(self, model_path: str | Path = DEFAULT_MODEL, threads: int = 2) -> None:
        self.session, self.provenance = open_checked(model_path, threads)
        self.class_names: tuple[str, ...] = tuple(self.provenance.get("classes", COCO80))
        inp = self.session.get_inputs()[0]
        self.input_name: str = inp.name
        self.size: int = int(inp.shape[1])

    def detect(self, image_bgr: np.ndarray, score_threshold: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(boxes (N, 4), scores (N,), class ids (N,))`` of one ``HxWx3`` BGR image,
        boxes in its pixels, scores at least ``score_threshold``."""
        if image_bgr.ndim != 3 or image_bgr.shape[2] != 3:
            raise ValueError(f"expected an HxWx3 BGR image, got shape {image_bgr.shape}")
        h, w = image_bgr.shape[:2]
        x = cv2.resize(image_bgr, (self.size, self.size), interpolation=cv2.INTER_LINEAR)
        x = np.ascontiguousarray(x[:, :, ::-1], np.float32)[None]  # RGB, 0..255, NHWC
        det = self.session.run(None, {self.input_name: x})[0].reshape(-1, 6)
        det = det[det[:, 4] >= score_threshold]
        boxes = det[:, :4].astype(np.float64) * np.array([w, h, w, h]) / self.size
        return boxes, det[:, 4].astype(np.float64), det[:, 5].astype(np.int64)

    def detect_many(self, images: list[np.ndarray], score_threshold: float = 0.1) -> list[tuple]:
        """:meth:`detect` of each image, four at a time: each resized to a quarter of the
        input (a 2x2 mosaic), so four crops cost one run; a detection belongs to the tile
        its centre lies in. For crops around one object (a third of the crop), whose
        object still spans about 85 px of the input."""
        if len(images) == 1:
            return [self.detect(images[0], score_threshold)]
        half = self.size // 2
        out = []
        for start in range(0, len(images), 4):
            group = images[start:start + 4]
            mosaic = np.zeros((self.size, self.size, 3), np.uint8)
            for k, im in enumerate(group):
                if im.ndim != 3 or im.shape[2] != 3:
                    raise ValueError(f"expected an HxWx3 BGR image, got shape {im.shape}")
                y, x = (k // 2) * half, (k % 2) * half
                mosaic[y:y + half, x:x + half] = cv2.resize(im, (half, half), interpolation=cv2.INTER_LINEAR)
            boxes, scores, ids = self.detect(mosaic, score_threshold)  # in mosaic pixels
            cx, cy = (boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2
            tile = (cy // half).astype(int).clip(0, 1) * 2 + (cx // half).astype(int).clip(0, 1)
            for k, im in enumerate(group):
                h, w = im.shape[:2]
                mine = tile == k
                origin = np.array([(k % 2) * half, (k // 2) * half] * 2, np.float64)
                b = (boxes[mine] - origin).clip(0, half) * np.array([w, h, w, h]) / half
                out.append((b, scores[mine], ids[mine]))
        return out
