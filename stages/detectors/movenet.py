"""MoveNet SinglePose Lightning on onnxruntime: 17 COCO keypoints of one person a crop.

Top-down: each person box is cut from the frame as a square around its centre (the box's
longer side times ``pad``; outside the image is black, as MoveNet was trained on padded
crops) and resized to the network's 192x192 input.

Convention: keypoints ``(N, 17, 3)`` as ``u, v`` in the pixels of the image given and a
score in [0, 1], in :data:`twin.vocab.COCO_KEYPOINTS` order; boxes ``(x1, y1, x2, y2)`` px.
Model: ``assets/models/movenet-lightning.onnx`` (export: ``assets/models/export_movenet.py``).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .nanodet import open_checked

DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "assets" / "models" / "movenet-lightning.onnx"
PAD = 1.25  # crop side over the box's longer side


def square_crops(boxes: np.ndarray, pad: float) -> np.ndarray:
    """``(N, 3)`` crops ``x0, y0, side`` px: squares about each box's centre, ``pad`` times
    its longer side."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    side = np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]) * pad
    cx, cy = (boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2
    return np.column_stack((cx - side / 2, cy - side / 2, side))


class MoveNet:
    """Single-person pose network on crops around person boxes."""

    def __init__(self, model_path: str | Path = DEFAULT_MODEL, threads: int = 2) -> None:
        self.session, self.provenance = open_checked(model_path, threads)
        inp = self.session.get_inputs()[0]
        self.input_name: str = inp.name
        self.size: int = int(inp.shape[1])

    def poses(self, image_bgr: np.ndarray, boxes: np.ndarray, pad: float = PAD) -> np.ndarray:
        """``(N, 17, 3)`` keypoints (u, v px, score) of the person in each of ``boxes``
        ``(N, 4)`` of one ``HxWx3`` BGR image."""
        if image_bgr.ndim != 3 or image_bgr.shape[2] != 3:
            raise ValueError(f"expected an HxWx3 BGR image, got shape {image_bgr.shape}")
        crops = square_crops(boxes, pad)
        out = np.zeros((len(crops), 17, 3))
        n = self.size
        for i, (x0, y0, side) in enumerate(crops):
            if side < 1:
                continue
            s = n / side
            warp = np.array([[s, 0, -x0 * s], [0, s, -y0 * s]])
            crop = cv2.warpAffine(image_bgr, warp, (n, n), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0))
            x = np.ascontiguousarray(crop[:, :, ::-1], np.int32)[None]  # RGB, 0..255, NHWC
            yxs = self.session.run(None, {self.input_name: x})[0].reshape(17, 3)
            out[i, :, 0] = x0 + yxs[:, 1] * side
            out[i, :, 1] = y0 + yxs[:, 0] * side
            out[i, :, 2] = yxs[:, 2]
        return out
