"""KITTI label and OXTS files, shared by detection replay and the evaluations.

Convention: KITTI ``location`` is the bottom centre of the 3D box in the rectified
camera-2 frame (OpenCV axes, metres); ``dims`` are height, width, length (m);
``rotation_y`` is the yaw about the camera y axis (rad).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError

# s between KITTI camera frames: the cameras fire at about 9.65 Hz, not 10 (odometry times.txt);
# layouts without timestamps (tracking, raw without timestamps.txt) use it
FRAME_INTERVAL = 0.10361

# KITTI class -> twin class (Van counts as car; Misc and DontCare are not objects)
KITTI_TO_TWIN = {"Car": "car", "Van": "car", "Truck": "truck", "Pedestrian": "person",
                 "Person_sitting": "person", "Cyclist": "bicycle", "Tram": "other"}


@dataclass(frozen=True)
class Label:
    frame: int
    track_id: int  # -1 in the object layout
    kind: str  # KITTI class name
    truncated: float
    occluded: int
    alpha: float
    box: tuple[float, float, float, float]  # x1 y1 x2 y2, px
    dims: tuple[float, float, float]  # h w l, m
    location: tuple[float, float, float]  # x y z, camera frame, m
    rotation_y: float

    @property
    def height_px(self) -> float:
        return self.box[3] - self.box[1]


def _parse(fields: list[str], frame: int, track_id: int, path: Path, line_no: int) -> Label:
    try:
        v = [float(x) for x in fields[1:15]]
        return Label(frame, track_id, fields[0], v[0], int(v[1]), v[2], (v[3], v[4], v[5], v[6]),
                     (v[7], v[8], v[9]), (v[10], v[11], v[12]), v[13])
    except (ValueError, IndexError):
        raise InputError(f"{path}:{line_no}: malformed KITTI label line") from None


def read_object_labels(path: str | Path, frame: int = 0) -> list[Label]:
    """One ``label_2/NNNNNN.txt`` file (object layout)."""
    path = Path(path)
    return [_parse(line.split(), frame, -1, path, n + 1)
            for n, line in enumerate(path.read_text().splitlines()) if line.strip()]


def read_tracking_labels(path: str | Path) -> dict[int, list[Label]]:
    """One ``label_02/NNNN.txt`` file (tracking layout), labels by frame."""
    path = Path(path)
    out: dict[int, list[Label]] = {}
    for n, line in enumerate(path.read_text().splitlines()):
        f = line.split()
        if not f:
            continue
        try:
            frame, tid = int(f[0]), int(f[1])
        except (ValueError, IndexError):
            raise InputError(f"{path}:{n + 1}: malformed KITTI tracking label line") from None
        out.setdefault(frame, []).append(_parse(f[2:], frame, tid, path, n + 1))
    return out


def read_oxts(path: str | Path) -> np.ndarray:
    """OXTS rows (30 columns: 8 vf forward speed m/s, 9 vl, 22 wu yaw rate rad/s, ...)."""
    try:
        rows = np.loadtxt(path, ndmin=2)
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: cannot read OXTS ({e})") from None
    if rows.shape[1] < 23:
        raise InputError(f"{path}: OXTS rows have {rows.shape[1]} columns, expected 30")
    return rows
