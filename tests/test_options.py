"""Stage options: every numeric one declares its valid values, ``--set`` rejects the rest
(NaN and inf included) with one line naming the option, and ``twin run --help`` shows them."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import cv2
import numpy as np
import pytest

from twin.stage import make_config, option_range
from twin.stages import STAGES


def _fields():
    return [(name, f) for name, cls in STAGES.items() for f in dataclasses.fields(cls.Config)]


def _numeric(f: dataclasses.Field) -> bool:
    return type(f.default) in (int, float)


BAD = [
    ("detect", "score_threshold", "5"),
    ("track", "max_age", "-5"),
    ("detect", "iou", "nan"),
    ("stereo", "num_disparities", "-16"),
    ("detect", "tile_overlap", "1"),
    ("detect", "confirm_below", "-0.1"),
    ("lift", "pitch_sigma", "-0.01"),
    ("track", "min_iou", "1.01"),
    ("track", "gate_sigma", "0"),
    ("stereo", "num_disparities", "15"),
    ("stereo", "block_size", "4"),
    ("stereo", "block_size", "-3"),
    ("stereo", "scale", "0"),
    ("stereo", "uniqueness", "101"),
    ("stereo", "pre_filter_cap", "200"),
    ("stereo", "disp12_max_diff", "-2"),
    ("stereo", "max_depth", "inf"),
    ("stereo", "mode", "sgbm5way"),
    ("lanes", "onnx_threshold", "1.5"),
    ("lanes", "work_width", "32"),
    ("lanes", "max_per_side", "-1"),
    ("traffic_lights", "stay", "-0.1"),
    ("traffic_lights", "green_mix", "0"),
    ("traffic_lights", "temperature", "-inf"),
    ("brake", "min_visible", "2"),
    ("brake", "max_age", "-1"),
    ("indicator", "f_step", "0"),  # inherited from BlinkConfig
    ("indicator", "max_phase", "nan"),
    ("indicator", "box_alpha", "0"),
    ("flow", "eps", "inf"),
    ("flow", "scale", "1.5"),
    ("flow", "stride", "-8"),
    ("ego", "min_inliers", "3"),
    ("ego", "quality", "NaN"),
    ("motion", "flow_correlation", "2"),
    ("motion", "prior_dof", "0"),
]


@pytest.mark.parametrize("stage,option,value", BAD, ids=[f"{s}.{o}={v}" for s, o, v in BAD])
def test_bad_values_are_rejected_naming_the_option(stage, option, value):
    with pytest.raises(ValueError) as err:
        make_config(STAGES[stage].Config, {option: value})
    msg = str(err.value)
    assert f"option '{option}'" in msg and value in msg, msg
    assert "\n" not in msg


@pytest.mark.parametrize("stage,option,value,message", [
    ("detect", "score_threshold", "5", r"^option 'score_threshold' takes a number in \[0, 1\], got 5$"),
    ("track", "max_age", "-5", r"^option 'max_age' takes an integer >= 0, got -5$"),
    ("detect", "iou", "nan", r"^option 'iou' takes a finite number in \[0, 1\], got nan$"),
    ("stereo", "block_size", "4", r"^option 'block_size' takes an odd integer >= 1, got 4$"),
    ("stereo", "mode", "x", r"^option 'mode' takes one of sgbm, hh, sgbm3way, hh4, got 'x'$"),
    ("track", "max_age", "1.5", r"^option 'max_age' takes an integer, got '1.5'$"),
])
def test_message_names_value_and_range(stage, option, value, message):
    with pytest.raises(ValueError, match=message):
        make_config(STAGES[stage].Config, {option: value})


GOOD = [
    ("detect", "score_threshold", "0", 0.0),
    ("detect", "score_threshold", "1", 1.0),
    ("detect", "iou", "1.0", 1.0),
    ("detect", "tile_overlap", "0", 0.0),
    ("detect", "tile_aspect", "1", 1.0),
    ("track", "max_age", "0", 0),
    ("track", "min_hits", "1", 1),
    ("stereo", "num_disparities", "16", 16),
    ("stereo", "block_size", "1", 1),
    ("stereo", "block_size", "11", 11),
    ("stereo", "scale", "1", 1.0),
    ("stereo", "disp12_max_diff", "-1", -1),  # off
    ("stereo", "speckle_window", "0", 0),  # off
    ("stereo", "cloud_max_points", "0", 0),  # no limit
    ("stereo", "pre_filter_cap", "127", 127),
    ("stereo", "uniqueness", "0", 0),
    ("stereo", "mode", "hh4", "hh4"),
    ("flow", "stride", "0", 0),  # automatic
    ("flow", "scale", "1", 1.0),
    ("lanes", "work_width", "64", 64),
    ("lanes", "max_per_side", "0", 0),  # all
    ("traffic_lights", "stay", "1", 1.0),
    ("traffic_lights", "trim_max", "0.5", 0.5),
    ("brake", "steady_window", "0", 0.0),
    ("indicator", "box_alpha", "1", 1.0),
    ("indicator", "max_phase", "3.14159", 3.14159),
    ("motion", "scale_correlation", "0", 0.0),
    ("ego", "min_inliers", "4", 4),
    ("lift", "horizon_margin", "0", 0.0),
]


@pytest.mark.parametrize("stage,option,value,parsed", GOOD, ids=[f"{s}.{o}={v}" for s, o, v, _ in GOOD])
def test_boundary_values_are_accepted(stage, option, value, parsed):
    cfg = make_config(STAGES[stage].Config, {option: value})
    assert getattr(cfg, option) == parsed


@pytest.mark.parametrize("stage,field", [(s, f.name) for s, f in _fields()])
def test_every_default_lies_in_its_range(stage, field):
    f = {x.name: x for x in dataclasses.fields(STAGES[stage].Config)}[field]
    rng = option_range(f)
    if _numeric(f):
        assert rng is not None, f"{stage}.{field} declares no range"
        if isinstance(f.default, float):
            assert math.isfinite(f.default)
    if rng is not None:
        assert f.default in rng, f"{stage}.{field} = {f.default!r} lies outside {rng}"
    if type(f.default) in (int, float, str):  # and the default, written out, passes make_config
        text = repr(f.default) if isinstance(f.default, float) else str(f.default)
        assert getattr(make_config(STAGES[stage].Config, {field: text}), field) == f.default


def test_help_shows_ranges_and_whole_summaries():
    from twin.cli import _stages_epilog

    text = _stages_epilog()
    lines = text.splitlines()
    assert "      score_threshold = 0.35  [0, 1]" in lines
    assert "      max_age = 4  >= 0" in lines
    assert "      block_size = 5  odd, >= 1" in lines
    assert "      disp12_max_diff = 1  >= -1" in lines
    assert "      keep_other = False" in lines  # booleans and free strings show no range
    brake = next(x for x in lines if x.startswith("  brake"))
    assert brake.endswith("in the rear-lamp regions against the track's own baseline, with hysteresis."), brake
    for name, cls in STAGES.items():  # each summary is the docstring's whole first paragraph
        first = " ".join((cls.__doc__ or "").strip().split("\n\n")[0].split())
        assert any(x.startswith(f"  {name}") and x.endswith(first) for x in lines), name


def test_cli_rejects_out_of_range_option_in_one_line(tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(2):
        cv2.imwrite(str(folder / f"{i:06d}.png"), rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    calib = tmp_path / "calib.yaml"
    calib.write_text("camera: {fx: 50.0, fy: 48.0, cx: 31.5, cy: 23.5, width: 64, height: 48}\n"
                     "mounting: {height: 1.5, pitch: 0.05}\n")
    res = subprocess.run([sys.executable, "-m", "twin", "run", str(folder), "--calib", str(calib),
                          "--out", str(tmp_path / "run"), "--set", "detect.score_threshold=5"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode != 0
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("twin: error:"), lines[0]
    assert "stage 'detect'" in lines[0] and "score_threshold" in lines[0] and "[0, 1]" in lines[0], lines[0]
    assert not (tmp_path / "run" / "frames").exists() or not any((tmp_path / "run" / "frames").iterdir())
