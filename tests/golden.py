"""Golden-image checks: ``assert_golden(name, image, tol)``.

The baseline is ``tests/golden/<name>.png``; the check passes when the mean absolute
difference per pixel value (0-255) is at most ``tol``. ``TWIN_UPDATE_GOLDEN=1`` writes
the image as the new baseline instead. On a failure (or a missing baseline) the actual
image and, where a baseline exists, an amplified difference image are saved under
``tests/artifacts/`` for inspection.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

TESTS = Path(__file__).resolve().parent
GOLDEN = TESTS / "golden"
ARTIFACTS = TESTS / "artifacts"


def _write(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image):
        raise OSError(f"could not write {path}")


def assert_golden(name: str, image: np.ndarray, tol: float = 1.0) -> None:
    """Compare ``image`` (uint8, grey or BGR) with the baseline ``tests/golden/<name>.png``."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise TypeError(f"golden images are uint8, got {image.dtype}")
    path = GOLDEN / f"{name}.png"
    if os.environ.get("TWIN_UPDATE_GOLDEN") == "1":
        _write(path, image)
        return
    actual_path = ARTIFACTS / f"{name}.actual.png"
    if not path.is_file():
        _write(actual_path, image)
        raise AssertionError(f"no golden baseline {path.relative_to(TESTS.parent)}; create it with "
                             f"TWIN_UPDATE_GOLDEN=1 python3 -m pytest {TESTS.name} (actual image saved to "
                             f"{actual_path.relative_to(TESTS.parent)})")
    expected = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if expected is None:
        raise AssertionError(f"cannot read golden baseline {path}")
    if expected.shape != image.shape:
        _write(actual_path, image)
        raise AssertionError(f"{name}: image shape {image.shape} differs from the baseline's {expected.shape} "
                             f"(actual saved to {actual_path})")
    diff = np.abs(image.astype(np.int16) - expected.astype(np.int16))
    mad = float(diff.mean())
    if mad > tol:
        _write(actual_path, image)
        diff_path = ARTIFACTS / f"{name}.diff.png"
        _write(diff_path, np.clip(diff * 4, 0, 255).astype(np.uint8))
        raise AssertionError(f"{name}: mean absolute difference {mad:.3f} > {tol} against {path.name} "
                             f"(actual and diff saved under {ARTIFACTS}); if the change is intended, "
                             "rerun with TWIN_UPDATE_GOLDEN=1")
