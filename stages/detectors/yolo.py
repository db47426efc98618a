"""Ultralytics-style YOLO ONNX exports (YOLOv5u/v8/v11 heads) on onnxruntime.

Convention: the model takes ``1x3xHxW`` RGB in [0, 1], letterboxed with grey (114)
padding, and returns ``[1, 4 + C, N]``: box centre x, y, width, height in input pixels,
then C class scores. Class names come from the model's ``names`` metadata or the caller.
Wide frames meet a fixed square input through overlapping square tiles; models with a
dynamic input get the whole frame at a matching shape.
"""

from __future__ import annotations

import ast
from pathlib import Path

import cv2
import numpy as np

from .nanodet import nms_per_class, tiles_for


def letterbox(image_bgr: np.ndarray, width: int, height: int) -> tuple[np.ndarray, float, tuple[int, int]]:
    """RGB ``1x3xHxW`` float32 input, the scale, and the (x, y) padding offset."""
    h, w = image_bgr.shape[:2]
    s = min(width / w, height / h)
    nw, nh = round(w * s), round(h * s)
    px, py = (width - nw) // 2, (height - nh) // 2
    canvas = np.full((height, width, 3), 114, np.uint8)
    canvas[py:py + nh, px:px + nw] = cv2.resize(image_bgr, (nw, nh), interpolation=cv2.INTER_LINEAR)
    x = canvas[:, :, ::-1].transpose(2, 0, 1)[None].astype(np.float32) / 255.0
    return np.ascontiguousarray(x), s, (px, py)


def decode(output: np.ndarray, score_threshold: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``[1, 4 + C, N]`` head output to xyxy boxes (input px), best scores and class ids."""
    out = output[0]
    scores_all = out[4:]
    ids = scores_all.argmax(axis=0)
    scores = scores_all[ids, np.arange(out.shape[1])]
    keep = scores >= score_threshold
    cx, cy, w, h = out[:4, keep]
    boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)
    return boxes.astype(np.float32), scores[keep].astype(np.float32), ids[keep].astype(np.int64)


def parse_names(meta: dict[str, str]) -> list[str] | None:
    raw = meta.get("names")
    if not raw:
        return None
    names = ast.literal_eval(raw)  # Ultralytics writes a Python dict literal {0: 'person', ...}
    return [names[i] for i in sorted(names)] if isinstance(names, dict) else list(names)


class YoloOnnx:
    def __init__(self, model_path: str | Path, names: list[str] | None = None, threads: int = 2) -> None:
        import onnxruntime as ort

        path = Path(model_path)
        if not path.is_file():
            raise FileNotFoundError(f"YOLO model not found: {path}")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")  # as NanoDet: no busy workers after a run
        try:
            self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own error types for bad files
            raise ValueError(f"cannot load ONNX model {path}: {e}") from None
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        shape = inp.shape
        self.fixed = all(isinstance(d, int) for d in shape[2:])
        self.height, self.width = (shape[2], shape[3]) if self.fixed else (640, 640)
        out_shape = self.session.get_outputs()[0].shape
        names = names or parse_names(self.session.get_modelmeta().custom_metadata_map)
        n_cls = out_shape[1] - 4 if isinstance(out_shape[1], int) else None
        if names is None:
            raise ValueError(f"{path} carries no class names; pass them with --set detect.names=a,b,...")
        if n_cls is not None and len(names) != n_cls:
            raise ValueError(f"{path} predicts {n_cls} classes but {len(names)} names were given")
        self.class_names = names

    def _run(self, image: np.ndarray, width: int, height: int, score_threshold: float):
        x, s, (px, py) = letterbox(image, width, height)
        out = self.session.run(None, {self.input_name: x})[0]
        b, sc, c = decode(out, score_threshold)
        b = (b - np.array([px, py, px, py], np.float32)) / s
        return b, sc, c

    def detect(self, image_bgr: np.ndarray, score_threshold: float = 0.35, iou: float = 0.5):
        h, w = image_bgr.shape[:2]
        if not self.fixed:  # a matching shape: long side 640, both sides multiples of 32
            s = 640 / max(w, h)
            regions = [(0, 0, w, h, int(np.ceil(w * s / 32) * 32), int(np.ceil(h * s / 32) * 32))]
        elif abs(w / h - self.width / self.height) < 0.1:
            regions = [(0, 0, w, h, self.width, self.height)]
        else:
            regions = [(x0, y0, side, side, self.width, self.height) for x0, y0, side in tiles_for(w, h)]
        parts = []
        for x0, y0, rw, rh, iw, ih in regions:
            b, sc, c = self._run(image_bgr[y0:y0 + rh, x0:x0 + rw], iw, ih, score_threshold)
            parts.append((b + np.array([x0, y0, x0, y0], np.float32), sc, c))
        boxes = np.concatenate([p[0] for p in parts])
        scores = np.concatenate([p[1] for p in parts])
        ids = np.concatenate([p[2] for p in parts])
        keep = nms_per_class(boxes, scores, ids, iou)
        keep = keep[np.argsort(-scores[keep], kind="stable")]
        return boxes[keep], scores[keep], ids[keep]
