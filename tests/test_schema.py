import json

import pytest
from pydantic import ValidationError

from twin.schema import SCHEMA_FILE, Frame, schema_text

CAMERA = {"intrinsics": {"fx": 500, "fy": 490, "cx": 320, "cy": 180, "width": 640, "height": 360},
          "T_ego_cam": [[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 1.5], [0, 0, 0, 1]]}


def test_committed_schema_is_current():
    assert SCHEMA_FILE.read_text() == schema_text(), "regenerate with: twin schema > twin/scene.schema.json"


def test_minimal_frame_defaults_are_explicit_unknowns():
    f = Frame.model_validate({"index": 0, "timestamp": 0.0, "camera": CAMERA,
                              "objects": [{"cls": "car", "score": 0.9}]})
    o = f.objects[0]
    assert (o.motion, o.brake, o.indicator, o.subclass) == ("unknown",) * 4
    assert o.center is None and o.speed is None
    doc = json.loads(f.model_dump_json())
    assert doc["schema_version"] == "1.6"


@pytest.mark.parametrize("patch", [
    {"objects": [{"cls": "car", "score": 1.5}]},
    {"objects": [{"cls": "car", "score": 0.5, "center": [1, 2]}]},
    {"lanes": [{"id": 0, "points": [], "confidence": 1, "color": "blue"}]},
    {"traffic_lights": [{"score": 1, "state": "purple"}]},
    {"index": -1},
    {"surprise": 1},
])
def test_invalid_frames_rejected(patch):
    with pytest.raises(ValidationError):
        Frame.model_validate({"index": 0, "timestamp": 0.0, "camera": CAMERA} | patch)
