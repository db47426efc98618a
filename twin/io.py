"""Atomic file writes, the canonical JSON encoding of run files, and C libraries' stderr."""

from __future__ import annotations

import json
import os
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np

from .errors import InputError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


FILE_MODE = 0o666 & ~_umask()  # what open() would give: mkstemp's files are 0600


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename, so readers and
    interrupted runs never see a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), FILE_MODE)
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@contextmanager
def native_stderr() -> Iterator[list[str]]:
    """Collect what C libraries (libjpeg, libpng, ffmpeg) print on file descriptor 2 while
    the block runs, instead of letting it reach the terminal; the text is in the yielded
    list afterwards."""
    sys.stderr.flush()
    saved = os.dup(2)
    said: list[str] = []
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield said
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            said.append(tmp.read().decode(errors="replace"))


def temp_beside(path: Path, what: str, suffix: str = ".tmp") -> Path:
    """A fresh empty file beside ``path`` (its folder made if missing), readable as open()
    would make it, for writing ``path`` whole and renaming it into place; a place that
    cannot be written is one InputError naming ``what``."""
    if path.is_dir():
        raise InputError(f"cannot write {what} {path}: it is a folder")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    except (FileExistsError, NotADirectoryError):
        above = next((a for a in path.parents if a.exists()), path.parent)
        raise InputError(f"cannot write {what} {path}: {above} is not a folder") from None
    except OSError as e:
        raise InputError(f"cannot write {what} {path}: {e.strerror or e}") from None
    try:
        os.fchmod(fd, FILE_MODE)  # mkstemp's files are 0600
    finally:
        os.close(fd)
    return Path(name)


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def dumps(obj: Any) -> str:
    """Canonical JSON: sorted keys, fixed separators, so equal content gives equal bytes."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False) + "\n"


def read_json_object(path: str | Path) -> dict:
    """The JSON object a file holds; ValueError naming the file when it holds anything else."""
    try:
        doc = json.loads(Path(path).read_bytes())
    except (ValueError, UnicodeDecodeError) as e:
        raise ValueError(f"{path} is not valid JSON ({e})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path} does not hold a JSON object")
    return doc


def write_json(path: str | Path, obj: Any) -> None:
    atomic_write_text(path, dumps(obj))


def write_image(path: str | Path, image: np.ndarray, jpeg_quality: int = 95) -> None:
    """Write ``image`` atomically, encoded by the file's suffix (PNG without one)."""
    path = Path(path)
    suffix = path.suffix.lower() or ".png"
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if suffix in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(suffix, image, params)
    if not ok:
        raise ValueError(f"could not encode image for {path}")
    atomic_write_bytes(path, buf.tobytes())


PLY_HEADER = ("ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\nproperty float y\n"
              "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
PLY_VERTEX = np.dtype([("xyz", "<f4", 3), ("rgb", "u1", 3)])


def ply_bytes(xyz: np.ndarray, rgb: np.ndarray) -> bytes:
    """A binary PLY of coloured points ``xyz (N, 3)`` float, ``rgb (N, 3)`` uint8 (viewers read it
    with :func:`twin.viewer.run_folder.read_ply_points`)."""
    v = np.empty(len(xyz), PLY_VERTEX)
    v["xyz"], v["rgb"] = xyz, rgb
    return PLY_HEADER.format(n=len(v)).encode() + v.tobytes()
