"""Calibration files: KITTI layouts and twin's own YAML/JSON format.

twin's format (YAML or JSON, same keys)::

    camera: {fx: 721.5, fy: 721.5, cx: 609.6, cy: 172.9, width: 1242, height: 375,
             dist: [k1, k2, p1, p2, k3]}          # dist optional
    mounting: {height: 1.65, pitch: 0.0, roll: 0.0, yaw: 0.0}   # m, rad (see twin.geometry)
    # or instead of mounting: T_ego_cam: 4x4 rows
    stereo: {baseline: 0.54, doffs: 0.0}          # optional, m / px

KITTI rectified cameras are close to level; their camera height is 1.65 m (KITTI setup).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from .errors import InputError
from .geometry import Camera, Intrinsics, StereoRig, mounting_rotation, transform

KITTI_CAMERA_HEIGHT = 1.65
OFF_CENTRE = 0.25  # of the frame's width/height: farther, a principal point is not these frames'


@dataclass(frozen=True)
class Calibration:
    """A reference camera on the ego vehicle and, for stereo sources, the rig."""

    camera: Camera
    baseline: float | None = None
    doffs: float = 0.0

    def __post_init__(self) -> None:
        if self.baseline is not None and not (math.isfinite(self.baseline) and self.baseline > 0):
            raise ValueError(f"stereo baseline must be a positive number of metres, got {self.baseline}")
        if not math.isfinite(self.doffs):
            raise ValueError(f"stereo doffs must be finite, got {self.doffs}")

    @property
    def stereo(self) -> StereoRig | None:
        return StereoRig(self.camera, self.baseline, self.doffs) if self.baseline else None

    def to_dict(self) -> dict:
        k = self.camera.intrinsics
        d: dict = {"camera": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy,
                              "width": k.width, "height": k.height, "dist": list(k.dist)},
                   "T_ego_cam": self.camera.T_ego_cam.round(12).tolist()}
        if self.baseline:
            d["stereo"] = {"baseline": self.baseline, "doffs": self.doffs}
        return d


def read_kv(path: Path) -> dict[str, np.ndarray]:
    """``key: v v v`` or ``key v v v`` lines (all KITTI calibration files) to float arrays."""
    out: dict[str, np.ndarray] = {}
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text calibration file") from None
    for line in text.splitlines():
        parts = line.replace(":", " ", 1).split()
        if len(parts) < 2:
            continue
        try:
            out[parts[0]] = np.array([float(x) for x in parts[1:]])
        except ValueError:
            continue  # e.g. calib_time in raw files
    return out


def _from_projection(P: np.ndarray, width: int, height: int, right: np.ndarray | None) -> Calibration:
    P = P.reshape(3, 4)
    cx, cy = float(P[0, 2]), float(P[1, 2])
    intr = Intrinsics(float(P[0, 0]), float(P[1, 1]), cx, cy, width, height)
    # KITTI files do not record their image size; a principal point far off the centre of
    # these frames says the file was made for frames of another size
    if abs(cx - width / 2) > OFF_CENTRE * width or abs(cy - height / 2) > OFF_CENTRE * height:
        raise ValueError(f"its principal point ({cx:.1f}, {cy:.1f}) lies far off the centre of the "
                         f"{width}x{height} frames: it was made for frames of another size")
    cam = Camera.mounted(intr, KITTI_CAMERA_HEIGHT)
    baseline = None
    if right is not None:
        baseline = float((P[0, 3] - right.reshape(3, 4)[0, 3]) / P[0, 0])
    return Calibration(cam, baseline if baseline and baseline > 0 else None)


def load_kitti(path: str | Path, width: int, height: int, camera: int = 2) -> Calibration:
    """Calibration of KITTI colour camera ``camera`` (2 = left, its right partner 3).

    Reads the object (``calib/*.txt``), tracking (``calib/NNNN.txt``), odometry
    (``calib.txt``) and raw (``calib_cam_to_cam.txt``) layouts.
    """
    path = Path(path)
    kv = read_kv(path)
    right = camera + 1
    for key, rkey in ((f"P{camera}", f"P{right}"), (f"P_rect_0{camera}", f"P_rect_0{right}")):
        if key in kv:
            for k in (key, rkey):
                if k in kv and kv[k].size != 12:
                    raise InputError(f"{path}: {k} has {kv[k].size} numbers, a projection matrix has 12")
                if k in kv and not np.isfinite(kv[k]).all():
                    raise InputError(f"{path}: {k} holds a number that is not finite")
            try:
                return _from_projection(kv[key], width, height, kv.get(rkey))
            except ValueError as e:
                raise InputError(f"{path}: {key}: {e}") from None
    raise InputError(f"{path}: no P{camera} / P_rect_0{camera} projection matrix found")


def load(path: str | Path, width: int | None = None, height: int | None = None) -> Calibration:
    """Load twin YAML/JSON or any KITTI calibration file; image size from the file or arguments."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"calibration file not found: {path}")
    if path.suffix.lower() == ".txt":
        if width is None or height is None:
            raise InputError(f"{path}: KITTI calibration needs the image size")
        return load_kitti(path, width, height)
    try:
        text = path.read_text()
        data = json.loads(text) if path.suffix.lower() == ".json" else yaml.safe_load(text)
        return from_dict(data, width, height)
    except (yaml.YAMLError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: malformed calibration ({type(e).__name__})") from None
    except RecursionError:
        raise InputError(f"{path}: malformed calibration (nested too deeply)") from None
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"{path}: malformed calibration: {e}") from None


def from_dict(data: dict, width: int | None = None, height: int | None = None) -> Calibration:
    if not isinstance(data, dict) or "camera" not in data:
        raise ValueError("missing 'camera' section")
    c = data["camera"]
    intr = Intrinsics(float(c["fx"]), float(c["fy"]), float(c["cx"]), float(c["cy"]),
                      int(c.get("width") or width or 0), int(c.get("height") or height or 0),
                      tuple(float(x) for x in c.get("dist") or ()))
    if "T_ego_cam" in data:
        T = np.asarray(data["T_ego_cam"], dtype=np.float64)
    else:
        m = data.get("mounting") or {}
        if "height" not in m:
            raise ValueError("needs 'mounting: {height: ...}' or 'T_ego_cam'")
        T = transform(mounting_rotation(float(m.get("pitch", 0)), float(m.get("roll", 0)),
                                        float(m.get("yaw", 0))), [0.0, 0.0, float(m["height"])])
    stereo = data.get("stereo") or {}
    return Calibration(Camera(intr, T), float(stereo["baseline"]) if stereo.get("baseline") else None,
                       float(stereo.get("doffs", 0.0)))


def save(calib: Calibration, path: str | Path, extra: dict | None = None) -> None:
    from .io import atomic_write_text

    data = calib.to_dict() | (extra or {})
    path = Path(path)
    text = json.dumps(data, indent=2) if path.suffix == ".json" else yaml.safe_dump(data, sort_keys=False, default_flow_style=None)
    atomic_write_text(path, text)
