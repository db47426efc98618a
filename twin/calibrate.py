"""``twin calibrate``: pinhole intrinsics and distortion from chessboard images (OpenCV)."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
from tqdm import tqdm

from . import calib as calib_io
from .calib import Calibration
from .errors import InputError
from .geometry import Camera, Intrinsics
from .products import GroundPlane
from .sources import IMAGE_EXTS, Continuity, Source, list_images, open_source
from .stage import Context, FrameInput, Stage


def parse_board(text: str) -> tuple[int, int]:
    try:
        cols, rows = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise InputError(f"--board takes COLSxROWS of inner corners, e.g. 9x6, got '{text}'") from None
    if cols < 2 or rows < 2:
        raise InputError(f"--board needs at least 2x2 inner corners, got '{text}'")
    return cols, rows


def expand_images(items: list[str]) -> list[Path]:
    files: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            files += list_images(p)
        elif p.is_file() and p.suffix.lower() in IMAGE_EXTS:
            files.append(p)
        elif p.is_file():
            raise InputError(f"not an image file: {p}")
        else:
            raise InputError(f"no such file or folder: {p}")
    return files


def find_corners(gray: np.ndarray, board: tuple[int, int]) -> np.ndarray | None:
    """Sub-pixel inner corners ``(N, 1, 2)`` of the chessboard, or None if not found."""
    ok, corners = cv2.findChessboardCorners(
        gray, board, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)
    return cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), criteria)


def road_planes(source: Source, ego: Stage, objects: Callable[[FrameInput], list[dict]] | None = None,
                last: int | None = None, progress: bool = False) -> dict[int, GroundPlane]:
    """The ``ego`` stage's road plane (product ``ground``) at each frame of ``source`` up to
    ``last``, the frames run in order as a run would (a frame that does not follow the one
    before has none: :class:`twin.sources.Continuity`); ``objects`` gives a frame's object
    rows, whose boxes are left out of the road. Frames without a plane are absent."""
    follows = Continuity(source)
    planes: dict[int, GroundPlane] = {}
    prev = None
    n = len(source) if last is None else last + 1
    for i in tqdm(range(n), unit="frame", disable=None if progress else True, desc="road"):
        f = source.frame(i)
        if prev is not None and not follows.follows(prev, f):
            ego.cut()
            prev = None
        ctx = Context(f, prev, {"objects": objects(f) if objects else []}, {}, stage=ego.name)
        ego.process(ctx)
        if "ground" in ctx.provided:
            planes[i] = ctx.provided["ground"]
        prev = f
    return planes


def road_mounting(source: Source, ego: Stage, progress: bool = True) -> tuple[float, float, int, float]:
    """The camera's pitch and roll to the road, from a drive's frames (``source``, a video
    or image folder of the calibrated camera): the ``ego`` stage's road plane per frame
    (mono: the road's homography between frames, unsmoothed), the median over the frames
    that measured it. Returns pitch, roll (rad, as :func:`twin.geometry.mounting_rotation`),
    the frames used and the pitch's median absolute deviation."""
    source.choose_ego("images")
    angles = [(p.camera.pitch, p.camera.roll) for p in road_planes(source, ego, progress=progress).values()
              if p.updated]
    if len(angles) < 5:
        raise InputError(f"{source.path}: the road plane was measured on {len(angles)} of {len(source)} frames; "
                         "--road needs at least 5 (consecutive frames of a drive, the road ahead in view, the car "
                         "moving)")
    a = np.array(angles)
    pitch, roll = np.median(a, axis=0)
    return float(pitch), float(roll), len(a), float(np.median(np.abs(a[:, 0] - pitch)))


def calibrate_chessboard(items: list[str], board_text: str, square: float, out: Path,
                         height: float = 1.5, pitch: float = 0.0, progress: bool = True,
                         road: Path | None = None, road_stage: Stage | None = None) -> Calibration:
    board = parse_board(board_text)
    if square <= 0:
        raise InputError(f"--square must be positive, got {square}")
    files = expand_images(items)
    grid = np.zeros((board[0] * board[1], 3), np.float32)
    grid[:, :2] = np.mgrid[0: board[0], 0: board[1]].T.reshape(-1, 2) * square
    obj_pts, img_pts, size, used, skipped = [], [], None, [], []
    for f in tqdm(files, unit="image", disable=None if progress else True, desc="corners"):
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise InputError(f"cannot decode image: {f}")
        if size is None:
            size = img.shape[::-1]
        elif img.shape[::-1] != size:  # one intrinsics set per image size: leave the odd ones out
            skipped.append(f"{f.name} ({img.shape[1]}x{img.shape[0]})")
            continue
        corners = find_corners(img, board)
        if corners is not None:
            obj_pts.append(grid)
            img_pts.append(corners)
            used.append(f)
    if len(used) < 3:
        raise InputError(f"found the {board[0]}x{board[1]} board in {len(used)} of {len(files)} images; need at least 3")
    rms, K, dist, _, _ = cv2.calibrateCamera(obj_pts, img_pts, size, None, None)
    intr = Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                      int(size[0]), int(size[1]), tuple(float(d) for d in dist.ravel()))
    cal = Calibration(Camera.mounted(intr, height, pitch))
    info = {"rms_px": round(float(rms), 4), "images_used": len(used), "images_total": len(files),
            "board": list(board), "square_m": square, "mounting_note": "height and pitch given on the command line"}
    if road is not None:
        with tempfile.TemporaryDirectory() as tmp:  # the lens alone, for reading the drive: --out is written once
            lens = Path(tmp) / "lens.yaml"
            calib_io.save(cal, lens)
            pitch, roll, n, mad = road_mounting(open_source(road, lens), road_stage, progress)
        cal = Calibration(Camera.mounted(intr, height, pitch, roll))
        info["mounting_note"] = (f"height given on the command line; pitch and roll measured on {n} road frames of "
                                 f"{road} (pitch spread {mad:.4f} rad)")
    calib_io.save(cal, out, {"calibration": info})
    if skipped:
        print(f"skipped {len(skipped)} image(s) not {size[0]}x{size[1]}: {', '.join(skipped)}")
    print(f"board found in {len(used)}/{len(files)} images; RMS reprojection error {rms:.3f} px")
    print(f"fx={intr.fx:.2f} fy={intr.fy:.2f} cx={intr.cx:.2f} cy={intr.cy:.2f} dist={np.round(dist.ravel(), 4).tolist()}")
    if road is not None:
        print(f"road: pitch {pitch:.4f} rad, roll {roll:.4f} rad (median of {n} frames, pitch spread {mad:.4f} rad)")
    print(f"wrote {out}")
    if road is None:
        print(f"note: a chessboard measures the lens, not the mounting: camera height {height} m and pitch {pitch} rad "
              "are what --height and --pitch said (or pass --road DIR, frames of a drive, to measure pitch and roll); "
              "measure the height on the car, it sets every range on the road")
    else:
        print(f"note: the camera height {height} m is what --height said (no camera measures it alone); measure it "
              "on the car, it sets every range and speed")
    return cal
