"""Both viewers in headless Chromium (software WebGL), compared with golden screenshots.

Baselines: tests/golden/viewer/{viser,rerun}.png; refresh them with
``TWIN_UPDATE_GOLDEN=1 python -m pytest tests/test_browser.py``. On a mismatch the actual
image, an amplified difference and the browser console are saved under tests/artifacts/.
Needs ``apt-get install -y chromium chromium-driver`` and selenium (the ``browser`` extra);
skips with the reason otherwise.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from twin import palette
from twin.viewer.screenshots import (Browser, browser_unavailable, sample_run, screenshot_rerun,
                                     screenshot_viser)

from .golden import ARTIFACTS, assert_golden

REASON = browser_unavailable()
pytestmark = pytest.mark.skipif(REASON is not None, reason=REASON or "")

SIZE = (960, 540)  # small: software WebGL on two shared cores is slow
FRAMES = 23  # the last frame (t = 2.2 s) has the truck's indicator lit, the car ahead braking, the light red
TOL = 3.0  # mean absolute difference per pixel value (0-255)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    return sample_run(tmp_path_factory.mktemp("browser") / "run", FRAMES)


@pytest.fixture(scope="module")
def browser():
    b = Browser(*SIZE)
    yield b
    b.close()


def _has_color(img: np.ndarray, rgb, tol: int = 40, min_pixels: int = 3) -> bool:
    d = np.abs(img.astype(np.int16) - np.array(rgb, np.int16)).max(axis=2)
    return int((d <= tol).sum()) >= min_pixels


def _check(name: str, img: np.ndarray, browser: Browser) -> None:
    assert img.shape == (SIZE[1], SIZE[0], 3)
    assert img.std() > 20, "blank page"
    try:
        assert_golden(f"viewer/{name}", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), tol=TOL)
    except AssertionError:
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        (ARTIFACTS / f"viewer_{name}.console.txt").write_text("\n".join(browser.console()))
        raise


def test_viser_page(run_dir, browser):
    img = screenshot_viser(run_dir, size=SIZE, browser=browser)
    # lanes (yellow centre line), the red light and lit brake lamps are on screen
    assert _has_color(img, palette.LANE_COLORS["yellow"], 60, 50)
    assert _has_color(img, palette.BRAKE_LIT, 70)
    _check("viser", img, browser)


def test_rerun_web_viewer(run_dir, browser, tmp_path):
    from twin.viewer.rerun_view import record_run

    rrd = record_run(run_dir, tmp_path / "twin.rrd", play_state="following").path
    img = screenshot_rerun(rrd, SIZE, browser=browser)
    assert _has_color(img, palette.LANE_COLORS["yellow"], 60, 50)
    _check("rerun", img, browser)
