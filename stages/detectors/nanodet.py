"""NanoDet-m COCO-80 object detector: preprocessing, GFL decoding, tiling, NMS.

The network is the bundled ``assets/models/nanodet-m.onnx`` (see
``assets/models/nanodet-m.json`` for provenance, licences and the sha256 that
:class:`NanoDet` verifies). Everything except the network itself is plain
numpy (plus ``cv2.resize``); only :class:`NanoDet` needs ``onnxruntime``.

Convention:
    - Images are ``HxWx3`` ``uint8`` **BGR** arrays (OpenCV order).
    - Boxes are ``Nx4`` ``float32`` ``(x1, y1, x2, y2)`` in pixel coordinates:
      x to the right, y down, ``(0, 0)`` the top-left corner of the top-left
      pixel, so a box spanning the whole image is ``(0, 0, W, H)``.
    - :func:`decode` returns boxes in the ``size x size`` network-input
      pixels; :meth:`NanoDet.detect` returns them in full-image pixels.
    - Scores are ``N`` ``float32`` in ``[0, 1]``; class ids are ``N``
      ``int64`` indices into :data:`twin.vocab.COCO80` (0 = person, 2 = car, ...).
    - Tiles are ``(x0, y0, side)`` integer squares in full-image pixels.
"""
from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

from twin.io import read_json_object
from twin.vocab import COCO80, VEHICLES

__all__ = [
    "DEFAULT_MODEL",
    "MEAN_BGR",
    "STD_BGR",
    "VEHICLE_GROUP",
    "NanoDet",
    "box_iou",
    "decode",
    "nms_per_class",
    "preprocess",
    "tiles_for",
]

#: Default model file, bundled with the repository.
DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "assets" / "models" / "nanodet-m.onnx"

#: Per-channel normalisation of the network input, BGR order, 0..255 pixels.
MEAN_BGR = np.array([103.53, 116.28, 123.675], dtype=np.float32)
STD_BGR = np.array([57.375, 57.12, 58.395], dtype=np.float32)

STRIDES = (8, 16, 32)
NUM_CLASSES = 80
REG_BINS = 11  # GFL distribution bins per box side (reg_max = 10)

#: COCO ids of car, bus, truck (2, 5, 7): merged by :class:`NanoDet`'s NMS by default.
VEHICLE_GROUP: tuple[int, ...] = tuple(sorted(COCO80.index(name) for name in VEHICLES))

_EMPTY = (
    np.zeros((0, 4), np.float32),
    np.zeros((0,), np.float32),
    np.zeros((0,), np.int64),
)


def preprocess(image_bgr: np.ndarray, size: int = 416) -> np.ndarray:
    """Resize an image (or tile) to the square network input and normalise it.

    The image is resized to ``size x size`` without keeping its aspect ratio
    (no letterbox); boxes map back with separate x and y scales.

    Args:
        image_bgr: ``HxWx3`` ``uint8`` (or float, 0..255) BGR image.
        size: side of the square network input (416 for the bundled model).

    Returns:
        ``1x3xSxS`` ``float32`` array, ``(pixel - MEAN_BGR) / STD_BGR``, NCHW.

    Example:
        >>> x = preprocess(np.zeros((375, 375, 3), np.uint8))
        >>> x.shape, x.dtype
        ((1, 3, 416, 416), dtype('float32'))
    """
    if image_bgr.ndim != 3 or image_bgr.shape[2] != 3:
        raise ValueError(f"expected an HxWx3 BGR image, got shape {image_bgr.shape}")
    h, w = image_bgr.shape[:2]
    if (h, w) != (size, size):
        shrink = h > size or w > size
        interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
        image_bgr = cv2.resize(image_bgr, (size, size), interpolation=interp)
    x = (image_bgr.astype(np.float32) - MEAN_BGR) / STD_BGR
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


