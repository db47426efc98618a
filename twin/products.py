"""Every in-memory product that passes between stages, declared in one place.

A product is what one stage computes for a frame and later stages of the same frame
read, but that the scene JSON does not hold (a flow field, a disparity map). Its
provider declares it in ``provides``, consumers in ``consumes`` or ``uses``
(:mod:`twin.stage`). Products live for one frame in the runner's store; when a resumed
run recomputes a stage, the runner first recomputes the products it reads, so a resumed
frame is byte-identical to an uninterrupted one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import Camera, transform

#: name -> what it is (the type and its convention)
PRODUCTS: dict[str, str] = {
    "flow": "twin.flowfield.FlowResult: dense flow from the previous to this frame, its ego flow and "
            "background model (stage flow)",
    "disparity": "twin.products.StereoResult: disparity, depth and point cloud of the rectified pair (stage stereo)",
    "lifted": "twin.objects.Objects: each object's ground-plane lifting before any refinement, by key: "
              "center, size, confidence (ego frame, m) and near_depth, near_sigma (camera depth of the near "
              "face and its error, m), ground_depth, ground_sigma (the same from the bottom edge on the road "
              "alone, NaN where there is none) (stage lift)",
    "ground": "twin.products.GroundPlane: the road plane under the ego this frame (pitch, roll of the camera "
              "to it, camera height, the error of the pitch), smoothed over time; lifting, lanes and motion use "
              "it (stage ego)",
    "coco_signs": "twin.objects.Objects: the detector's COCO stop-sign boxes and scores, which the signs stage "
                  "classifies beside its own proposals (stage detect)",
    "person_poses": "dict[int, numpy.ndarray]: MoveNet's keypoints (17, 3: u, v px, score; crop pad "
                    "stages.detectors.movenet.PAD) of the person boxes the detect stage looked at for a body, by "
                    "object key, so the pose stage need not run the network on them again (stage detect)",
    "shape_yaw": "dict[int, float]: heading (rad, ego frame) of vehicles from the rectangle fitted to their "
                 "stereo points seen from above, by object key (stage stereo)",
}


@dataclass
class StereoResult:
    """One frame's stereo output, with the matching settings that make its error model.

    Convention: ``disparity (H, W)`` float32 in full-resolution px and ``depth (H, W)``
    float32 in m, NaN unknown; ``xyz (N, 3)`` float32 ego-frame points and ``rgb (N, 3)``
    uint8 their colours."""

    disparity: np.ndarray
    depth: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray
    scale: float  # matching resolution relative to the image
    block_size: int  # matched block side, px at matching resolution
    disparity_sigma: float  # px at matching resolution
    box_samples: int  # pixels sampled in a box for its depth statistic
    depth_gate: float  # a box's depth is looked for within this many sigmas of its monocular range ...
    depth_gate_floor: float  # ... and at least this fraction of it


@dataclass(frozen=True)
class GroundPlane:
    """The road plane under the ego, measured this frame: the camera's mounting relative
    to it, which replaces the calibrated one where objects are put on the road.

    Convention: ``camera`` is the frame's calibrated camera mounted on the plane (its ego
    frame's z axis the plane's up); in the scene, its ``pitch`` and ``roll`` (rad, as
    :func:`twin.geometry.mounting_rotation`) and ``height`` of the optical centre above the road, m;
    ``source`` says what measured it ("mono": the road's homography between frames,
    whose scale is the calibrated height; "stereo"); ``pitch_sigma`` the error of its
    pitch (rad), by which lifting weighs a bottom edge's range."""

    camera: Camera
    source: str
    updated: bool = True  # measured on this frame (else carried from an earlier one)
    pitch_sigma: float | None = None  # rad: the error of its tilt (None: not known)

    @classmethod
    def from_normal(cls, calibrated: Camera, normal: np.ndarray, source: str,
                    height: float | None = None, updated: bool = True,
                    pitch_sigma: float | None = None) -> "GroundPlane":
        """The plane of unit ``normal`` (camera frame, pointing down to the road) at
        ``height`` (default the calibrated one) below the camera: the calibrated ego frame
        turned by the least rotation that makes its z axis the plane's up."""
        up = calibrated.R @ -np.asarray(normal, np.float64)  # in the calibrated ego frame
        up /= np.linalg.norm(up)
        axis = np.cross(up, [0.0, 0.0, 1.0])
        s, c = float(np.linalg.norm(axis)), float(up[2])
        if s < 1e-12:
            Q = np.eye(3)
        else:
            k = axis / s
            Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
            Q = np.eye(3) + s * Kx + (1 - c) * Kx @ Kx  # Rodrigues: turns up onto z
        t = calibrated.t.copy()
        t[2] = calibrated.height if height is None else height
        return cls(Camera(calibrated.intrinsics, transform(Q @ calibrated.R, t)), source, updated, pitch_sigma)

    def as_scene(self) -> dict:
        cam = self.camera
        out = {"pitch": round(cam.pitch, 5), "roll": round(cam.roll, 5), "height": round(cam.height, 4),
               "source": self.source}
        if self.pitch_sigma is not None:
            out["pitch_sigma"] = round(self.pitch_sigma, 6)
        return out
