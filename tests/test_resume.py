"""Resume with the real stages on a real stereo sequence: whatever was lost (frames,
fragments of any stage, checkpoints, a run killed at random moments), running the same
command again gives frame files byte-identical to an uninterrupted run."""

from __future__ import annotations

import filecmp
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import data_path


def _run(source: Path, out: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "twin", "run", str(source), "--out", str(out), "--quiet"],
                          capture_output=True, text=True, timeout=timeout)


def _same_frames(a: Path, b: Path) -> list[str]:
    names = sorted(p.name for p in (a / "frames").glob("*.json"))
    assert names == sorted(p.name for p in (b / "frames").glob("*.json"))
    return [n for n in names if not filecmp.cmp(a / "frames" / n, b / "frames" / n, shallow=False)]


@pytest.fixture(scope="module")
def sequence() -> Path:
    return data_path("kitti-odometry", "sequences", "02")


@pytest.fixture(scope="module")
def reference(sequence, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("resume") / "reference"
    res = _run(sequence, out)
    assert res.returncode == 0, res.stderr
    return out


def test_lost_fragments_of_every_stage_are_rebuilt(sequence, reference, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    stages = sorted(p.name for p in (out / "stages").iterdir())
    assert {"flow", "stereo", "motion", "ego", "track"} <= set(stages)
    n = len(list((out / "frames").glob("*.json")))
    # each stage loses its fragment of a different frame, with that frame's merged file;
    # some frames lose several stages' fragments, one also its state checkpoint
    for k, stage in enumerate(stages):
        i = 1 + (k * 3) % (n - 1)
        (out / "stages" / stage / f"{i:06d}.json").unlink(missing_ok=True)
        (out / "frames" / f"{i:06d}.json").unlink(missing_ok=True)
    (out / "state" / "000004.json").unlink()
    (out / "frames" / "000005.json").unlink(missing_ok=True)
    res = _run(sequence, out)
    assert res.returncode == 0, res.stderr
    assert _same_frames(reference, out) == []


def test_motion_fragment_alone_rebuilt_with_its_products(sequence, reference, tmp_path):
    # the case where motion once ran without flow and stereo on resume (issue: an object's yaw changed)
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    (out / "frames" / "000007.json").unlink()
    (out / "stages" / "motion" / "000007.json").unlink()
    res = _run(sequence, out)
    assert res.returncode == 0, res.stderr
    assert _same_frames(reference, out) == []
    assert filecmp.cmp(reference / "stages" / "motion" / "000007.json", out / "stages" / "motion" / "000007.json",
                       shallow=False)


def test_killed_at_random_moments_then_resumed(sequence, reference, tmp_path):
    out = tmp_path / "run"
    rng = random.Random(7)
    for _ in range(3):
        proc = subprocess.Popen([sys.executable, "-m", "twin", "run", str(sequence), "--out", str(out), "--quiet"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        time.sleep(rng.uniform(2.0, 8.0))  # start-up (imports, models) takes a few seconds
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    res = _run(sequence, out)
    assert res.returncode == 0, res.stderr
    assert _same_frames(reference, out) == []
