import json
import time
from dataclasses import dataclass

import numpy as np
import pytest

from twin.errors import InputError
from twin.plan import order_stages
from twin.runner import Runner, StageError
from twin.sources import open_source
from twin.stage import Stage, StageConfig


@dataclass
class BrightConfig(StageConfig):
    gain: float = 1.0


class Bright(Stage):
    """Mean brightness as an object score (stateless, reads the image)."""

    name = "bright"
    Config = BrightConfig
    provides = ("objects", "objects.cls", "objects.score")

    def process(self, ctx):
        ctx.debug("half", ctx.frame.image[::2, ::2])
        score = float(ctx.frame.image.mean()) / 255.0 * self.config.gain
        return {"objects": [{"key": 0, "cls": "car", "score": round(score, 6)}]}


class Count(Stage):
    """Stateful: numbers the objects it has seen so far (like a tracker's ids)."""

    name = "count"
    consumes = ("objects.score",)
    provides = ("objects.track_id",)
    stateful = True
    needs_previous = True

    def __init__(self, config=None):
        super().__init__(config)
        self.seen = 0

    def process(self, ctx):
        objs = [{"key": o["key"], "track_id": self.seen + k} for k, o in enumerate(ctx.get("objects", []))]
        self.seen += len(objs)
        assert (ctx.previous is None) == (ctx.frame.index == 0)
        return {"objects": objs}

    def state_dict(self):
        return self.seen

    def load_state(self, state):
        self.seen = state or 0


class Boom(Stage):
    name = "boom"

    def process(self, ctx):
        if ctx.frame.index == 3:
            raise ZeroDivisionError("bad luck")
        return {}


def frames_bytes(run):
    return {p.name: p.read_bytes() for p in sorted((run / "frames").glob("*.json"))}


@pytest.fixture
def source(image_folder, calib_file):
    return open_source(image_folder, calib_file)


def test_run_writes_frames_fragments_and_timings(source, tmp_path):
    out = tmp_path / "run"
    summary = Runner(source, out, [Count(), Bright()], debug=True).run(progress=False)
    assert summary.computed == 5
    frame = json.loads((out / "frames" / "000004.json").read_text())
    assert frame["stages"] == ["bright", "count"]  # dependency order
    assert frame["objects"][0]["track_id"] == 4
    assert frame["objects"][0]["cls"] == "car" and "key" not in frame["objects"][0]  # merged, no keys
    # a fragment holds only its stage's fields, by key
    assert json.loads((out / "stages/count/000004.json").read_text()) == {"objects": [{"key": 0, "track_id": 4}]}
    assert frame["debug"] == {"bright/half": "debug/bright/half/000004.jpg"}  # colour: JPEG
    assert (out / "debug/bright/half/000004.jpg").is_file()
    assert (out / "stages/bright/000004.json").is_file()
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "done"
    assert set(run["timings_ms"]) == {"bright", "count", "runner", "debug"}


def test_resume_restores_deleted_frames_byte_identical(source, tmp_path):
    out = tmp_path / "run"
    Runner(source, out, [Bright(), Count()]).run(progress=False)
    before = frames_bytes(out)
    (out / "frames" / "000001.json").unlink()  # rebuilt from fragments
    (out / "frames" / "000003.json").unlink()
    (out / "stages" / "count" / "000003.json").unlink()  # recomputed from checkpoint 2
    (out / "frames" / "000004.json").unlink()
    (out / "stages" / "count" / "000004.json").unlink()
    (out / "state" / "000003.json").unlink()  # no checkpoint: the stateful stage replays
    s = Runner(source, out, [Bright(), Count()]).run(progress=False)
    assert s.reused == 2 and s.computed == 3
    assert frames_bytes(out) == before


def test_interrupted_run_resumes(source, tmp_path):
    out = tmp_path / "run"
    Runner(source, out, [Bright(), Count()]).run(progress=False, limit=2)
    assert json.loads((out / "run.json").read_text())["status"] == "incomplete"
    s = Runner(source, out, [Bright(), Count()]).run(progress=False)
    assert (s.reused, s.computed) == (2, 3)
    fresh = tmp_path / "fresh"
    Runner(source, fresh, [Bright(), Count()]).run(progress=False)
    assert frames_bytes(out) == frames_bytes(fresh)


def test_other_config_refused_unless_forced(source, tmp_path):
    out = tmp_path / "run"
    Runner(source, out, [Bright()]).run(progress=False)
    with pytest.raises(InputError, match="another source or configuration"):
        Runner(source, out, [Bright(BrightConfig(gain=0.5))]).run(progress=False)
    Runner(source, out, [Bright(BrightConfig(gain=0.5))], force=True).run(progress=False)
    assert json.loads((out / "frames/000000.json").read_text())["objects"][0]["score"] > 0


