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

#: name -> what it is (the type and its convention)
PRODUCTS: dict[str, str] = {
    "flow": "twin.flowfield.FlowResult: dense flow from the previous to this frame, its ego flow and "
            "background model (stage flow)",
    "disparity": "twin.products.StereoResult: disparity, depth and point cloud of the rectified pair (stage stereo)",
    "lifted": "twin.objects.Objects: each object's ground-plane lifting before any refinement, by key: "
              "center, size, confidence (ego frame, m) and near_depth, near_sigma (camera depth of the near "
              "face and its error, m) (stage lift)",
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
