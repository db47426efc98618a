"""Cuts: frames that do not follow the frame before (a gap in a folder's numbering, a
scene cut in the images, ``--stills``) carry no tracks, speeds or motion across."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from twin.sources import numbering_cuts, open_source, scene_cut


def test_numbering_gaps_are_cuts():
    names = [Path(f"{n:04d}.jpg") for n in (0, 1, 2, 3, 50, 51, 52)]
    assert numbering_cuts(names) == {4}
    assert numbering_cuts([Path(f"{n:04d}.jpg") for n in range(0, 50, 5)]) == set()  # a steady subsample
    assert numbering_cuts([Path(n) for n in ("a.jpg", "b.jpg", "c.jpg")]) == set()  # not numbered


def test_scene_cut_tells_another_scene_from_the_next_frame():
    rng = np.random.default_rng(0)
    a = cv2.GaussianBlur(rng.integers(0, 255, (240, 320), dtype=np.uint8), (0, 0), 6)
    a = cv2.normalize(a, None, 0, 255, cv2.NORM_MINMAX)
    moved = np.roll(a, 4, axis=1)  # the next frame: the scene a little further on
    other = cv2.flip(a, 0) // 4 + 180  # another scene: nothing where it was, brighter
    assert not scene_cut(a, moved)
    assert scene_cut(a, other)
    assert not scene_cut(a, np.full_like(a, 90))  # a blank frame is a dropout, not another scene


@pytest.fixture(scope="module")
def gap_folder(tmp_path_factory) -> tuple[Path, Path]:
    """Eight synthetic frames of one drive numbered with a gap: 0000-0003, then 0040-0043."""
    from twin.synth import synthesize

    tmp = tmp_path_factory.mktemp("cuts")
    data = synthesize(tmp / "synth", frames=8, seed=1, preset="small", progress=False)
    folder = tmp / "frames"
    folder.mkdir()
    for i, p in enumerate(sorted((data / "left").iterdir())):
        shutil.copy(p, folder / f"{i if i < 4 else i + 36:04d}.png")
    return folder, data / "calib.yaml"


def _run(folder: Path, calib: Path, out: Path, *extra: str) -> list[dict]:
    res = subprocess.run([sys.executable, "-m", "twin", "run", str(folder), "--calib", str(calib), "--out", str(out),
                          "--quiet", "--stages", "detect,lift,track,ego", *extra],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    return [json.loads(p.read_text()) for p in sorted((out / "frames").glob("*.json"))]


def test_a_gap_starts_afresh_with_new_ids(gap_folder, tmp_path):
    folder, calib = gap_folder
    assert open_source(folder, calib).cuts == {4}
    frames = _run(folder, calib, tmp_path / "run")
    assert frames[3]["ego"].get("speed") is not None  # the drive before the gap has its speed ...
    assert frames[4]["ego"].get("speed") is None  # ... the first frame after it has no previous frame
    before = {o["track_id"] for f in frames[:4] for o in f["objects"] if o.get("track_id") is not None}
    after = {o["track_id"] for f in frames[4:] for o in f["objects"] if o.get("track_id") is not None}
    assert before and after and not before & after  # no track across the gap, no id used twice
    assert all(o.get("speed") is None for o in frames[4]["objects"])


def test_stills_carry_nothing_across_frames(gap_folder, tmp_path):
    folder, calib = gap_folder
    frames = _run(folder, calib, tmp_path / "stills", "--stills")
    assert all(f["ego"].get("speed") is None for f in frames)
    ids = [o["track_id"] for f in frames for o in f["objects"] if o.get("track_id") is not None]
    assert len(ids) == len(set(ids))  # every object of every frame is its own
    run = json.loads((tmp_path / "stills" / "run.json").read_text())
    assert run["config"]["source"]["timing"] == "unrelated stills"
    res = subprocess.run([sys.executable, "-m", "twin", "run", str(folder), "--calib", str(calib), "--out",
                          str(tmp_path / "x"), "--stills", "--fps", "5"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1 and "--stills" in res.stderr


def test_a_resumed_run_keeps_its_cuts(gap_folder, tmp_path):
    folder, calib = gap_folder
    out = tmp_path / "run"
    first = _run(folder, calib, out)
    for stage in ("track", "ego"):
        (out / "stages" / stage / "000005.json").unlink()
    (out / "frames" / "000005.json").unlink()
    assert _run(folder, calib, out) == first
