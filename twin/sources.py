"""Frame sources: video files, image folders, stereo folders, KITTI layouts, synthetic runs.

Every source is random-access (``len`` and ``source.frame(i)``) so an interrupted run can
resume anywhere; images decode lazily. Calibration comes from the layout where it has
one (KITTI, synthetic) or from ``--calib FILE``.
"""

from __future__ import annotations

import json
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from . import calib as calib_io
from .calib import Calibration
from .geometry import Camera
from .errors import InputError
from .io import native_stderr
from .kitti import FRAME_INTERVAL, read_oxts
from .stage import FrameInput

IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".webp"}
VIDEO_EXTS = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg"}
MIN_SIDE = 32  # px: below this no detector, flow or lane mask has anything to work on
KINDS = ("video", "images", "stereo", "synthetic", "kitti-raw", "kitti-tracking",
         "kitti-odometry", "kitti-object")


#: what libjpeg / libpng say about an image they could only partly decode
DECODE_FAILURES = ("premature end", "corrupt jpeg", "error")


def read_image(path: Path) -> np.ndarray:
    """BGR ``(H, W, 3)`` uint8 of an image file; a file that does not decode whole (a
    truncated JPEG decodes partly, with a warning) is an InputError whose one line holds
    what the decoder said."""
    try:
        data = np.fromfile(path, np.uint8)
    except OSError as e:
        raise InputError(f"cannot read image {path}: {e.strerror or e}") from None
    with native_stderr() as said:
        img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    noise = " ".join(said[0].split())
    if img is None or any(w in noise.lower() for w in DECODE_FAILURES):
        raise InputError(f"cannot decode image: {path}" + (f" ({noise[:160]})" if noise else ""))
    return img


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file."""
    img = read_image(path)
    return img.shape[1], img.shape[0]


def numbering_cuts(files: list[Path]) -> frozenset[int]:
    """Frames whose file number jumps from the one before by more than three times the
    sequence's usual step (``0049.jpg`` then ``0100.jpg``: the frames between are missing,
    the motion between the two is not one step's). Files not all numbered give none."""
    nums = [re.search(r"(\d+)$", p.stem) for p in files]
    if len(files) < 3 or not all(nums):
        return frozenset()
    steps = np.diff([int(m.group(1)) for m in nums])
    if np.any(steps <= 0):
        return frozenset()
    usual = float(np.median(steps))
    return frozenset(int(i) + 1 for i in np.flatnonzero(steps > 3 * usual))


def thumbnail(image: np.ndarray) -> np.ndarray:
    """The 64x48 grey thumbnail :func:`scene_cut` compares."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return cv2.resize(grey, (64, 48), interpolation=cv2.INTER_AREA)


def thumbnails_cut(ta: np.ndarray, tb: np.ndarray) -> bool:
    """:func:`scene_cut` on two :func:`thumbnail` images."""
    if min(ta.std(), tb.std()) < 4.0:
        return False  # a blank frame (a dropout, a flash) shows no scene to compare
    x, y = ta.astype(np.float32) - ta.mean(), tb.astype(np.float32) - tb.mean()
    corr = float((x * y).sum()) / max(float(np.sqrt((x * x).sum() * (y * y).sum())), 1e-9)
    ha, hb = (np.bincount(t.ravel() // 8, minlength=32) / t.size for t in (ta, tb))
    return corr < 0.3 and float(np.minimum(ha, hb).sum()) < 0.85


def scene_cut(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether image ``b`` starts another scene than ``a`` (an edited video's cut): their
    64x48 grey thumbnails barely correlate (normalised correlation < 0.3) and their
    brightness histograms overlap little (< 0.85). Consecutive driving frames, even a
    few metres apart, stay above 0.45 and 0.9 (KITTI, Tesla); unrelated KITTI pictures
    have medians of 0.22 and 0.71. A blank frame is no cut."""
    return thumbnails_cut(thumbnail(a), thumbnail(b))