def test_stage_error_names_stage_and_frame_and_keeps_work(source, tmp_path):
    out = tmp_path / "run"
    with pytest.raises(StageError, match="stage 'boom' failed on frame 3: ZeroDivisionError"):
        Runner(source, out, [Boom()]).run(progress=False)
    assert len(frames_bytes(out)) == 3
    assert "ZeroDivisionError" in (out / "error.log").read_text()


def test_refuses_foreign_folder(source, tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "precious.txt").write_text("keep me")
    with pytest.raises(InputError, match="not empty"):
        Runner(source, tmp_path / "x", []).run(progress=False)
    assert (tmp_path / "x" / "precious.txt").read_text() == "keep me"


def test_order_stages_requires():
    with pytest.raises(InputError, match="stage 'count' consumes 'objects.score', which no selected stage provides"):
        order_stages([Count()])


class Broken(Stage):
    name = "broken"
    provides = ("objects", "objects.cls", "objects.score")

    def process(self, ctx):
        return {"objects": [{"key": 0, "cls": "spaceship", "score": 0.5}]}


def test_schema_breaking_fragment_is_reported(source, tmp_path):
    with pytest.raises(StageError, match="frame 0: .* breaks the scene schema at 'objects.0.cls'"):
        Runner(source, tmp_path / "run", [Broken()]).run(progress=False)


class SlowDrawing(Stage):
    """A cheap stage whose debug image is slow to draw (a lazy callable)."""

    name = "slow_drawing"
    provides = ("objects",)

    def process(self, ctx):
        def draw():
            time.sleep(0.05)
            return np.zeros((8, 8), np.uint8)
        ctx.debug("mask", draw)
        return {"objects": []}


def test_debug_drawing_is_timed_apart_from_the_stage(source, tmp_path):
    out = tmp_path / "run"
    summary = Runner(source, out, [SlowDrawing()], debug=True).run(progress=False)
    t = summary.timings
    assert t["slow_drawing"]["p50_ms"] < 20 and t["debug"]["p50_ms"] >= 50
    assert t["runner"]["p50_ms"] < 40  # nor in the runner's overhead
    frame = json.loads((out / "frames" / "000000.json").read_text())
    assert frame["debug"] == {"slow_drawing/mask": "debug/slow_drawing/mask/000000.png"}  # a mask: PNG
    assert not (tmp_path / "plain").exists()
    Runner(source, tmp_path / "plain", [SlowDrawing()]).run(progress=False)  # debug off: never drawn
    assert json.loads((tmp_path / "plain/frames/000000.json").read_text())["debug"] == {}


class Ahead(Stage):
    """Brightness worked out ahead of time, in the runner's second thread."""

    name = "ahead"
    provides = ("objects", "objects.cls", "objects.score")

    def __init__(self, config=None, fail_at=None):
        super().__init__(config)
        self.threads: dict[int, str] = {}
        self.inline: list[int] = []
        self.fail_at = fail_at

    def prefetch(self, frame):
        import threading

        if frame.index == self.fail_at:
            raise ValueError("no good")
        self.threads[frame.index] = threading.current_thread().name
        return round(float(frame.image.mean()) / 255.0, 6)

    def process(self, ctx):
        if ctx.prefetched is None:
            self.inline.append(ctx.frame.index)
        score = ctx.prefetched if ctx.prefetched is not None else round(float(ctx.frame.image.mean()) / 255.0, 6)
        return {"objects": [{"key": 0, "cls": "car", "score": score}]}


def test_prefetch_runs_in_the_second_thread_ahead_and_gives_the_same_frames(image_folder, calib_file, tmp_path):
    stage = Ahead()
    summary = Runner(open_source(image_folder, calib_file), tmp_path / "a", [stage, Count()]).run(progress=False)
    assert stage.inline == [] and set(stage.threads) == set(range(5))
    assert all(name.startswith("twin-ahead") for name in stage.threads.values())
    assert "ahead ahead" in summary.timings and summary.timings["ahead ahead"]["frames"] == 5
    plain = Runner(open_source(image_folder, calib_file), tmp_path / "b", [Bright(), Count()])
    plain.run(progress=False)
    for i in range(5):
        name = f"{i:06d}.json"
        a = json.loads((tmp_path / "a" / "frames" / name).read_text())
        b = json.loads((tmp_path / "b" / "frames" / name).read_text())
        assert a["objects"] == b["objects"]


def test_a_prefetch_error_is_the_stages_on_that_frame(image_folder, calib_file, tmp_path):
    runner = Runner(open_source(image_folder, calib_file), tmp_path / "a", [Ahead(fail_at=3)])
    with pytest.raises(StageError, match="stage 'ahead' failed on frame 3: ValueError: no good"):
        runner.run(progress=False)
    assert sorted(p.name for p in (tmp_path / "a" / "frames").iterdir()) == [f"{i:06d}.json" for i in range(3)]
