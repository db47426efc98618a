"""Golden debug images of the object stages on a synthetic frame with its true boxes."""

import json

import pytest

from twin.plan import merge_fragment
from twin.sources import open_source
from twin.stage import Context
from twin.stages import Lift, Track
from twin.synth import synthesize

from .golden import assert_golden


@pytest.fixture(scope="module")
def frame(tmp_path_factory):
    out = synthesize(tmp_path_factory.mktemp("synth") / "s", frames=8, seed=0, preset="small")
    src = open_source(out)
    truth = json.loads((out / "truth" / "000007.json").read_text())
    return src.frame(7), truth


def debug_images(stage, ctx_frame, scene):
    """The stage's fragment and debug images; the fragment is merged into ``scene``."""
    images = {}
    frag = stage.process(Context(ctx_frame, None, scene, debug=lambda name, img: images.__setitem__(
        name, img() if callable(img) else img), stage=stage.name))
    merge_fragment(scene, stage, frag)
    return frag, images


def test_lift_and_track_debug_images(frame):
    f, truth = frame
    detections = {"objects": [{"cls": o["cls"], "score": 1.0, "box": o["box"], "truncated": o["truncated"]}
                              for o in truth["objects"]], "traffic_lights": [], "signs": []}
    scene = dict(detections)
    lifted, images = debug_images(Lift(), f, scene)
    assert len(lifted["objects"]) == len(truth["objects"])
    assert all(o.get("center") is not None for o in scene["objects"])
    assert_golden("objects/bottom_points", images["bottom_points"], tol=1.0)
    assert_golden("objects/bev_lifted", images["bev"], tol=1.0)
    tracked, images = debug_images(Track(), f, scene)
    assert len(tracked["objects"]) == len(truth["objects"])
    assert all(o["track_id"] is not None for o in tracked["objects"])
    assert_golden("objects/ids", images["ids"], tol=1.0)
    assert images["bev"].shape[2] == 3