class Continuity:
    """Which frames of a source continue the frame before: not the first, not a cut the
    source knows (``Source.cuts``: a gap in the numbering, stills), not a scene cut in
    the images. The last frames' thumbnails are kept, so each image is shrunk once."""

    def __init__(self, source: Source) -> None:
        self.source = source
        self._thumbs: dict[int, np.ndarray] = {}

    def _thumb(self, f: FrameInput) -> np.ndarray:
        if f.index not in self._thumbs:
            self._thumbs = {k: v for k, v in self._thumbs.items() if abs(k - f.index) <= 1}
            self._thumbs[f.index] = thumbnail(f.image)
        return self._thumbs[f.index]

    def follows(self, prev: FrameInput, cur: FrameInput) -> bool:
        """Whether ``cur`` continues ``prev``, the frame before it (or the last one kept
        before it, where frames were dropped: no cut may lie in between)."""
        if cur.index == 0 or any(k in self.source.cuts for k in range(prev.index + 1, cur.index + 1)):
            return False
        if prev.load_image is None or cur.load_image is None:
            return True
        return not thumbnails_cut(self._thumb(prev), self._thumb(cur))


def list_images(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise InputError(f"not a folder: {folder}")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTS and p.is_file())
    if not files:
        other = sum(1 for p in folder.iterdir() if p.is_file())
        what = f"{other} files but none is an image" if other else "it is empty"
        raise InputError(f"no images in {folder} ({what})")
    return files


@dataclass
class Source:
    """A sequence of frames with calibration. Subclasses only fill the fields."""

    path: Path
    kind: str
    left: list[Path]
    calib: Calibration
    right: list[Path] | None = None
    timestamps: list[float] | None = None
    fps: float = 10.0
    ego: list[dict | None] | None = None
    per_frame_calib: list[Calibration] | None = None
    # where the frame times come from: a layout's file, the container, --fps, or "assumed"
    # (no timing information anywhere: ``fps`` is a guess, and the run says so)
    timing: str = "assumed"
    # the run's ego motion: None (the source's where it has one: evaluations), "images"
    # (estimated by the ego stage, the source's withheld) or the source's own, by name
    ego_from: str | None = None
    # frames that do not follow the frame before (a gap in the numbering, unrelated stills):
    # no stage sees a previous frame there and stateful stages start afresh
    cuts: frozenset[int] | None = None

    def __post_init__(self) -> None:
        if self.cuts is None:
            self.cuts = frozenset(range(len(self.left))) if self.timing == "unrelated stills" else \
                numbering_cuts(self.left)
        ts = self.timestamps
        if ts is not None:
            back = next((i for i in range(1, len(ts)) if not ts[i] > ts[i - 1]), None)
            if back is not None:
                raise InputError(f"{self.path}: the frame times do not increase at frame {back} "
                                 f"({ts[back - 1]:.6f} s, then {ts[back]:.6f} s; from {self.timing})")

    def __len__(self) -> int:
        return len(self.left)

    def frame(self, i: int) -> FrameInput:
        if not 0 <= i < len(self):
            raise IndexError(i)
        ts = self.timestamps[i] if self.timestamps else i / self.fps
        right = self.right[i] if self.right else None
        return FrameInput(
            index=i, timestamp=float(ts),
            calib=self.per_frame_calib[i] if self.per_frame_calib else self.calib,
            image_path=str(self.left[i]),
            ego=self.ego[i] if self.ego else None,
            still=self.timing == "unrelated stills",
            load_image=lambda p=self.left[i]: self._sized(read_image(p), p, i),
            load_right=(lambda p=right: self._sized(read_image(p), p, i)) if right else None,
        )

    def _sized(self, image: np.ndarray, path: Path, i: int) -> np.ndarray:
        """The image, checked against the calibration's size: a frame of another size in
        the middle of a sequence would put every box in the wrong pixel scale."""
        k = (self.per_frame_calib[i] if self.per_frame_calib else self.calib).camera.intrinsics
        h, w = image.shape[:2]
        if (w, h) != (k.width, k.height):
            raise InputError(f"{path}: frame {i} is {w}x{h}, but the calibration (and the first frame) is "
                             f"{k.width}x{k.height}")
        return image

    def describe(self) -> dict:
        return {"path": str(self.path), "kind": self.kind, "frames": len(self),
                "stereo": self.right is not None, "timing": self.timing} | \
            ({} if self.timestamps else {"fps": self.fps}) | ({"ego": self.ego_from} if self.ego_from else {}) | \
            ({"cuts": sorted(self.cuts)} if self.cuts else {})

    def as_stills(self) -> None:
        """Unrelated pictures, not a video (``--stills``): every frame stands alone."""
        self.cuts, self.timing = frozenset(range(len(self))), "unrelated stills"

    @property
    def ego_kind(self) -> str | None:
        """What the source's own ego motion is ("gps", "poses", "synthetic"), None without."""
        return next((e.get("source") for e in self.ego or [] if e and e.get("speed") is not None), None)

    def choose_ego(self, choice: str) -> None:
        """Where the run's ego motion comes from: ``"images"`` (the ego stage estimates it;
        the source's own is withheld) or the source's own by name (``"gps"``, ``"poses"``,
        ``"synthetic"``: an error where the source has another or none)."""
        have = self.ego_kind
        if choice != "images" and have != choice:
            raise InputError(f"--ego {choice}: {self.path} has "
                             + ("no ego motion of its own" if have is None else f"{have} ego motion, not {choice}")
                             + "; use --ego images to estimate it from the images")
        if choice == "images":
            self.ego = None
        self.ego_from = choice

    def with_fps(self, fps: float) -> None:
        """Frames ``1 / fps`` apart, whatever the source said (``--fps``)."""
        self.timestamps, self.fps, self.timing = None, float(fps), "--fps"

    def check(self) -> None:
        """Fail early on the first frame: decodable, left/right sizes agree with calibration."""
        first = read_image(self.left[0])
        h, w = first.shape[:2]
        if min(w, h) < MIN_SIDE:
            raise InputError(f"{self.left[0]}: the images are {w}x{h}; twin needs at least {MIN_SIDE}x{MIN_SIDE} pixels")
        if self.right:
            if len(self.right) != len(self.left):
                raise InputError(f"{self.path}: {len(self.left)} left but {len(self.right)} right images")
            rh, rw = read_image(self.right[0]).shape[:2]
            if (rw, rh) != (w, h):
                raise InputError(f"{self.path}: left images are {w}x{h} but right images are {rw}x{rh}")
        k = self.calib.camera.intrinsics
        if (k.width, k.height) != (w, h) and self.per_frame_calib is None:
            if abs(k.width / k.height - w / h) > 0.01 * w / h:
                raise InputError(f"{self.path}: images are {w}x{h} but the calibration is for {k.width}x{k.height} "
                                 "(another aspect ratio: calibrate at this size)")
            # the same camera at another resolution: its intrinsics scale with the image
            s = w / k.width
            cam = Camera(k.scaled(s), self.calib.camera.T_ego_cam)
            self.calib = Calibration(cam, self.calib.baseline, self.calib.doffs)
            print(f"twin: the calibration is for {k.width}x{k.height}, the images are {w}x{h}: its intrinsics "
                  f"are scaled by {s:.4g}", file=sys.stderr)
        k = self.calib.camera.intrinsics
        if (k.width, k.height) != (w, h):
            raise InputError(f"{self.path}: images are {w}x{h} but the calibration is for {k.width}x{k.height}")


