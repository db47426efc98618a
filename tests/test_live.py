"""Live viewing while a run is made (``twin run --view rerun|viser``) and ``--realtime``:
each frame reaches the viewer as it lands; the live Rerun recording holds what ``twin
view`` would write; a realtime run drops what it cannot keep up with and says so."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from tests.test_viewer_rerun import read_recording
from twin.cli import build_stages, main
from twin.runner import RealtimeClock, Runner
from twin.sources import open_source
from twin.viewer.live import LiveRerun, LiveViser
from twin.viewer.rerun_view import record_run
from twin.viewer.screenshots import free_port

FRAMES = 8
STAGES = "detect,lift,track,lanes"


@pytest.fixture(scope="module")
def sequence(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("live") / "seq"
    assert main(["synth", "--out", str(out), "--frames", str(FRAMES), "--seed", "1", "--quiet"]) == 0
    return out


def _runner(sequence: Path, out: Path, **kw) -> Runner:
    return Runner(open_source(sequence), out, build_stages(STAGES, []), **kw)


def test_viser_gains_each_frame_and_shows_the_newest(sequence, tmp_path):
    live = LiveViser(tmp_path / "run", port=free_port())
    seen = []
    try:
        def hook(i, path):
            live.add(i, path)
            seen.append(i)
        _runner(sequence, tmp_path / "run").run(progress=False, on_frame=hook)
        live.drain()
        twin = live.twin
        assert seen == list(range(FRAMES))
        assert [f.index for f in twin.frames] == list(range(FRAMES))
        assert twin.current == FRAMES - 1 and twin.slider.max == FRAMES - 1
        with urllib.request.urlopen(live.url, timeout=10) as r:
            assert r.status == 200
    finally:
        live.close()


def test_live_rerun_recording_equals_twin_views(sequence, tmp_path):
    run = tmp_path / "run"
    live = LiveRerun(run, port=free_port(), display=False)
    try:
        with urllib.request.urlopen(live.url, timeout=10) as r:  # the web viewer is up before the run
            assert r.status == 200
        _runner(sequence, run).run(progress=False, on_frame=live.add)
        live.drain()
    finally:
        live.close()
    assert live.proc.poll() is not None  # the server went with the viewer
    _, live_rows = read_recording(run / "twin.rrd")
    record_run(run, tmp_path / "view.rrd")
    _, rows = read_recording(tmp_path / "view.rrd")
    assert set(live_rows) == set(rows)
    for entity, by_frame in rows.items():
        assert sorted(live_rows[entity]) == sorted(by_frame), entity
    assert sorted(rows["/world/ego"]) == list(range(FRAMES))


def test_cli_view_serves_during_and_after_the_run_until_ctrl_c(sequence, tmp_path):
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "twin", "run", str(sequence), "--out", str(tmp_path / "run"),
                             "--stages", STAGES, "--view", "viser", "--port", str(port), "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        end = time.monotonic() + 240
        served = False
        while time.monotonic() < end and proc.poll() is None and not served:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}", timeout=2) as r:
                    served = r.status == 200
            except OSError:
                time.sleep(0.2)
        assert served
        while time.monotonic() < end and len(list((tmp_path / "run" / "frames").glob("*.json"))) < FRAMES:
            time.sleep(0.2)
        time.sleep(1.0)
        assert proc.poll() is None  # the viewer stays up after the run
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "still serving" in out and "Traceback" not in err


def test_realtime_drops_frames_it_cannot_keep_up_with(sequence, tmp_path):
    source = open_source(sequence, fps=40.0)  # faster than the stages: frames must go
    out = tmp_path / "rt"
    summary = Runner(source, out, build_stages(STAGES, []), realtime=True).run(progress=False)
    kept = sorted(int(p.stem) for p in (out / "frames").glob("*.json"))
    assert summary.dropped > 0 and summary.computed == len(kept) and len(kept) + summary.dropped == FRAMES
    assert kept[0] == 0
    doc = json.loads((out / "run.json").read_text())
    assert doc["status"] == "done" and doc["dropped"] == summary.dropped and doc["config"]["realtime"] is True
    frames = [json.loads((out / "frames" / f"{i:06d}.json").read_text()) for i in kept]
    ids = [{o["track_id"] for o in f["objects"] if o["track_id"] is not None} for f in frames]
    assert any(a & b for a, b in zip(ids, ids[1:]))  # tracks go on across the dropped frames
    # a realtime run is never resumed: its frames depend on the host's speed
    res = subprocess.run([sys.executable, "-m", "twin", "run", str(sequence), "--out", str(out), "--realtime",
                          "--stages", STAGES, "--fps", "40"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and "starts afresh" in res.stderr


def test_realtime_clock_waits_when_ahead_and_skips_when_behind(sequence):
    source = open_source(sequence, fps=20.0)
    clock = RealtimeClock(source, 0)
    t0 = time.perf_counter()
    assert clock.next(0, FRAMES) == 1  # ahead of the source: waits for frame 1 ...
    assert time.perf_counter() - t0 >= 0.045  # ... 50 ms after frame 0
    time.sleep(0.16)
    assert clock.next(1, FRAMES) >= 4  # behind: the newest frame out by now (t >= 0.21 s), not frame 2
    assert clock.next(FRAMES - 1, FRAMES) == FRAMES
