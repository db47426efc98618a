"""``twin batch`` on a local Ray with 2 CPUs: chunked sequences give the frames of
separate ``twin run``s byte for byte, also when a worker is killed in the middle of a
task; finished sequences are skipped, a failing one is reported while the others finish."""

from __future__ import annotations

import fcntl
import filecmp
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from twin.batch import run_names
from twin.cli import main
from twin.errors import InputError

pytest.importorskip("ray", reason="twin batch needs Ray (pip install 'twin[cluster]')")

FRAMES = 10


def _batch(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "twin", "batch", *args, "--cpus", "2", "--quiet"],
                          capture_output=True, text=True, timeout=timeout)


def _differing(a: Path, b: Path) -> list[str]:
    names = sorted(p.name for p in (a / "frames").glob("*.json"))
    assert names == sorted(p.name for p in (b / "frames").glob("*.json"))
    assert len(names) == FRAMES
    return [n for n in names if not filecmp.cmp(a / "frames" / n, b / "frames" / n, shallow=False)]


@pytest.fixture(scope="module")
def sequences(tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("batch-src")
    out = []
    for seed in range(3):
        assert main(["synth", "--out", str(root / f"seq{seed}"), "--frames", str(FRAMES), "--seed", str(seed),
                     "--quiet"]) == 0
        out.append(root / f"seq{seed}")
    return out


@pytest.fixture(scope="module")
def references(sequences, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("batch-ref")
    for s in sequences:
        assert main(["run", str(s), "--out", str(root / s.name), "--quiet"]) == 0
    return {s.name: root / s.name for s in sequences}


def test_batch_gives_the_frames_of_separate_runs_and_skips_finished(sequences, references, tmp_path):
    out = tmp_path / "runs"
    res = _batch(*map(str, sequences), "--out", str(out), "--chunk", "4")
    assert res.returncode == 0, res.stderr
    for s in sequences:
        assert _differing(out / s.name, references[s.name]) == []
        assert json.loads((out / s.name / "run.json").read_text())["status"] == "done"
    doc = json.loads((out / "batch.json").read_text())
    assert [r["name"] for r in doc["sequences"]] == ["seq0", "seq1", "seq2"]
    assert all(r["status"] == "done" and r["frames"] == FRAMES and r["fps"] > 0 for r in doc["sequences"])
    assert all(r["objects"].get("car", 0) >= 1 and "detect" in r["stage_ms"] for r in doc["sequences"])
    assert "frames/s" in res.stdout and "seq2" in res.stdout
    again = _batch(*map(str, sequences), "--out", str(out), "--chunk", "4")
    assert again.returncode == 0, again.stderr
    assert "skipping 3 finished" in again.stdout
    assert json.loads((out / "batch.json").read_text())["skipped"] == 3


def _held(lock: Path) -> bool:
    """Whether a run holds the run folder's lock now."""
    try:
        with open(lock, "a+") as f:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return False
    except BlockingIOError:
        return True
    except OSError:
        return False


def test_a_worker_killed_mid_task_is_retried_and_the_frames_stay_identical(sequences, references, tmp_path):
    seq = sequences[1]
    out = tmp_path / "runs"
    proc = subprocess.Popen([sys.executable, "-m", "twin", "batch", str(seq), "--out", str(out), "--chunk", "5",
                             "--cpus", "2", "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    run, killed = out / seq.name, None
    try:
        end = time.monotonic() + 300
        while killed is None and time.monotonic() < end and proc.poll() is None:
            frames = len(list((run / "frames").glob("*.json"))) if (run / "frames").is_dir() else 0
            lock = run / ".lock"
            # inside the first chunk, with a frame written and the task's run holding the lock
            if 1 <= frames < 4 and lock.is_file() and _held(lock):
                holder = lock.read_text().split()
                if holder and holder[0] == "pid":
                    killed = int(holder[1])
                    os.kill(killed, signal.SIGKILL)
            time.sleep(0.02)
        stdout, stderr = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert killed is not None and killed != proc.pid, "no task was caught in flight"
    assert proc.returncode == 0, stderr
    assert _differing(run, references[seq.name]) == []


def test_a_failing_sequence_is_reported_and_the_others_finish(sequences, references, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(sequences[2], bad)
    sorted((bad / "left").iterdir())[6].write_bytes(b"not an image")
    out = tmp_path / "runs"
    res = _batch(str(sequences[0]), str(bad), "--out", str(out), "--chunk", "4")
    assert res.returncode == 1
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith("twin: error: 1 of 2 sequences failed: bad: ") and "000006" in last, res.stderr
    assert "Traceback" not in res.stderr
    assert _differing(out / "seq0", references["seq0"]) == []
    rows = {r["name"]: r for r in json.loads((out / "batch.json").read_text())["sequences"]}
    assert rows["seq0"]["status"] == "done" and rows["bad"]["status"] == "failed"


def test_bad_input_fails_before_ray_starts(sequences, tmp_path):
    res = _batch(str(sequences[0]), str(tmp_path / "missing"), "--out", str(tmp_path / "runs"))
    assert res.returncode == 2 and res.stderr.startswith("twin: error: no such file or folder")
    res = _batch(str(sequences[0]), str(sequences[0]), "--out", str(tmp_path / "runs"))
    assert res.returncode == 2 and "given twice" in res.stderr
    res = _batch(str(sequences[0]), "--out", str(tmp_path / "runs"), "--chunk", "0")
    assert res.returncode == 2 and "--chunk" in res.stderr


def test_run_folders_are_named_after_the_sources_and_kept_apart(tmp_path):
    a, b = tmp_path / "x" / "02", tmp_path / "y" / "02"
    for p in (a, b, tmp_path / "drive"):
        p.mkdir(parents=True)
    assert run_names([str(tmp_path / "drive"), str(a)]) == ["drive", "02"]
    assert run_names([str(a), str(b)]) == ["x-02", "y-02"]
    video = tmp_path / "clip.mp4"
    video.write_bytes(b"")
    assert run_names([str(video)]) == ["clip"]
    with pytest.raises(InputError, match="given twice"):
        run_names([str(a), str(a)])
