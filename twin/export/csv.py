"""CSV: one row per object per frame, the table a Blender script (the Einstein Vision
course's rendering step) reads to place and animate the scene.

Convention: positions, sizes and velocities in the ego frame of that row's frame (x
forward, y left, z up); the column names carry the units (m, s, rad, m/s). A number the
scene does not know is an empty cell; categorical columns keep the scene's explicit
``unknown``. ``frame`` is the scene's frame index, ``timestamp_s`` its time since the
first frame; ``score`` the detection's confidence, ``confidence`` that of the 3D estimate.
"""

from __future__ import annotations

import csv
import io
from typing import BinaryIO, Iterable

from twin.schema import Frame, Object


COLUMNS = ("frame", "timestamp_s", "track_id", "class", "subclass", "x_m", "y_m", "z_m", "length_m", "width_m",
           "height_m", "yaw_rad", "vx_mps", "vy_mps", "vz_mps", "speed_mps", "motion", "brake", "indicator",
           "score", "confidence")


def _cells(values: list[float] | None, n: int) -> list:
    return list(values) if values is not None else [None] * n


def row(frame: Frame, obj: Object) -> list:
    """The CSV cells of one object (None for an unknown number)."""
    return [frame.index, frame.timestamp, obj.track_id, obj.cls, obj.subclass, *_cells(obj.center, 3),
            *_cells(obj.size, 3), obj.yaw, *_cells(obj.velocity, 3), obj.speed, obj.motion, obj.brake,
            obj.indicator, obj.score, obj.confidence]


def write(run, out: BinaryIO, frames: Iterable[Frame]) -> dict:
    text = io.TextIOWrapper(out, encoding="utf-8", newline="")
    table = csv.writer(text, lineterminator="\n")
    table.writerow(COLUMNS)
    n_frames = n_rows = 0
    for frame in frames:
        n_frames += 1
        for obj in frame.objects:
            # repr of a float round-trips exactly; None becomes the empty cell
            table.writerow(["" if v is None else v for v in row(frame, obj)])
            n_rows += 1
    text.flush()
    text.detach()  # the caller closes the file
    return {"frames": n_frames, "rows": n_rows}
