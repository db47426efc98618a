"""The data-set layouts the evaluations recognise in a folder: :func:`detect_layout`.

Each layout has a finder, ``path -> root folder or None``, and a description for the error
when a folder holds none of the layouts an evaluation accepts.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError


def kitti2015_root(path: Path) -> Path | None:
    """The KITTI 2015 folder (``image_2/``, ``image_3/``, ``disp_occ_0/``) at or under ``path``."""
    for p in (path, path / "training"):
        if all((p / s).is_dir() for s in ("image_2", "image_3", "disp_occ_0")):
            return p
    return None


def kitti_raw_root(path: Path) -> Path | None:
    """The KITTI raw drive (``image_02/data`` and ``velodyne_points/data``) at ``path``, or
    above it when ``path`` is the drive's ``image_02/data``."""
    if path.name == "data" and path.parent.name == "image_02":
        path = path.parent.parent
    if (path / "image_02" / "data").is_dir() and (path / "velodyne_points" / "data").is_dir():
        return path
    return None


def middlebury_root(path: Path) -> Path | None:
    """``path`` when it is a Middlebury 2014 scene (``im0.png``, ``disp0GT.pfm``) or holds such scenes."""
    if (path / "im0.png").is_file() and (path / "disp0GT.pfm").is_file():
        return path
    if any((q / "im0.png").is_file() and (q / "disp0GT.pfm").is_file() for q in path.iterdir() if q.is_dir()):
        return path
    return None


#: layout name -> (finder, description)
LAYOUTS = {
    "kitti2015": (kitti2015_root, "a KITTI 2015 stereo folder (image_2/ image_3/ disp_occ_0/)"),
    "kitti-raw": (kitti_raw_root, "a KITTI raw drive with image_02/data and velodyne_points/data"),
    "middlebury": (middlebury_root, "a Middlebury 2014 scene (im0.png im1.png disp0GT.pfm calib.txt)"),
}


def detect_layout(path: Path, accepted: tuple[str, ...]) -> tuple[str, Path]:
    """``(layout, root folder)`` of the first of the ``accepted`` layouts (names in
    :data:`LAYOUTS`, tried in order) that ``path`` holds."""
    path = Path(path)
    if not path.is_dir():
        raise InputError(f"no such folder: {path}")
    for name in accepted:
        find, _ = LAYOUTS[name]
        if (root := find(path)) is not None:
            return name, root
    raise InputError(f"{path}: neither " + " nor ".join(LAYOUTS[name][1] for name in accepted))
