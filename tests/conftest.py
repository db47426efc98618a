"""Shared fixtures. Real-data tests use ../shared/data and skip with a reason without it."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"


def data_path(*parts: str) -> Path:
    """A path under ../shared/data, skipping the test when it is absent."""
    p = DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real data not available: {p} (../shared/data is absent on this machine)")
    return p


@pytest.fixture
def asym_intrinsics():
    from twin.geometry import Intrinsics

    # deliberately asymmetric: fx != fy, principal point off centre
    return Intrinsics(fx=520.0, fy=480.0, cx=330.5, cy=170.25, width=640, height=360)


@pytest.fixture
def image_folder(tmp_path: Path) -> Path:
    folder = tmp_path / "imgs"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(5):
        cv2.imwrite(str(folder / f"{i:06d}.png"), rng.integers(0, 255, (36, 64, 3), dtype=np.uint8))
    return folder


@pytest.fixture
def calib_file(tmp_path: Path) -> Path:
    p = tmp_path / "calib.yaml"
    p.write_text("camera: {fx: 50.0, fy: 48.0, cx: 31.5, cy: 17.0, width: 64, height: 36}\n"
                 "mounting: {height: 1.5, pitch: 0.05}\n")
    return p
