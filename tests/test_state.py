"""Checkpoints are data: round trips are exact, and a crafted file cannot run code."""

from __future__ import annotations

import json
import pickle
import subprocess
import sys
from dataclasses import dataclass

import numpy as np
import pytest

from twin.state import decode, encode


@dataclass
class Thing:
    x: np.ndarray
    name: str
    pairs: list
    by_id: dict


def test_round_trip_is_exact():
    t = Thing(np.array([0.1, 1 / 3, np.nan, np.inf], np.float64), "a", [(1.5, np.float32(2.25))],
              {7: np.arange(6, dtype=np.int32).reshape(2, 3), (1, 2): None})
    doc = json.loads(json.dumps(encode({"t": t, "n": np.int64(3), "f": np.float32(0.1)})))
    back = decode(doc, [Thing])
    assert isinstance(back["t"], Thing) and back["t"].name == "a"
    np.testing.assert_array_equal(back["t"].x, t.x)
    assert back["t"].x.dtype == np.float64 and back["t"].by_id[7].dtype == np.int32
    assert back["t"].pairs == [(1.5, 2.25)] and (1, 2) in back["t"].by_id
    assert back["n"] == 3 and back["f"] == float(np.float32(0.1))


@pytest.mark.parametrize("doc", [
    {"__type__": "Popen", "fields": {"args": ["touch", "/tmp/x"]}},
    {"__array__": "|O", "shape": [1], "data": [None]},
])
def test_unknown_types_are_refused(doc):
    with pytest.raises(ValueError):
        decode(doc, [Thing])


def test_unencodable_state_is_refused():
    with pytest.raises(TypeError):
        encode({"f": lambda: 0})


def test_crafted_checkpoint_does_not_run_code(tmp_path, image_folder, calib_file):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "twin", "run", str(image_folder), "--calib", str(calib_file), "--out", str(out),
           "--stages", "detect,lift,track", "--set", "detect.backend=files", "--set",
           f"detect.boxes={tmp_path / 'boxes.jsonl'}", "--quiet"]
    (tmp_path / "boxes.jsonl").write_text("".join(
        json.dumps({"frame": i, "cls": "car", "score": 0.9, "box": [10, 10, 30, 30]}) + "\n" for i in range(5)))
    assert subprocess.run(cmd, capture_output=True, text=True, timeout=120).returncode == 0
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    (out / "state" / "000002.pkl").write_bytes(pickle.dumps({"track": Evil()}))  # the old format
    (out / "state" / "000002.json").write_text(json.dumps(
        {"track": {"tracks": [{"__type__": "Popen", "fields": {"args": ["touch", str(marker)]}}]}}))
    for name in ("000003.json",):
        (out / "frames" / name).unlink()
        (out / "stages" / "track" / name).unlink()
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and not marker.exists()
    assert res.stderr.count("\n") == 1 and "000002.json" in res.stderr and "Popen" in res.stderr, res.stderr
