"""``twin export``: a run folder's scene JSON written in other tools' formats.

One module per format, each with ``write(run, out, frames) -> dict`` (the counts for
the summary line): ``csv`` (one row per object per frame), ``kitti``
(KITTI tracking results), ``openlabel`` (ASAM OpenLABEL 1.0 JSON), ``mcap`` (Foxglove
schemas, needs the ``export`` extra). Exporters read the run through the scene JSON only
(:class:`twin.viewer.run_folder.RunFolder`), never stage code.

Convention: the scene's ego frame (x forward, y left, z up), SI units (m, s, rad, m/s)
unless a format fixes its own (KITTI's camera frame); each module says what it maps.
"""

from __future__ import annotations

import importlib
import os
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO, Callable, Iterator

from tqdm import tqdm

from twin.errors import InputError
from twin.io import temp_beside
from twin.schema import Frame, load_frame

#: format name (= the module of twin.export holding its ``write``) -> one line of help
FORMATS: dict[str, str] = {
    "csv": "one row per object per frame (ego frame, SI units, empty cell = unknown)",
    "kitti": "KITTI tracking results (KITTI camera frame), one line per tracked object per frame",
    "openlabel": "ASAM OpenLABEL 1.0 JSON: cuboids, lanes (poly3d), signs, lights, odometry, camera calibration",
    "mcap": "MCAP for Foxglove/Lichtblick: scene entities, transforms, camera image and calibration",
}
EXTRA = 'pip install "twin[export]"'

Writer = Callable[..., dict]


def writer(name: str) -> Writer:
    """The ``write`` function of format ``name``; InputError for an unknown one."""
    if name not in FORMATS:
        raise InputError(f"unknown export format '{name}' (available: {', '.join(FORMATS)})")
    return importlib.import_module(f"{__name__}.{name}").write


def help_lines() -> str:
    return "\n".join(f"  {name:<10} {text}" for name, text in FORMATS.items())


def frames(run, progress: bool = False, desc: str = "export") -> Iterator[Frame]:
    """The run's frames in file order, one at a time (long runs are not held in memory);
    a file that is not a valid scene frame is an InputError naming it."""
    # disable=None: tqdm stays silent when stderr is not a terminal (logs, CI)
    for path in tqdm(run.paths, unit="frame", desc=desc, disable=None if progress else True, dynamic_ncols=True):
        try:
            yield load_frame(path)
        except ValueError as e:
            raise InputError(f"{path} is not a valid scene frame: {str(e).splitlines()[0]}") from None


@contextmanager
def output(path: Path) -> Iterator[BinaryIO]:
    """A binary file that becomes ``path`` when the block ends without an error (a temporary
    file beside it, then a rename: readers never see a half-written export). It is made
    before any work, so an unwritable ``path`` fails at once."""
    tmp = temp_beside(path, "the export")
    try:
        with open(tmp, "wb") as f:
            yield f
        try:
            os.replace(tmp, path)
        except OSError as e:
            raise InputError(f"cannot write {path}: {e.strerror or e}") from None
    finally:
        tmp.unlink(missing_ok=True)  # gone after the rename; left by a failure otherwise


def export(run_dir: str | Path, fmt: str, out: str | Path, progress: bool = False) -> str:
    """Write run folder ``run_dir`` as format ``fmt`` to the file ``out``; returns the summary line."""
    from twin.viewer.run_folder import RunFolder

    write = writer(fmt)
    run = RunFolder(run_dir)
    out = Path(out)
    with output(out) as f:
        counts = write(run, f, frames(run, progress, desc=f"export {fmt}"))
    said = ", ".join(f"{v} {k}" for k, v in counts.items())
    return f"wrote {fmt} to {out} ({said})"
