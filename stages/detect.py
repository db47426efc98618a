"""Detection stage: 2D boxes from the bundled NanoDet, a user's YOLO ONNX, or files.

Convention: boxes in image pixels ``(x1, y1, x2, y2)``; scores in [0, 1]. Vehicles,
people and other objects go to ``objects``; traffic lights to ``traffic_lights``; stop
signs to ``signs``. 3D fields stay null here (the lift stage fills them).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from twin.errors import InputError
from twin.flowfield import grey
from twin.geometry import Camera
from twin.kitti import KITTI_TO_TWIN, read_object_labels, read_tracking_labels
from twin.objects import Objects, box_containment, box_dict, box_iou
from twin.stage import Context, Stage, StageConfig, option
from twin.vocab import COCO_TO_TWIN, PART_PRONE, ROAD_CLASSES, VEHICLES

from .box_carry import carry, continues, follow
from .cone_proposals import find_cones
from .detectors import opened
from .draw import draw_boxes


@dataclass
class DetectConfig(StageConfig):
    backend: str = "nanodet"  # nanodet | yolo | files
    model: str = ""  # yolo: path of an Ultralytics-style ONNX export; nanodet: optional override
    boxes: str = ""  # files: KITTI label_2 folder, label_02/NNNN.txt file, or JSONL
    names: str = ""  # yolo: comma-separated class names when the model carries none
    score_threshold: float = option(0.35, 0, 1)
    iou: float = option(0.5, 0, 1)
    keep_other: bool = False  # keep COCO classes outside the twin's (as cls "other")
    tile_overlap: float = option(0.25, 0, lt=1)  # nanodet: overlap of the tiles that cover wide frames
    tile_aspect: float = option(1.35, 1)  # nanodet: tile width over height (3 tiles for 1242x375 instead of 5)
    full_frame: bool = False  # nanodet: one more squashed pass over the whole frame (large near objects)
    min_height: float = option(8.0, 0)  # px; smaller boxes are noise at any range that matters
    drop_parts: bool = True  # drop people / bikes inside a vehicle's box and vehicles' part boxes (drop_vehicle_*)
    union_height: float = option(1.25, 0)  # ... and vehicle boxes this much taller than a better one they hold (0: keep)
    confirm_people: bool = True  # nanodet: a second network (CenterNet) re-checks unsure people (confirm_unsure)
    confirm_below: float = option(0.6, 0, 1)  # ... those scored under this
    # a person box whose MoveNet keypoints score under this on average holds no body (a
    # barrier, a face behind a window): dropped (0 = no check); boxes under pose_min_px are
    # too small to tell
    pose_check: float = option(0.15, 0, 1)
    pose_min_px: float = option(30.0, 1)
    confirm_vehicles_below: float = option(0.6, 0, 1)  # nanodet: ... and vehicles scored under this (0: none)
    confirm_vehicles_max: int = option(4, 0)  # ... at most this many a frame, the least sure first (each ~40 ms)
    recheck: int = option(5, 1)  # video: a box the second network refused stays refused this many frames while it lasts
    # detectors: a road object whose height, standing where its box meets the road, is
    # outside these multiples of its class height is dropped (0 = no limit; road_geometry)
    height_ratio_min: float = option(0.55, 0)
    height_ratio_max: float = option(1.7, 0)
    # detectors: a road object scored from this up to score_threshold is kept when the road
    # agrees with it: its height there within geometry_fit times its class height and its
    # box at least geometry_min_px high (0 = no such second chance)
    geometry_score: float = option(0.25, 0, 1)
    geometry_fit: float = option(1.3, 1)
    geometry_min_px: float = option(40.0, 0)
    # video: a road object found in carry_after frames in a row and missed now is carried
    # by its corners' tracks (stages.box_carry) for up to carry frames, its score times
    # carry_decay a frame (0 = never carried)
    carry: int = option(3, 0)
    carry_after: int = option(2, 1)
    carry_decay: float = option(0.9, 0, 1)
    # video: the networks run on every N-th frame only (frame index a multiple of N); in
    # between, the last frame's road objects are carried as through a miss (needs carry > 0;
    # lights and signs are then found on those frames only). 1 = every frame. For speed:
    # N = 2 halves the detector's time, at a cost the README measures
    every: int = option(1, 1)
    # traffic cones from their paint (no bundled network knows them; stages.cone_proposals)
    cones: bool = True
    cone_min_height: float = option(12.0, 1)  # px


def road_agrees(det: Objects, camera, fit: float, min_px: float) -> np.ndarray:
    """``(N,)`` bool: road objects whose height, standing where their bottom meets the
    road, is within ``fit`` times their class height (either way), their box at least
    ``min_px`` high: the geometry vouches for them."""
    from twin.lifting import ground_heights, size_priors

    height, told = ground_heights(camera, det.xyxy)
    ratio = height / size_priors(det.cls.tolist())[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        close = np.abs(np.log(np.where(told, ratio, 1e9))) <= np.log(fit)
    return told & close & det.of_class(ROAD_CLASSES) & (det.xyxy[:, 3] - det.xyxy[:, 1] >= min_px)


def road_geometry(det: Objects, camera, lo: float, hi: float) -> Objects:
    """The detections the road's geometry allows, vehicles relabelled by their height.

    A car, truck, bus, motorcycle, bicycle or person standing where its box's bottom meets
    the road has a height (:func:`twin.lifting.ground_heights`). A truck or bus no taller
    than ``hi`` times a car is a car (the detector's vehicle classes blur; a bus is never
    1.7 m tall). Outside ``lo``..``hi`` times its class height (a truck or bus: from a
    car's to a bus's) the box is something else: a bus on a building, a far blob at the horizon that
    would be 20 m tall, a car half a metre high. Boxes cut by the image bottom or reaching
    above the horizon are kept as they are (nothing to tell)."""
    from twin.lifting import ground_heights, size_priors
    from twin.vocab import size_prior

    road = det.of_class(ROAD_CLASSES)
    if not road.any() or (lo <= 0 and hi <= 0):
        return det
    height, told = ground_heights(camera, det.xyxy)
    lo, hi = lo if lo > 0 else 0.0, hi if hi > 0 else np.inf
    car_h, big_h = size_prior("car")[2], max(size_prior("truck")[2], size_prior("bus")[2])
    cls = det.cls.copy()
    big = told & np.isin(cls.astype(str), ["truck", "bus"]) & (height <= hi * car_h)
    cls[big] = "car"
    own = size_priors(cls.tolist())[:, 2]
    large = np.isin(cls.astype(str), ["truck", "bus"])  # from a van's height to a double-decker's
    low = np.where(large, car_h, own) * lo
    high = np.where(large, big_h, own) * hi
    keep = ~(told & road & ((height < low) | (height > high)))
    out = Objects(det.xyxy, cls, det.score, det.key, det.fields)
    return out[keep]


def drop_vehicle_parts(det: Objects, share: float = 0.85, slack: float = 0.05) -> Objects:
    """Without the person / bike detections that are parts of a vehicle: a box lying at
    least ``share`` inside a higher-scoring car, truck or bus box without reaching above
    its top. A detector sees people in tail lights and mirrors; a real person behind a
    vehicle is taller than it and shows above its roof, and one in front of it is nearer
    and larger, so neither lies inside its box. The vehicle's box counts ``slack`` of its
    size larger at the sides and the bottom: two detections of one object disagree by a
    few pixels at their edges (a tail light's box sticks out of its car's by 1-3 px)."""
    b = det.xyxy
    veh, cand = det.of_class(VEHICLES), det.of_class(PART_PRONE)
    if not (veh.any() and cand.any()):
        return det
    p, v = b[cand], b[veh]
    w, h = v[:, 2] - v[:, 0], v[:, 3] - v[:, 1]
    grown = v + slack * np.column_stack((-w, np.zeros_like(h), w, h))
    inside = (box_containment(p, grown) >= share) & \
        (p[:, None, 1] >= v[None, :, 1]) & (det.score[veh][None, :] > det.score[cand][:, None])
    keep = np.ones(len(det), bool)
    keep[np.flatnonzero(cand)[inside.any(axis=1)]] = False
    return det[keep]


def drop_vehicle_doubles(det: Objects, share: float = 0.8, foot: float = 0.2, union: float = 0.0) -> Objects:
    """Without the vehicle boxes that are a part or a double of a better one: lying at
    least ``share`` inside a higher-scoring vehicle box with the bottom edge within
    ``foot`` of that box's height of its bottom (standing where it stands). A car seen
    behind a nearer one may lie inside the nearer one's box too, but it stands farther
    away: its bottom edge is higher in the image. With ``union`` > 0, also the boxes that
    hold a higher-scoring vehicle box standing where they stand and are at least ``union``
    times its height: one box over a car and what shows above its roof."""
    veh = np.flatnonzero(det.of_class(VEHICLES))
    if len(veh) < 2:
        return det
    b, sc = det.xyxy[veh], det.score[veh]
    h = b[:, 3] - b[:, 1]
    same_foot = np.abs(b[:, None, 3] - b[None, :, 3]) <= foot * h[None, :]
    inside = box_containment(b, b) >= share  # [i, j]: box i lies in box j
    better = sc[None, :] > sc[:, None]  # [i, j]: box j scores higher
    double = inside & same_foot & better
    if union > 0:
        holds = inside.T & same_foot.T & better
        double |= holds & (h[:, None] >= union * h[None, :])
    keep = np.ones(len(det), bool)
    keep[veh[double.any(axis=1)]] = False
    return det[keep]


def crop_around(image: np.ndarray, box, context: float = 3.0, min_side: int = 96) -> tuple[np.ndarray, int, int]:
    """A square crop ``context`` times the box's larger side (at least ``min_side`` px)
    centred on it, grey beyond the image border, and its top-left corner in the image."""
    x1, y1, x2, y2 = (float(v) for v in box)
    side = int(max(context * max(x2 - x1, y2 - y1), min_side))
    x0, y0 = int((x1 + x2 - side) / 2), int((y1 + y2 - side) / 2)
    h, w = image.shape[:2]
    a, b = max(x0, 0), max(y0, 0)
    c, d = min(x0 + side, w), min(y0 + side, h)
    crop = image[b:d, a:c]
    crop = cv2.copyMakeBorder(crop, b - y0, y0 + side - d, a - x0, x0 + side - c, cv2.BORDER_CONSTANT,
                              value=(114, 114, 114))
    return crop, x0, y0


def confirm_unsure(det: Objects, image: np.ndarray, second, below: float = 0.6, min_score: float = 0.2,
                   min_iou: float = 0.3, max_checks: int = 8, family: frozenset[str] = frozenset({"person"}),
                   known: np.ndarray | None = None, refused: np.ndarray | None = None) -> Objects:
    """Without the people (or other ``family`` members) that a second detector does not
    see. Each box of the family scored under ``below`` is looked at again in a crop around
    it (:func:`crop_around`), where it fills about a third of the crop; it stays when the
    answer of ``second(crops)`` (per crop: ``boxes`` in crop pixels, ``scores``, class
    names) for its crop holds one of the family of score ``min_score`` or more overlapping
    it by IoU ``min_iou``. At most ``max_checks`` boxes a frame are checked, the least
    confident first; the others stay, and so do the ``known`` ones (``(N,)`` bool: in a video, those
    continuing an object kept in the last frame, already checked). The ``refused`` ones
    (``(N,)`` bool: continuing a box refused a moment ago) go without a check.

    Two networks built and trained apart rarely share a mistake: on the real frames
    here NanoDet's unsure people that CenterNet did not confirm were all tail lights,
    headrests, a fire hydrant, a tanker's flank and a crossing sign, and the people it
    confirmed all real (scores 0.46-0.81 against none above 0.1)."""
    unsure = [i for i in np.argsort(det.score) if det.cls[i] in family and det.score[i] < below
              and (known is None or not known[i])]
    drop = {int(i) for i in unsure if refused is not None and refused[i]}
    unsure = [i for i in unsure if i not in drop]
    chosen = unsure[:max_checks]
    crops = [crop_around(image, det.xyxy[i]) for i in chosen]
    answers = second([c for c, _, _ in crops]) if chosen else []
    for i, (_, x0, y0), (boxes, scores, classes) in zip(chosen, crops, answers):
        ok = (np.array([c in family for c in classes], bool) & (np.asarray(scores) >= min_score))
        if not ok.any() or box_iou(det.xyxy[i:i + 1], np.asarray(boxes)[ok] + [x0, y0, x0, y0]).max() < min_iou:
            drop.add(int(i))
    if not drop:
        return det
    return det[np.array([i not in drop for i in range(len(det))], bool)]


def confirm_poses(det: Objects, image: np.ndarray, poses, min_score: float, min_px: float,
                  known: np.ndarray | None = None) -> Objects:
    """Without the people whose body the pose network does not find: the mean score of the
    17 keypoints ``poses(image, boxes)`` gives each person box at least ``min_px`` tall is
    under ``min_score``. ``known`` (``(N,)`` bool) ones, continuing a person kept in the last
    frame, stay unchecked. The checked rows keep their keypoints in the field ``pose``.

    On the KITTI object frames the detected people that match a labelled pedestrian scored
    0.19-0.52, while five of the fifteen false ones (a barrier, a face behind a van's window,
    ...) scored 0.05-0.17; synthetic walkers score 0.43-0.65."""
    h = det.xyxy[:, 3] - det.xyxy[:, 1]
    check = np.flatnonzero((det.cls == "person") & (h >= min_px) & (True if known is None else ~known))
    if not len(check):
        return det
    kps = poses(image, det.xyxy[check])
    looked = [None] * len(det)  # the keypoints go along as the field "pose" (the pose stage reuses them)
    for i, kp in zip(check, kps):
        looked[i] = kp
    det = replace(det, fields=det.fields | {"pose": looked})
    keep = np.ones(len(det), bool)
    keep[check[kps[:, :, 2].mean(axis=1) < min_score]] = False
    return det if keep.all() else det[keep]


def to_scene(det: Objects, width: int, height: int, margin: float = 2.0) -> dict:
    """Scene fragment of detections: the rows of ``objects`` (boxes touching the image
    border are ``truncated``; ``carried`` from the field of that name, where set) and
    ``traffic_lights``, each keyed by its index. Stop signs
    are not scene rows here: the signs stage reads them (product ``coco_signs``) beside
    its own proposals and owns ``signs``."""
    objects, lights = [], []
    carried = det.column("carried", 0)
    for (x1, y1, x2, y2), s, c, n in zip(det.xyxy.tolist(), det.score.tolist(), det.cls.tolist(), carried):
        box = box_dict((x1, y1, x2, y2))
        score = round(min(max(s, 0.0), 1.0), 4)
        if c == "traffic_light":
            lights.append({"key": len(lights), "score": score, "box": box})
        elif c == "stop_sign":
            continue
        else:
            trunc = x1 <= margin or y1 <= margin or x2 >= width - 1 - margin or y2 >= height - 1 - margin
            row = {"key": len(objects), "cls": c, "score": score, "box": box, "truncated": bool(trunc)}
            if n:
                row["carried"] = int(n)
            objects.append(row)
    return {"objects": objects, "traffic_lights": lights}


def with_cones(det: Objects, image: np.ndarray, camera: Camera | None, min_height: float,
               found: tuple[np.ndarray, np.ndarray] | None = None) -> Objects:
    """``det`` and the traffic cones of ``image`` (:func:`stages.cone_proposals.find_cones`,
    or ``found`` where they were found ahead) that are no part of a found object: not half
    inside any box (a vehicle's amber or red lamp, a worker's orange vest), not overlapping
    one by IoU 0.3."""
    boxes, scores = found if found is not None else find_cones(image, camera, min_height)
    keep = np.ones(len(boxes), bool)
    if len(boxes) and len(det):
        keep &= (box_containment(boxes, det.xyxy).max(axis=1) < 0.5) & (box_iou(boxes, det.xyxy).max(axis=1) < 0.3)
    n = int(keep.sum())
    if not n:
        return det
    return Objects.create(np.vstack([det.xyxy, boxes[keep]]), [*det.score.tolist(), *scores[keep].tolist()],
                          [*det.cls.tolist(), *["cone"] * n],
                          **{name: [*col, *([None] * n)] for name, col in det.fields.items()})


def frame_key(image_path: str | None, index: int) -> int:
    """The source's own frame number: digits ending the image file name, else the index."""
    if image_path:
        m = re.search(r"(\d+)$", Path(image_path).stem)
        if m:
            return int(m.group(1))
    return index