def _split_outputs(
    outputs: Mapping[str, np.ndarray] | Sequence[np.ndarray], size: int
) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """Group raw outputs into ``(stride, cls [N,80], box [N,44])`` by their shapes."""
    arrays = list(outputs.values()) if isinstance(outputs, Mapping) else list(outputs)
    cls: dict[int, np.ndarray] = {}
    box: dict[int, np.ndarray] = {}
    for a in arrays:
        a = np.asarray(a)
        a = a.reshape(a.shape[-2], a.shape[-1]) if a.ndim == 3 else a
        if a.ndim != 2:
            raise ValueError(f"unexpected output shape {a.shape}")
        cells, channels = a.shape
        side = math.isqrt(cells)
        if side * side != cells or size % side != 0:
            raise ValueError(f"output with {cells} cells does not fit a {size}px input")
        stride = size // side
        if channels == NUM_CLASSES:
            cls[stride] = a
        elif channels == 4 * REG_BINS:
            box[stride] = a
        else:
            raise ValueError(f"unexpected output channels {channels}")
    if set(cls) != set(box) or not cls:
        raise ValueError(f"unpaired outputs: class strides {sorted(cls)}, box strides {sorted(box)}")
    return [(s, cls[s], box[s]) for s in sorted(cls)]


def decode(
    outputs: Mapping[str, np.ndarray] | Sequence[np.ndarray],
    size: int = 416,
    score_threshold: float = 0.35,
    max_candidates: int = 1000,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decode NanoDet's raw head outputs (GFL) into scored boxes, before NMS.

    For each stride ``s`` the head gives, per cell of the ``(size/s)^2`` grid
    (row-major), 80 class scores (sigmoid already applied) and 4 x 11 box
    logits. A softmax over the 11 bins gives a distribution whose expectation
    times ``s`` is the distance of the left, top, right and bottom box side
    from the cell centre ``((col + 0.5) s, (row + 0.5) s)``. Every
    ``(cell, class)`` pair with a score ``>= score_threshold`` is a candidate.

    Args:
        outputs: the six network outputs, as ``{name: array}`` or a list, in
            any order; they are told apart by shape (``[1, N, 80]`` class
            scores, ``[1, N, 44]`` box logits, ``N`` giving the stride).
        size: side of the square network input in pixels.
        score_threshold: minimum class score of a candidate.
        max_candidates: keep at most this many highest-scoring candidates.

    Returns:
        ``(boxes, scores, class_ids)``: ``Kx4`` ``float32`` xyxy boxes in
        input pixels (clipped to ``[0, size]``), ``K`` ``float32`` scores
        (descending) and ``K`` ``int64`` COCO class ids.
    """
    all_boxes, all_scores, all_classes = [], [], []
    bins = np.arange(REG_BINS, dtype=np.float32)
    for stride, cls, box in _split_outputs(outputs, size):
        cells, classes = np.nonzero(cls >= score_threshold)
        if cells.size == 0:
            continue
        logits = box[cells].reshape(-1, 4, REG_BINS).astype(np.float32)
        logits = logits - logits.max(axis=2, keepdims=True)
        prob = np.exp(logits)
        prob /= prob.sum(axis=2, keepdims=True)
        dist = (prob @ bins) * stride  # (K, 4): left, top, right, bottom
        side = size // stride
        cx = (cells % side + 0.5) * stride
        cy = (cells // side + 0.5) * stride
        all_boxes.append(np.stack([cx - dist[:, 0], cy - dist[:, 1],
                                   cx + dist[:, 2], cy + dist[:, 3]], axis=1))
        all_scores.append(cls[cells, classes])
        all_classes.append(classes)
    if not all_boxes:
        return _EMPTY
    boxes = np.clip(np.concatenate(all_boxes), 0, size).astype(np.float32)
    scores = np.concatenate(all_scores).astype(np.float32)
    class_ids = np.concatenate(all_classes).astype(np.int64)
    order = np.argsort(-scores, kind="stable")[:max_candidates]
    return boxes[order], scores[order], class_ids[order]


def tiles_for(
    width: int, height: int, size: int = 416, min_overlap: float = 0.3,
    max_side: int | None = None,
) -> list[tuple[int, int, int]]:
    """Square tiles covering a frame, neighbours overlapping by ``>= min_overlap``.

    The tile side is the frame's short side (capped at ``max_side`` when
    given, e.g. ``2 * size`` to keep small objects large enough in
    high-resolution frames). Along each axis the fewest tiles are used whose
    even spacing leaves at least ``min_overlap * side`` of overlap; the first
    and last tiles touch the frame borders. For 1242x375 the default gives 5
    tiles of side 375 at x0 = 0, 217, 434, 650, 867 (42 % overlap, so any
    object up to 158 px wide lies whole inside some tile); ``min_overlap=0.2``
    gives 4 tiles at x0 = 0, 289, 578, 867 (23 %). A square frame gives one
    tile.

    Args:
        width: frame width in pixels.
        height: frame height in pixels.
        size: network input side (only used to sanity-check ``max_side``).
        min_overlap: minimum overlap of neighbouring tiles as a fraction of
            the tile side, in ``[0, 1)``.
        max_side: optional cap on the tile side in pixels.

    Returns:
        ``[(x0, y0, side), ...]`` in row-major order.
    """
    if width <= 0 or height <= 0:
        raise ValueError(f"bad frame size {width}x{height}")
    if not 0.0 <= min_overlap < 1.0:
        raise ValueError(f"min_overlap must be in [0, 1), got {min_overlap}")
    side = min(width, height)
    if max_side is not None:
        if max_side < size // 4:
            raise ValueError(f"max_side {max_side} is too small for a {size}px input")
        side = min(side, int(max_side))

    def starts(length: int) -> list[int]:
        if length <= side:
            return [0]
        n = 1 + math.ceil((length - side) / (side * (1.0 - min_overlap)) - 1e-9)
        step = (length - side) / (n - 1)
        return [int(round(i * step)) for i in range(n)]

    return [(x0, y0, side) for y0 in starts(height) for x0 in starts(width)]


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of ``Nx4`` and ``Mx4`` xyxy boxes, returns ``NxM`` float32."""
    a = np.asarray(a, np.float32).reshape(-1, 4)
    b = np.asarray(b, np.float32).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area_a = np.prod(np.clip(a[:, 2:] - a[:, :2], 0, None), axis=1)
    area_b = np.prod(np.clip(b[:, 2:] - b[:, :2], 0, None), axis=1)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-9), 0.0).astype(np.float32)