def frame_times(path: Path) -> list[float] | None:
    """Each frame's presentation time in a video (s from the first), read from the
    container by a pass over its frames (``grab``, about 7 ms a frame at 960x540): a
    variable frame rate and dropped frames show, and the count is the true one. None
    where the container gives no times (all zero)."""
    with native_stderr():
        cap = cv2.VideoCapture(str(path))
        ms = []
        while cap.grab():
            ms.append(cap.get(cv2.CAP_PROP_POS_MSEC))
        cap.release()
    if len(ms) < 2 or not any(ms):
        return None
    return [(t - ms[0]) / 1000.0 for t in ms]


class VideoSource(Source):
    """A video file, read sequentially and seeked only when a run resumes."""

    def __init__(self, path: Path, calib_file: Path | None):
        with native_stderr() as said:  # ffmpeg speaks on stderr: folded into the error line
            cap = cv2.VideoCapture(str(path))
            ok, first = cap.read() if cap.isOpened() else (False, None)
        if not ok:
            noise = " ".join(said[0].split())
            raise InputError(f"cannot read video: {path}" + (f" ({noise[:160]})" if noise else ""))
        if calib_file is None:
            raise InputError(f"no calibration found for {path}; pass --calib FILE (make one with 'twin calibrate')")
        fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
        times = frame_times(path)
        n = len(times) if times else int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        h, w = first.shape[:2]
        self._cap, self._pos, self._first = cap, 1, first
        super().__init__(path, "video", [path] * max(n, 1), calib_io.load(calib_file, w, h), fps=fps,
                         timestamps=times, timing="container" if times or cap.get(cv2.CAP_PROP_FPS) else "assumed")

    def _read(self, i: int) -> np.ndarray:
        if i == 0:
            return self._first
        with native_stderr() as said:
            if i != self._pos:
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, i)
            ok, img = self._cap.read()
        if not ok:
            noise = " ".join(said[0].split())
            raise InputError(f"{self.path}: cannot read frame {i} of {len(self)} (truncated video?"
                             + (f" {noise[:160]}" if noise else "") + ")")
        self._pos = i + 1
        return img

    def frame(self, i: int) -> FrameInput:
        f = super().frame(i)
        f.image_path = None  # the runner stores video frames in the run folder
        f.load_image = lambda: self._read(i)
        return f

    def check(self) -> None:
        k = self.calib.camera.intrinsics
        h, w = self._first.shape[:2]
        if (k.width, k.height) != (w, h):
            raise InputError(f"{self.path}: video is {w}x{h} but the calibration is for {k.width}x{k.height}")


