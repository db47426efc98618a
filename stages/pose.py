"""Pose stage: the 17 COCO keypoints of each person (``objects.keypoints``), from the bundled
MoveNet Lightning on a crop around the person's box (:mod:`stages.detectors.movenet`).

3D: a person is thin next to its range, so each keypoint's ray meets the upright plane
through the person's lifted centre that faces the camera; the feet land where the
bottom-edge lifting put them (on the road plane) and the body's height follows from the
same range, never from a separate guess.

Convention: ``uv`` px in the frame, ``score`` in [0, 1], ``xyz`` ego frame (m), keypoints
in :data:`twin.vocab.COCO_KEYPOINTS` order. Debug image: ``pose`` (skeletons on the frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from twin.geometry import Camera
from twin.objects import rows
from twin.palette import SKELETON, to_bgr
from twin.stage import Context, Stage, StageConfig, option
from twin.vocab import COCO_KEYPOINTS, COCO_SKELETON

from .detectors import opened
from .detectors.movenet import PAD, MoveNet


@dataclass
class PoseConfig(StageConfig):
    min_height: float = option(48.0, 1)  # px: smaller people get no pose (too few pixels a limb)
    max_people: int = option(6, 0)  # a frame: the tallest boxes first (each costs a network run)
    pad: float = option(PAD, 1, 3)  # crop side over the box's longer side
    min_score: float = option(0.1, 0, 1)  # keypoints the network scores lower are left out
    # a keypoint this share of the box's size outside it is a neighbour's joint (people who
    # overlap share a crop, and MoveNet follows the clearer limb): its score becomes 0
    margin: float = option(0.1, 0)
    threads: int = option(2, 1)


def lift_keypoints(camera: Camera, uv: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Ego-frame points ``(N, 3)`` where the rays of pixels ``uv`` ``(N, 2)`` meet the upright
    plane through ``centre`` (ego, m) whose normal is the horizontal line of sight to it
    (NaN where a ray runs parallel to it or away)."""
    c = np.asarray(centre, np.float64)
    n = c[:2] - camera.t[:2]
    if not np.hypot(*n) > 1e-6:
        return np.full((len(uv), 3), np.nan)
    n = np.array([n[0], n[1], 0.0]) / np.hypot(*n)
    rays = camera.pixel_to_ray(uv) @ camera.R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        s = ((c - camera.t) @ n) / (rays @ n)
    s = np.where(np.isfinite(s) & (s > 0), s, np.nan)
    return camera.t + rays * s[:, None]


def pose_people(net, image: np.ndarray, boxes: np.ndarray, c: PoseConfig, known: list | None = None) -> np.ndarray:
    """``(N, 17, 3)`` keypoints (u, v px, score) of the people in ``boxes`` ``(N, 4)``, those
    outside their own box (by ``c.margin`` of its size) scored 0. ``known``: per box, its
    keypoints where the network already ran on it with the same crop (else None)."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    known = known if known is not None and c.pad == PAD else [None] * len(boxes)
    todo = [i for i, k in enumerate(known) if k is None]
    kps = np.zeros((len(boxes), 17, 3))
    if todo:
        kps[todo] = net.poses(image, boxes[todo], c.pad)
    for i, k in enumerate(known):
        if k is not None:
            kps[i] = k
    b = np.asarray(boxes, np.float64).reshape(-1, 1, 4)
    m = c.margin * np.maximum(b[..., 2] - b[..., 0], b[..., 3] - b[..., 1])
    inside = ((kps[..., 0] >= b[..., 0] - m) & (kps[..., 0] <= b[..., 2] + m)
              & (kps[..., 1] >= b[..., 1] - m) & (kps[..., 1] <= b[..., 3] + m))
    kps[..., 2] *= inside
    return kps


def keypoint_rows(kp: np.ndarray, xyz: np.ndarray | None, min_score: float) -> list[dict]:
    """One person's keypoints ``(17, 3)`` (u, v, score) as scene rows, the unsure left out."""
    out = []
    for k, (u, v, s) in enumerate(kp.tolist()):
        if s < min_score:
            continue
        row = {"name": COCO_KEYPOINTS[k], "uv": [round(u, 1), round(v, 1)], "score": round(s, 3)}
        if xyz is not None and np.isfinite(xyz[k]).all():
            row["xyz"] = [round(float(x), 3) for x in xyz[k]]
        out.append(row)
    return out


class Pose(Stage):
    """Pedestrian pose: MoveNet keypoints on each person box, lifted onto the person's range."""

    name = "pose"
    Config = PoseConfig
    consumes = ("objects.box", "objects.cls")
    # ground: the measured road plane the centres stand on; person_poses: keypoints detect made
    uses = ("objects.center", "ground", "person_poses")
    provides = ("objects.keypoints",)

    def __init__(self, config: PoseConfig | None = None) -> None:
        super().__init__(config)
        self._net: MoveNet | None = None

    @property
    def net(self) -> MoveNet:
        if self._net is None:  # opened on first use: a run with no people to pose loads no model
            self._net = opened(lambda: MoveNet(threads=self.config.threads))
        return self._net

    def poses(self, image: np.ndarray, boxes: np.ndarray, pad: float) -> np.ndarray:
        """The network's keypoints of ``boxes`` (:meth:`MoveNet.poses`), opening it if need be."""
        return self.net.poses(image, boxes, pad)

    def chosen(self, ctx: Context):
        """The frame's people this stage poses: tall enough, the tallest ``max_people``."""
        c = self.config
        objs = ctx.objects
        objs = objs[objs.has("box") & (objs.cls == "person")]
        h = objs.xyxy[:, 3] - objs.xyxy[:, 1]
        order = np.argsort(-h, kind="stable")
        return objs[order[h[order] >= c.min_height][:c.max_people]]

    def process(self, ctx: Context) -> dict:
        c = self.config
        people = self.chosen(ctx)
        if not len(people):
            return {}
        made = ctx.product("person_poses") or {}
        kps = pose_people(self, ctx.frame.image, people.xyxy, c, [made.get(int(k)) for k in people.key])
        ground = ctx.product("ground")
        cam = ground.camera if ground is not None else ctx.calib.camera
        centres = people.column("center")
        out = []
        for kp, centre in zip(kps, centres):
            xyz = lift_keypoints(cam, kp[:, :2], np.asarray(centre)) if centre is not None else None
            out.append(keypoint_rows(kp, xyz, c.min_score))
        ctx.debug("pose", lambda: draw_poses(ctx.frame.image, kps, c.min_score))
        return {"objects": rows(people.key, keypoints=out)}


def draw_poses(image: np.ndarray, kps: np.ndarray, min_score: float) -> np.ndarray:
    """The frame with each person's skeleton: bones between keypoints both scored at least
    ``min_score``, joints as dots."""
    out = image.copy()
    colour = to_bgr(SKELETON)
    for kp in kps:
        sure = kp[:, 2] >= min_score
        for a, b in COCO_SKELETON:
            if sure[a] and sure[b]:
                cv2.line(out, tuple(int(x) for x in kp[a, :2].round()), tuple(int(x) for x in kp[b, :2].round()),
                         colour, 2, cv2.LINE_AA)
        for u, v in kp[sure, :2].round().astype(int).tolist():
            cv2.circle(out, (u, v), 3, colour, -1, cv2.LINE_AA)
    return out