def nms_per_class(
    boxes: np.ndarray, scores: np.ndarray, class_ids: np.ndarray, iou: float = 0.5,
    containment: float | None = None, priority: np.ndarray | None = None,
    containable: np.ndarray | None = None,
) -> np.ndarray:
    """Greedy non-maximum suppression, separately for each class.

    Boxes are visited by descending ``priority`` (default: ``scores``); a box
    is suppressed by a kept box of the same class when their IoU exceeds
    ``iou`` or, when ``containment`` is given, when their intersection
    covers more than ``containment`` of the smaller box (this removes the
    partial boxes that tiling leaves of objects cut by a tile edge).
    Vectorised numpy: one vector step per kept box.

    Args:
        boxes: ``Nx4`` xyxy boxes.
        scores: ``N`` scores.
        class_ids: ``N`` integer class ids.
        iou: IoU above which the lower-priority box is suppressed.
        containment: optional intersection-over-smaller-area threshold.
        priority: optional ``N`` visiting order keys (higher first).
        containable: optional ``N`` bool mask of the boxes that the
            containment test may suppress (default: all).

    Returns:
        ``int64`` indices of the kept boxes, by descending priority.
    """
    boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
    n = boxes.shape[0]
    if n == 0:
        return np.zeros((0,), np.int64)
    key = np.asarray(scores if priority is None else priority, np.float64)
    order = np.argsort(-key, kind="stable")
    boxes = boxes[order]
    cls = np.asarray(class_ids)[order]
    can_contain = (np.ones(n, bool) if containable is None
                   else np.asarray(containable, bool).reshape(n)[order])
    area = np.prod(np.clip(boxes[:, 2:] - boxes[:, :2], 0, None), axis=1)
    alive = np.ones(n, bool)
    keep = []
    for i in range(n):
        if not alive[i]:
            continue
        keep.append(i)
        rest = np.nonzero(alive[i + 1:] & (cls[i + 1:] == cls[i]))[0] + i + 1
        if rest.size == 0:
            continue
        lt = np.maximum(boxes[i, :2], boxes[rest, :2])
        rb = np.minimum(boxes[i, 2:], boxes[rest, 2:])
        inter = np.prod(np.clip(rb - lt, 0, None), axis=1)
        union = area[i] + area[rest] - inter
        drop = inter > iou * np.maximum(union, 1e-9)
        if containment is not None:
            inside = inter > containment * np.maximum(np.minimum(area[i], area[rest]), 1e-9)
            drop |= inside & can_contain[rest]
        alive[rest[drop]] = False
    return order[np.asarray(keep, np.int64)].astype(np.int64)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def open_checked(model_path: str | Path, threads: int = 2):
    """An onnxruntime session of a bundled model, and its provenance: the JSON of the
    same stem beside it must exist and hold the ``.onnx``'s sha256 (``onnx_sha256``).
    Workers do not busy-wait after a run: they would take the cores from the stages that
    follow (flow and stereo ran 2x slower behind the detector).

    Raises:
        FileNotFoundError: the model or its provenance JSON is missing.
        ValueError: the model's sha256 differs from the provenance JSON.
    """
    import onnxruntime as ort

    model_path = Path(model_path)
    prov_path = model_path.with_suffix(".json")
    if not model_path.is_file():
        raise FileNotFoundError(f"model not found: {model_path}")
    if not prov_path.is_file():
        raise FileNotFoundError(f"model provenance file not found: {prov_path}")
    provenance = read_json_object(prov_path)
    expected = provenance.get("onnx_sha256")
    actual = _sha256(model_path)
    if actual != expected:
        raise ValueError(f"sha256 mismatch for {model_path.name}: got {actual}, "
                         f"expected {expected} from {prov_path.name}")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(threads)
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    session = ort.InferenceSession(str(model_path), opts, providers=["CPUExecutionProvider"])
    return session, provenance