def _need_calib(path: Path, calib_file: Path | None, size_from: Path) -> Calibration:
    if calib_file is None:
        raise InputError(f"no calibration found for {path}; pass --calib FILE (make one with 'twin calibrate')")
    w, h = image_size(size_from)
    return calib_io.load(calib_file, w, h)


def _calib_or(path_in_layout: Path, calib_file: Path | None, size_from: Path) -> Calibration:
    if calib_file is not None:
        return _need_calib(path_in_layout, calib_file, size_from)
    if not path_in_layout.is_file():
        raise InputError(f"calibration file missing: {path_in_layout} (or pass --calib FILE)")
    w, h = image_size(size_from)
    return calib_io.load(path_in_layout, w, h)


def _read_floats(path: Path) -> np.ndarray:
    try:
        return np.loadtxt(path, ndmin=2)
    except ValueError as e:
        raise InputError(f"{path}: malformed numbers ({e})") from None


def _ego_from_poses(poses: np.ndarray, times: np.ndarray) -> list[dict | None]:
    """Ego speed and yaw rate from KITTI odometry camera poses (3x4 per row, camera 0
    in the first camera's frame; camera y points down, so yaw about ego z is -rotation about y)."""
    T = poses.reshape(-1, 3, 4)
    out: list[dict | None] = []
    for i in range(len(T)):
        j, k = (i - 1, i) if i > 0 else (0, 1)
        if k >= len(T):
            out.append(None)
            continue
        dt = float(times[k] - times[j]) or 0.1
        rel_R = T[j, :, :3].T @ T[k, :, :3]
        dyaw = -np.arctan2(rel_R[0, 2], rel_R[2, 2])
        dist = float(np.linalg.norm(T[k, :, 3] - T[j, :, 3]))
        out.append({"speed": dist / dt, "yaw_rate": float(dyaw / dt), "source": "poses"})
    return out


def _ego_from_oxts(oxts: np.ndarray) -> list[dict | None]:
    # OXTS columns: 8 vf (forward speed, m/s), 22 wu (yaw rate about the up axis, rad/s)
    return [{"speed": float(r[8]), "yaw_rate": float(r[22]), "source": "gps"} for r in oxts]


class TrackingLabelsSource(Source):
    """A KITTI tracking sequence known only from its labels, calibration and OXTS (no images):
    for replaying labelled boxes through lifting and tracking."""

    def __init__(self, root: Path, seq: str, width: int = 1242, height: int = 375):
        oxts = root / "oxts" / f"{seq}.txt"
        labels = root / "label_02" / f"{seq}.txt"
        if not labels.is_file():
            raise InputError(f"no labels for sequence {seq}: {labels}")
        ego = _ego_from_oxts(read_oxts(oxts)) if oxts.is_file() else None
        last = max((int(line.split(maxsplit=1)[0]) for line in labels.read_text().splitlines() if line.strip()),
                   default=-1)
        n = len(ego) if ego else last + 1
        cal = calib_io.load(root / "calib" / f"{seq}.txt", width, height)
        super().__init__(root / "label_02" / f"{seq}.txt", "kitti-tracking-labels", [Path()] * n, cal,
                         timestamps=[i * FRAME_INTERVAL for i in range(n)], ego=ego, timing="KITTI's 10 Hz")

    def frame(self, i: int) -> FrameInput:
        f = super().frame(i)
        f.image_path, f.load_image, f.load_right = None, None, None
        return f

    def check(self) -> None:
        """Nothing to decode."""


def _frame_ids(files: list[Path]) -> list[int]:
    ids = []
    for f in files:
        m = re.search(r"(\d+)$", f.stem)
        ids.append(int(m.group(1)) if m else len(ids))
    return ids