class BoxFiles:
    """Replayed boxes: KITTI object ``label_2/`` folder, tracking ``label_02/NNNN.txt``, or JSONL
    lines ``{"frame": 12, "cls": "car", "score": 0.9, "box": [x1, y1, x2, y2]}``."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._by_frame: dict[int, Objects] | None = None
        if self.path.is_dir():
            self.kind = "kitti-object"
        elif self.path.suffix == ".jsonl" and self.path.is_file():
            self.kind = "jsonl"
        elif self.path.suffix == ".txt" and self.path.is_file():
            self.kind = "kitti-tracking"
        else:
            raise InputError(f"boxes file or folder not found or unknown format: {self.path}")

    @staticmethod
    def _from_labels(labels) -> Objects:
        keep = [lb for lb in labels if lb.kind in KITTI_TO_TWIN]
        boxes = np.array([lb.box for lb in keep], np.float64).reshape(-1, 4)
        return Objects.create(boxes, np.ones(len(keep)), [KITTI_TO_TWIN[lb.kind] for lb in keep])

    def _load_all(self) -> dict[int, Objects]:
        if self.kind == "kitti-tracking":
            return {f: self._from_labels(lbs) for f, lbs in read_tracking_labels(self.path).items()}
        rows: dict[int, list] = {}
        for n, line in enumerate(self.path.read_text().splitlines()):
            if not line.strip():
                continue
            try:
                d = json.loads(line)
                rows.setdefault(int(d["frame"]), []).append(
                    (list(map(float, d["box"])), float(d.get("score", 1.0)), str(d["cls"])))
            except (ValueError, KeyError, TypeError):
                raise InputError(f"{self.path}:{n + 1}: expected {{frame, cls, score, box}}") from None
        return {f: Objects.create(np.array([r[0] for r in v]).reshape(-1, 4), [r[1] for r in v], [r[2] for r in v])
                for f, v in rows.items()}

    def get(self, key: int) -> Objects:
        if self.kind == "kitti-object":
            f = self.path / f"{key:06d}.txt"
            return self._from_labels(read_object_labels(f, key)) if f.is_file() else Objects.empty()
        if self._by_frame is None:
            self._by_frame = self._load_all()
        return self._by_frame.get(key, Objects.empty())


class Detect(Stage):
    """2D detection: bundled NanoDet (tiled for wide frames), a YOLO ONNX, or replayed boxes."""

    name = "detect"
    Config = DetectConfig
    provides = ("objects", "objects.cls", "objects.score", "objects.box", "objects.truncated", "objects.carried",
                "traffic_lights", "traffic_lights.score", "traffic_lights.box", "coco_signs", "person_poses")
    needs_previous = True  # carried boxes are tracked from the previous image
    stateful = True  # ... from the boxes of the previous frame

    def __init__(self, config: DetectConfig | None = None) -> None:
        super().__init__(config)
        c = self.config
        self._files = None
        self._net = None
        self._second = None
        self._pose_net = None
        self._memory: dict | None = None  # the last frame's road objects (stages.box_carry.carry)
        if c.backend == "files":
            if not c.boxes:
                raise InputError("detect backend 'files' needs --set detect.boxes=PATH")
            self._files = BoxFiles(c.boxes)
        elif c.backend not in ("nanodet", "yolo"):
            raise InputError(f"unknown detect backend '{c.backend}' (nanodet, yolo or files)")
        elif c.backend == "yolo" and not c.model:
            raise InputError("detect backend 'yolo' needs --set detect.model=PATH.onnx")

    @property
    def needs_image(self) -> bool:
        return self._files is None  # replayed boxes need no pixels

    def _network(self):
        """The ONNX model, loaded on first use (replayed boxes need none)."""
        if self._net is None:
            c = self.config
            if c.backend == "nanodet":
                from .detectors.nanodet import DEFAULT_MODEL, NanoDet

                self._net = opened(lambda: NanoDet(c.model or DEFAULT_MODEL, tile_overlap=c.tile_overlap,
                                                   tile_aspect=c.tile_aspect, full_frame=c.full_frame))
            else:
                from .detectors.yolo import YoloOnnx

                names = [n.strip() for n in c.names.split(",")] if c.names else None
                self._net = opened(lambda: YoloOnnx(c.model, names))
        return self._net

    def _poses(self, image: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """MoveNet's keypoints ``(N, 17, 3)`` of the people in ``boxes`` (loaded on first use)."""
        if self._pose_net is None:
            from .detectors.movenet import MoveNet

            self._pose_net = opened(MoveNet)
        return self._pose_net.poses(image, boxes)

    def _second_opinion(self, crops: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray, list[str]]]:
        """CenterNet's detections in each crop (loaded on first use; four crops a run),
        with twin class names."""
        if self._second is None:
            from .detectors.centernet import CenterNet

            self._second = opened(CenterNet)
        names = self._second.class_names
        return [(boxes, scores, [COCO_TO_TWIN.get(names[i], "other") for i in ids.tolist()])
                for boxes, scores, ids in self._second.detect_many(crops)]

    def detect(self, image: np.ndarray, camera: Camera | None = None) -> Objects:
        """The network's objects in ``image`` of a still (see :meth:`find`)."""
        return self.find(image, camera)[0]

    def _raw(self, image: np.ndarray, second: bool) -> Objects:
        """The network's boxes in ``image``, down to the geometry's score where the road's
        geometry vouches for unsure ones (``second``)."""
        c = self.config
        net = self._network()
        boxes, scores, ids = net.detect(image, score_threshold=c.geometry_score if second else c.score_threshold,
                                        iou=c.iou)
        return Objects.create(boxes, scores, [COCO_TO_TWIN.get(net.class_names[i], "other") for i in ids.tolist()])

    def prefetch(self, frame) -> dict | None:
        """What needs the image alone (the runner's second thread makes it for the next frame
        while this one is made): the network's boxes (``raw``; None on a frame the networks
        skip) and the paint's cones (``cones``: boxes, scores)."""
        if self._files is not None:
            return None
        c = self.config
        second = 0 < c.geometry_score < c.score_threshold
        return {"raw": None if self._skips(frame.index) else self._raw(frame.image, second),
                "cones": find_cones(frame.image, frame.calib.camera, c.cone_min_height) if c.cones else None}

    def _skips(self, index: int) -> bool:
        """Whether frame ``index`` of a video is one the networks skip (``every``)."""
        c = self.config
        return c.every > 1 and c.carry > 0 and index % c.every != 0

    def find(self, image: np.ndarray, camera: Camera | None = None, memory: dict | None = None,
             raw: Objects | None = None) -> tuple[Objects, dict]:
        """The network's objects in ``image``, and the boxes the second network refused
        (``xyxy``, ``cls``, ``age``: frames since first refused). With the ``camera`` the road's geometry
        refuses impossible ones (:func:`road_geometry`) and vouches for unsure ones
        (:func:`road_agrees`, scored from ``geometry_score``); a second network checks
        unsure people and vehicles (:func:`confirm_unsure`), except those that continue
        an object of the last frame's ``memory`` (:func:`stages.box_carry.carry`); boxes
        continuing one it refused in the last ``recheck`` frames go unchecked. ``raw``:
        the network's boxes when :meth:`prefetch` made them already (with a camera)."""
        c = self.config
        refused: dict = {}
        second = camera is not None and 0 < c.geometry_score < c.score_threshold
        det = raw if raw is not None else self._raw(image, second)
        if camera is not None:
            det = road_geometry(det, camera, c.height_ratio_min, c.height_ratio_max)
            if second:
                det = det[(det.score >= c.score_threshold) | road_agrees(det, camera, c.geometry_fit, c.geometry_min_px)]
        if c.drop_parts:
            det = drop_vehicle_doubles(drop_vehicle_parts(det), union=c.union_height)
        if c.backend == "nanodet" and (c.confirm_people or c.confirm_vehicles_below):
            before = det
            gone = (memory or {}).get("refused") or {}
            j = follow(np.asarray(gone.get("xyxy", []), np.float64).reshape(-1, 4), list(gone.get("cls", [])),
                       det.xyxy, det.cls.tolist(), min_iou=0.5)
            age = np.array([gone["age"][k] + 1 if k >= 0 else 0 for k in j], int)
            cached = (j >= 0) & (age < c.recheck)
            row = dict(zip(det.key.tolist(), range(len(det))))

            def refused_of(d: Objects) -> np.ndarray:  # the cached refusals of the rows still in d
                return cached[[row[k] for k in d.key.tolist()]]

            if c.confirm_people:
                det = confirm_unsure(det, image, self._second_opinion, c.confirm_below, known=continues(det, memory),
                                     refused=refused_of(det))
            if c.confirm_vehicles_below:
                det = confirm_unsure(det, image, self._second_opinion, c.confirm_vehicles_below,
                                     max_checks=c.confirm_vehicles_max, family=VEHICLES, known=continues(det, memory),
                                     refused=refused_of(det))
            if c.pose_check > 0:
                det = confirm_poses(det, image, self._poses, c.pose_check, c.pose_min_px, known=continues(det, memory))
            kept = set(det.key.tolist())
            out = [i for i, k in enumerate(before.key.tolist()) if k not in kept]
            refused = {"xyxy": before.xyxy[out].round(2).tolist(), "cls": [before.cls[i] for i in out],
                       "age": [int(age[i]) if cached[i] else 0 for i in out]}
        return det, refused

    def state_dict(self) -> dict | None:
        return self._memory

    def load_state(self, state: dict | None) -> None:
        self._memory = state

    def process(self, ctx: Context) -> dict:
        c = self.config
        k = ctx.calib.camera.intrinsics
        refused: dict = {}
        video = self._files is None and c.carry and not ctx.frame.still and ctx.previous is not None
        skip = video and bool(self._memory) and self._skips(ctx.frame.index)
        if self._files is not None:  # replayed boxes are taken as they are
            det = self._files.get(frame_key(ctx.frame.image_path, ctx.frame.index))
        elif skip:  # the networks rest: everything of the last frame is carried
            det, refused = Objects.empty(), self._memory.get("refused") or {}
        else:
            det, refused = self.find(ctx.frame.image, ctx.calib.camera, self._memory if video else None,
                                     raw=(ctx.prefetched or {}).get("raw"))
        h = det.xyxy[:, 3] - det.xyxy[:, 1]
        det = det[(h >= c.min_height) & (c.keep_other | (det.cls != "other"))]
        if self._files is None and c.carry and not ctx.frame.still:
            memory = self._memory if ctx.previous is not None else None
            images = (grey(ctx.previous.image), grey(ctx.frame.image)) if memory else (None, None)
            det, self._memory = carry(*images, det, memory, max(c.carry, c.every - 1), 1 if skip else c.carry_after,
                                      c.carry_decay)
            self._memory["refused"] = refused
        if self._files is None and c.cones:  # after the carried boxes: their lamps are no cones either
            det = with_cones(det, ctx.frame.image, ctx.calib.camera, c.cone_min_height,
                             (ctx.prefetched or {}).get("cones"))
        scene = to_scene(det, k.width, k.height)
        rows = [p for p, cls in zip(det.column("pose"), det.cls) if cls not in ("traffic_light", "stop_sign")]
        ctx.provide("person_poses", {key: p for key, p in enumerate(rows) if p is not None})  # keys as to_scene's
        stops = det[det.cls == "stop_sign"]
        ctx.provide("coco_signs", stops)
        if ctx.frame.load_image is not None:
            everything = scene["objects"] + [dict(x, cls="traffic_light") for x in scene["traffic_lights"]] + \
                [{"cls": "stop_sign", "score": sc, "box": box_dict(b)} for b, sc in zip(stops.xyxy, stops.score)]
            ctx.debug("boxes", lambda: draw_boxes(ctx.frame.image, everything,
                                                  lambda o: f"{o['cls']} {o['score']:.2f}"))
        return scene