class NanoDet:
    """NanoDet-m COCO-80 detector on onnxruntime, with tiling for wide frames.

    Wide (or tall) frames are cut into overlapping square tiles
    (:func:`tiles_for`), each resized to the 416x416 input; optionally the
    whole frame is also squashed into one input (helps for objects larger
    than a tile). Detections of all passes are mapped to full-image pixels
    and merged by per-class NMS (car, bus and truck counting as one class by
    default). Boxes cut by an inner tile edge are visited after uncut ones and
    are also removed when they lie mostly inside a kept box (the partial
    views of an object that a neighbouring tile sees whole).

    Args:
        model_path: the ``.onnx`` file; its provenance JSON (same stem,
            ``.json``) must sit beside it and hold ``onnx_sha256``.
        threads: onnxruntime intra-op threads.
        tile_overlap: minimum tile overlap, fraction of the tile side.
        tile_aspect: tile width over height (> 1: fewer, wider tiles on wide frames).
        full_frame: also run one squashed pass over the whole frame when it
            is not square.
        max_tile_side: optional cap on the tile side (see :func:`tiles_for`).
        containment: cross-tile suppression threshold on intersection over
            the smaller box's area (``None`` disables it).
        edge_margin: a box closer than this many pixels to an inner tile edge
            counts as cut by it.
        class_groups: groups of class ids that NMS treats as one class, so
            one object is not reported as both ``car`` and ``truck``; the
            kept box keeps its own class. Default: car, bus, truck
            (:data:`VEHICLE_GROUP`). ``()`` gives plain per-class NMS.

    Raises:
        FileNotFoundError: the model or its provenance JSON is missing.
        ValueError: the model's sha256 differs from the provenance JSON.
    """

    def __init__(
        self,
        model_path: str | Path = DEFAULT_MODEL,
        threads: int = 2,
        tile_overlap: float = 0.3,
        tile_aspect: float = 1.0,
        full_frame: bool = True,
        max_tile_side: int | None = None,
        containment: float | None = 0.8,
        edge_margin: float = 4.0,
        class_groups: Sequence[Sequence[int]] = (VEHICLE_GROUP,),
    ) -> None:
        self.model_path = Path(model_path)
        self.session, self.provenance = open_checked(self.model_path, threads)
        self.class_names: tuple[str, ...] = tuple(self.provenance.get("classes", COCO80))
        if len(self.class_names) != NUM_CLASSES:
            raise ValueError(f"{self.model_path.with_suffix('.json').name} lists {len(self.class_names)} "
                             "classes, expected 80")
        inp = self.session.get_inputs()[0]
        self.input_name: str = inp.name
        self.size: int = int(inp.shape[2])
        self.output_names: list[str] = [o.name for o in self.session.get_outputs()]
        self.tile_overlap = tile_overlap
        self.tile_aspect = tile_aspect
        self.full_frame = full_frame
        self.max_tile_side = max_tile_side
        self.containment = containment
        self.edge_margin = edge_margin
        self._nms_class = np.arange(NUM_CLASSES, dtype=np.int64)
        for group in class_groups:
            group = [int(c) for c in group]
            self._nms_class[group] = min(group)

    def infer(self, image_bgr: np.ndarray) -> dict[str, np.ndarray]:
        """Run the network on one image (resized to the input), raw outputs by name."""
        x = preprocess(image_bgr, self.size)
        return dict(zip(self.output_names, self.session.run(None, {self.input_name: x})))

    def regions(self, width: int, height: int) -> list[tuple[int, int, int, int]]:
        """The ``(x0, y0, w, h)`` regions :meth:`detect` runs the network on: the square
        tiles, widened by ``tile_aspect`` (the network then sees them squeezed sideways by
        that factor, which it tolerates well and which saves tiles on wide frames)."""
        if self.tile_aspect > 1.0 and width > height and (self.max_tile_side or height) >= height:
            tile_w = min(width, round(height * self.tile_aspect))
            # tiles_for on a frame tile_w high gives the x positions of tile_w-wide tiles
            regions = [(x0, 0, tile_w, height) for x0, _, _ in tiles_for(width, tile_w, self.size, self.tile_overlap)]
        else:
            regions = [(x0, y0, s, s) for x0, y0, s in
                       tiles_for(width, height, self.size, self.tile_overlap, self.max_tile_side)]
        if self.full_frame and regions != [(0, 0, width, height)]:
            regions.append((0, 0, width, height))
        return regions

    def detect(
        self, image_bgr: np.ndarray, score_threshold: float = 0.35, iou: float = 0.5
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Detect COCO objects in a full frame.

        Args:
            image_bgr: ``HxWx3`` ``uint8`` BGR frame of any size.
            score_threshold: minimum class score.
            iou: per-class NMS IoU threshold (within and across tiles).

        Returns:
            ``(boxes, scores, class_ids)``: ``Nx4`` ``float32`` xyxy boxes in
            full-image pixels, ``N`` ``float32`` scores (descending) and ``N``
            ``int64`` COCO class ids (names in :attr:`class_names`).
        """
        if image_bgr.ndim != 3 or image_bgr.shape[2] != 3:
            raise ValueError(f"expected an HxWx3 BGR image, got shape {image_bgr.shape}")
        height, width = image_bgr.shape[:2]
        boxes_l, scores_l, classes_l, cut_l = [], [], [], []
        for x0, y0, w, h in self.regions(width, height):
            crop = image_bgr[y0:y0 + h, x0:x0 + w]
            b, s, c = decode(self.infer(crop), self.size, score_threshold)
            if b.shape[0] == 0:
                continue
            b = b * np.array([w, h, w, h], np.float32) / self.size
            b += np.array([x0, y0, x0, y0], np.float32)
            m = self.edge_margin
            cut = np.zeros(b.shape[0], bool)
            if x0 > 0:
                cut |= b[:, 0] <= x0 + m
            if y0 > 0:
                cut |= b[:, 1] <= y0 + m
            if x0 + w < width:
                cut |= b[:, 2] >= x0 + w - m
            if y0 + h < height:
                cut |= b[:, 3] >= y0 + h - m
            boxes_l.append(b)
            scores_l.append(s)
            classes_l.append(c)
            cut_l.append(cut)
        if not boxes_l:
            return _EMPTY
        boxes = np.concatenate(boxes_l)
        scores = np.concatenate(scores_l)
        classes = np.concatenate(classes_l)
        cut = np.concatenate(cut_l)
        # Uncut boxes first (by score), then boxes cut by an inner tile edge.
        priority = scores - cut.astype(np.float32) * 2.0
        keep = nms_per_class(boxes, scores, self._nms_class[classes], iou, self.containment,
                             priority, containable=cut)
        keep = keep[np.argsort(-scores[keep], kind="stable")]
        return boxes[keep], scores[keep], classes[keep]