def open_synthetic(path: Path, calib_file: Path | None) -> Source:
    meta = json.loads((path / "synth.json").read_text())
    left = list_images(path / "left")
    cal = _calib_or(path / "calib.yaml", calib_file, left[0])
    right = list_images(path / "right") if (path / "right").is_dir() else None
    fps = float(meta.get("fps", 10.0))
    ego = None
    truth = path / "truth"
    if truth.is_dir():
        ego = []
        for f in left:
            t = truth / f"{f.stem}.json"
            ego.append(json.loads(t.read_text()).get("ego") if t.is_file() else None)
    return Source(path, "synthetic", left, cal, right, fps=fps, ego=ego, timing="synth.json")


def open_odometry(path: Path, calib_file: Path | None) -> Source:
    left = list_images(path / "image_2")
    right = list_images(path / "image_3") if (path / "image_3").is_dir() else None
    cal = _calib_or(path / "calib.txt", calib_file, left[0])
    times = _read_floats(path / "times.txt")[:, 0] if (path / "times.txt").is_file() else None
    ids = _frame_ids(left)
    if times is not None and len(times) <= max(ids):
        raise InputError(f"{path / 'times.txt'}: {len(times)} times, but the images run to frame {max(ids)}")
    ego = None
    poses = path.parent.parent / "poses" / f"{path.name}.txt"
    if poses.is_file() and times is not None:
        p = _read_floats(poses)
        if p.shape[1] != 12 or len(p) < len(left):
            raise InputError(f"{poses}: {len(p)} poses of {p.shape[1]} numbers; expected 12 numbers (a 3x4 pose) "
                             f"for each of the {len(left)} frames")
        ego = _ego_from_poses(p[: len(left)], times[: len(left)])
    ts = [float(times[i]) for i in ids] if times is not None else None
    return Source(path, "kitti-odometry", left, cal, right, timestamps=ts, ego=ego,
                  timing="times.txt" if ts is not None else "assumed")


def open_tracking(path: Path, calib_file: Path | None) -> Source:
    """``training/image_02/NNNN`` (a tracking sequence)."""
    seq, root = path.name, path.parent.parent
    left = list_images(path)
    right_dir = root / "image_03" / seq
    right = list_images(right_dir) if right_dir.is_dir() else None
    cal = _calib_or(root / "calib" / f"{seq}.txt", calib_file, left[0])
    ids = _frame_ids(left)
    ego = None
    oxts_file = root / "oxts" / f"{seq}.txt"
    if oxts_file.is_file():
        oxts = _ego_from_oxts(read_oxts(oxts_file))
        ego = [oxts[i] if i < len(oxts) else None for i in ids]
    return Source(path, "kitti-tracking", left, cal, right, timestamps=[i * FRAME_INTERVAL for i in ids],
                  ego=ego, timing="KITTI's 10 Hz")


def open_raw(path: Path, calib_file: Path | None) -> Source:
    """A raw drive folder ``DATE/DRIVE_sync`` (or its ``image_02/data``)."""
    if path.name == "data":
        path = path.parent.parent
    left = list_images(path / "image_02" / "data")
    rdir = path / "image_03" / "data"
    right = list_images(rdir) if rdir.is_dir() else None
    date = path.parent
    cal_file = next((p for p in (date / "calib_cam_to_cam.txt", date / "calib_tracking_format.txt")
                     if p.is_file()), date / "calib_cam_to_cam.txt")
    cal = _calib_or(cal_file, calib_file, left[0])
    ids = _frame_ids(left)
    stamps = path / "image_02" / "timestamps.txt"
    if stamps.is_file():
        ts = _read_stamps(stamps)
        if len(ts) <= max(ids):
            raise InputError(f"{stamps}: {len(ts)} times, but the images run to frame {max(ids)}")
        return Source(path, "kitti-raw", left, cal, right, timestamps=[ts[i] - ts[0] for i in ids],
                      timing="timestamps.txt")
    return Source(path, "kitti-raw", left, cal, right, timestamps=[i * FRAME_INTERVAL for i in ids],
                  timing="KITTI's 10 Hz")


