"""``twin validate``: every frame of a run against the scene schema."""

from __future__ import annotations

import json
from pathlib import Path

from pydantic import ValidationError

from .errors import InputError
from .schema import SCHEMA_VERSION, Frame


def validate_frame_file(path: Path) -> str | None:
    """None if ``path`` is a valid frame whose index matches its name, else the problem."""
    try:
        frame = Frame.model_validate_json(path.read_bytes())
    except OSError as e:
        return f"{path}: cannot be read ({e.strerror or e})"
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(x) for x in first["loc"])
        return f"{path}: {e.error_count()} schema error(s), first at '{where}': {first['msg']}"
    if frame.schema_version != SCHEMA_VERSION:
        return f"{path}: schema version {frame.schema_version}, expected {SCHEMA_VERSION}"
    if path.stem.isdigit() and int(path.stem) != frame.index:
        return f"{path}: holds frame index {frame.index}"
    return None


def validate_run(run_dir: Path) -> tuple[list[str], int]:
    """(problems, number of frame files) of a run folder."""
    if not run_dir.is_dir():
        raise InputError(f"not a folder: {run_dir}")
    frames_dir = run_dir / "frames"
    files = sorted(frames_dir.glob("*.json")) if frames_dir.is_dir() else []
    if not files:
        raise InputError(f"no frames in {run_dir} (expected {frames_dir}/NNNNNN.json)")
    errors = [e for e in map(validate_frame_file, files) if e]
    run_json = run_dir / "run.json"
    if run_json.is_file():
        try:
            expected = json.loads(run_json.read_text()).get("frames")
        except json.JSONDecodeError:
            errors.append(f"{run_json}: not valid JSON")
        else:
            if expected is not None and len(files) < expected:
                errors.append(f"{run_dir}: {len(files)} of {expected} frames present (run incomplete?)")
    return errors, len(files)