def _read_stamps(path: Path) -> list[float]:
    """Seconds of KITTI raw ``timestamps.txt`` lines (``2011-09-26 13:02:25.964389445``)."""
    from datetime import datetime

    out = []
    for n, line in enumerate(path.read_text().splitlines()):
        if not line.strip():
            continue
        day, _, frac = line.strip().partition(".")
        try:
            t = datetime.strptime(day, "%Y-%m-%d %H:%M:%S").timestamp()
            out.append(t + (float("0." + frac) if frac else 0.0))
        except ValueError:
            raise InputError(f"{path}:{n + 1}: expected 'YYYY-MM-DD HH:MM:SS.fraction'") from None
    return out


def open_object(path: Path, calib_file: Path | None) -> Source:
    """KITTI object ``training``/``testing``: unrelated frames, each with its own calibration."""
    left = list_images(path / "image_2")
    rdir = path / "image_3"
    right = list_images(rdir) if rdir.is_dir() else None
    per_frame = []
    for f in left:
        per_frame.append(_calib_or(path / "calib" / f"{f.stem}.txt", calib_file, f))
    return Source(path, "kitti-object", left, per_frame[0], right, per_frame_calib=per_frame,
                  timing="unrelated stills")


def open_images(path: Path, calib_file: Path | None) -> Source:
    left = list_images(path)
    return Source(path, "images", left, _need_calib(path, calib_file, left[0]))


def open_stereo(path: Path, calib_file: Path | None) -> Source:
    names = ("left", "right") if (path / "left").is_dir() else ("image_2", "image_3")
    left, right = list_images(path / names[0]), list_images(path / names[1])
    cal = _need_calib(path, calib_file, left[0])
    return Source(path, "stereo", left, cal, right)


def detect_kind(path: Path) -> str:
    if path.is_file():
        if path.suffix.lower() in VIDEO_EXTS:
            return "video"
        raise InputError(f"not a video file (expected one of {', '.join(sorted(VIDEO_EXTS))}): {path}")
    if not path.is_dir():
        raise InputError(f"no such file or folder: {path}")
    if (path / "synth.json").is_file():
        return "synthetic"
    if (path / "image_2").is_dir() and (path / "calib").is_dir():
        return "kitti-object"
    if (path / "image_2").is_dir() and (path / "calib.txt").is_file():
        return "kitti-odometry"
    if path.parent.name == "image_02" and (path.parent.parent / "calib").is_dir():
        return "kitti-tracking"
    if (path / "image_02").is_dir() and (path / "calib").is_dir() and not (path / "image_02" / "data").is_dir():
        seqs = sorted(p.name for p in (path / "image_02").iterdir() if p.is_dir())
        example = path / "image_02" / (seqs[0] if seqs else "0000")
        raise InputError(f"{path} holds KITTI tracking sequences ({len(seqs)}): run one of them, e.g. {example}")
    if (path / "image_02" / "data").is_dir() or (path.name == "data" and path.parent.name == "image_02"):
        return "kitti-raw"
    if ((path / "left").is_dir() and (path / "right").is_dir()) or \
       ((path / "image_2").is_dir() and (path / "image_3").is_dir()):
        return "stereo"
    return "images"


OPENERS: dict[str, Callable[[Path, Path | None], Source]] = {
    "synthetic": open_synthetic, "kitti-object": open_object, "kitti-odometry": open_odometry,
    "kitti-tracking": open_tracking, "kitti-raw": open_raw, "stereo": open_stereo,
    "images": open_images,
}


def open_source(path: str | Path, calib_file: str | Path | None = None, kind: str | None = None,
                fps: float | None = None) -> Source:
    """Open ``path`` as a frame source (kind auto-detected unless given); ``fps`` sets the
    frame rate, whatever timing the source has."""
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise InputError(f"--fps must be a positive number of frames per second, got {fps}")
    path = Path(path).absolute()
    cf = Path(calib_file) if calib_file else None
    if cf is not None and not cf.is_file():
        raise InputError(f"calibration file not found: {cf}")
    kind = kind or detect_kind(path)
    if not path.exists():
        raise InputError(f"no such file or folder: {path}")
    if kind != "video" and kind not in OPENERS:
        raise InputError(f"unknown source kind '{kind}' (one of {', '.join(KINDS)})")
    try:
        src: Source = VideoSource(path, cf) if kind == "video" else OPENERS[kind](path, cf)
        if fps is not None:
            src.with_fps(fps)
        src.check()
    except (OSError, ValueError, KeyError, IndexError, TypeError, AttributeError) as e:
        # a layout's file missing or malformed (e.g. --kind synthetic on an image folder)
        raise InputError(f"{path} does not read as a '{kind}' source: {type(e).__name__}: {e}") from None
    return src
