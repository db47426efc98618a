"""The signs stage: proposals, the bundled classifier on drawn signs, the track vote, and
the GTSDB/GTSRB evaluations (real data where ../shared/data has it)."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.conftest import data_path
from twin.stages.sign_proposals import colour_masks, crops, grown, joined_pieces, outlines, propose, refine, white_plates
from twin.stages.signs import SignTracker, Signs, one_per_sign
from twin.stages.sign_proposals import PAINT, PLATE
from twin.synth.sign_art import SIGN_CLASSES, Style, draw, sign_text


#: the narrow bold face of real plates where the machine has it (Hershey otherwise)
FONT = "/usr/share/fonts/truetype/dejavu/DejaVuSansCondensed-Bold.ttf"


def scene_with(name: str, size: int, at: tuple[int, int], shape=(360, 640), seed: int = 0) -> np.ndarray:
    """A grey street-ish image with the sign ``name`` pasted at ``at`` (top-left), ``size`` px."""
    rng = np.random.default_rng(seed)
    img = np.clip(rng.normal(110, 12, (*shape, 3)), 0, 255).astype(np.uint8)
    style = Style(font=FONT) if Path(FONT).is_file() and importlib.util.find_spec("PIL") else Style()
    plate, a = draw(name, size, style, rng=np.random.default_rng(1))
    x, y = at
    roi = img[y:y + size, x:x + size].astype(np.float32)
    img[y:y + size, x:x + size] = (plate * a[..., None] + roi * (1 - a[..., None])).astype(np.uint8)
    return img


def test_every_class_but_background_has_artwork():
    for name in SIGN_CLASSES:
        if name == "background":
            with pytest.raises(ValueError):
                draw(name, 32)
            continue
        img, a = draw(name, 48, Style(), np.random.default_rng(0), end_value=80)
        assert img.shape == (48, 48, 3) and a.shape == (48, 48)
        assert 0.4 < a.mean() <= 1.0, name  # the outline fills most of its square


def test_sign_text():
    assert sign_text("stop", None, "unknown") == "STOP"
    assert sign_text("speed_limit", 50.0, "km/h") == "50"
    assert sign_text("speed_limit", 35.0, "mph") == "SPEED LIMIT 35"
    assert sign_text("warning", None, "unknown") == ""


def test_colour_masks_shape_check():
    with pytest.raises(ValueError, match="BGR uint8"):
        colour_masks(np.zeros((10, 10), np.uint8))


def test_colour_masks_pick_the_sign_colours():
    img = np.full((10, 30, 3), 120, np.uint8)
    img[:, :10] = (40, 30, 200)  # red
    img[:, 10:20] = (160, 80, 20)  # blue
    img[:, 20:] = (20, 190, 240)  # yellow
    m = colour_masks(img)
    assert m["red"][:, :10].all() and not m["red"][:, 10:].any()
    assert m["blue"][:, 10:20].all() and not m["blue"][:, :10].any() and not m["blue"][:, 20:].any()
    assert m["yellow"][:, 20:].all() and not m["yellow"][:, :20].any()


@pytest.mark.parametrize("name", ["limit_50", "stop", "no_entry", "yield", "mandatory", "warning"])
def test_a_drawn_sign_is_proposed_with_its_box(name):
    img = scene_with(name, 40, (300, 100))
    boxes, family = propose(img)
    assert (family == PAINT).all()
    truth = np.array([[300, 100, 340, 140]], float)
    from twin.objects import box_iou

    assert len(boxes) and box_iou(truth, boxes).max() > 0.6, name


def test_holes_find_a_ring_that_touches_other_paint():
    mask = np.zeros((50, 50), np.uint8)  # at 1/POOL resolution
    cv2.circle(mask, (25, 25), 10, 255, 2)
    mask[34:, 20:30] = 255  # red paint below the ring, touching it: one outline
    _, _, inner = outlines(mask)
    boxes = grown(inner, 10, 300)
    ring = np.array([[30, 30, 70, 70]], float)
    from twin.objects import box_iou

    assert box_iou(ring, boxes).max() > 0.7


def test_joined_pieces_restore_a_disc_cut_by_its_bar():
    top, bottom = np.array([[10, 10, 50, 26]], float), np.array([[11, 34, 49, 50]], float)
    u, _ = joined_pieces(np.vstack((top, bottom)), np.array([500.0, 500.0]), 12)
    assert np.allclose(u, [[10, 10, 50, 50]])


def test_refine_traces_the_box_at_full_resolution():
    img = scene_with("limit_50", 21, (301, 101))
    assert np.allclose(refine(img, np.array([300.0, 100, 324, 122])), [301, 101, 322, 122], atol=1)


def test_white_plates_need_writing():
    img = np.full((200, 200, 3), 60, np.uint8)
    img[20:80, 20:68] = 230  # a blank white panel: no writing, no plate
    plate, a = draw("us_limit_45", 64, rng=np.random.default_rng(0))
    img[100:164, 120:184] = (plate * a[..., None] + img[100:164, 120:184] * (1 - a[..., None])).astype(np.uint8)
    small = cv2.resize(img, (100, 100), interpolation=cv2.INTER_AREA)
    boxes = white_plates(small, 12, 300)
    assert len(boxes) == 1 and boxes[0][0] >= 120 and boxes[0][1] >= 100


def test_crops_repeat_the_edge_outside_the_image():
    img = np.zeros((20, 20, 3), np.uint8)
    img[:, :10] = 200
    c = crops(img, np.array([[-5, 0, 5, 10]]), size=8, pad=0.0)
    assert c.shape == (1, 3, 8, 8) and c.dtype == np.float32
    assert (c[0] == 200).all()  # left of the image is the repeated left column


def test_one_per_sign_keeps_the_best_of_overlapping_boxes():
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [2, 2, 7, 7], [30, 30, 40, 40]], float)
    keep = one_per_sign(boxes, np.array([0.7, 0.9, 0.8, 0.5]), 0.3)
    assert keep.tolist() == [1, 3]  # 0 overlaps 1, 2 lies inside it


def test_track_vote_outlasts_one_bad_look():
    t = SignTracker(0.2, 2)
    box = np.array([[10, 10, 30, 30]], float)
    good, bad = np.array([[0.05, 0.9, 0.05]]), np.array([[0.05, 0.3, 0.65]])
    ids = [t.update(box + i, p)[0] for i, p in enumerate([good, good, bad])]
    assert len({x.id for x in ids}) == 1
    assert ids[-1].votes.argmax() == 1 and ids[-1].looks == 3
    t.update(np.zeros((0, 4)), np.zeros((0, 3)))
    t.update(np.zeros((0, 4)), np.zeros((0, 3)))
    t.update(np.zeros((0, 4)), np.zeros((0, 3)))
    assert not t.tracks  # dropped after max_age misses
    assert t.update(box, good)[0].id == 2  # ids are not reused


@pytest.mark.parametrize("name,kind,value", [("limit_30", "speed_limit", 30.0), ("limit_80", "speed_limit", 80.0),
                                             ("stop", "stop", None), ("no_entry", "no_entry", None),
                                             ("yield", "yield", None), ("us_limit_45", "speed_limit", 45.0)])
def test_bundled_classifier_reads_drawn_signs_in_a_scene(name, kind, value):
    stage = Signs()
    img = scene_with(name, 48, (400, 60), seed=3)
    boxes, probs, _, _ = stage.find(img)
    assert len(boxes) >= 1
    from twin.stages.signs import describe

    best, _, _ = stage.net.decide(probs[:1])
    d = describe(stage.net.classes[int(best[0])], stage.net.kinds)
    assert (d["kind"], d["value"]) == (kind, value)


def test_what_found_a_proposal_bounds_its_class():
    net = Signs().net
    k = len(net.classes)
    p = np.full((2, k), 1.0 / k, np.float32)
    out = net.allowed(p, np.array([PAINT, PLATE]))
    us = np.array([n.startswith("us_limit") or n == "us_plate" for n in net.classes])
    assert (out[0, us] == 0).all() and (out[1, ~us & (np.arange(k) != net.background)] == 0).all()
    np.testing.assert_allclose(out.sum(axis=1), 1.0, rtol=1e-5)  # the excluded share went to the background


def test_the_detector_is_a_second_witness_of_stop():
    net = Signs().net
    k = len(net.classes)
    p = np.full((2, k), 1.0 / k, np.float32)
    out = net.with_detector(p, np.array([0.0, 0.6]))
    i = net.classes.index("stop")
    np.testing.assert_allclose(out[0], p[0], rtol=1e-5)
    assert out[1, i] == pytest.approx(1 - (1 - 1 / k) * 0.4, rel=1e-5)
    np.testing.assert_allclose(out.sum(axis=1), 1.0, rtol=1e-5)


def test_a_proposal_where_one_was_a_frame_ago_keeps_its_class_for_refresh_frames():
    stage = Signs()
    img = scene_with("limit_50", 48, (400, 60), seed=3)
    *_, looks = stage.find(img)
    assert (looks.age == 0).all()
    ages = []
    for _ in range(5):
        *_, looks = stage.find(img, known=looks)
        ages.append(int(looks.age.max()))
    assert ages == [1, 2, 3, 0, 1]  # read again after refresh (3) frames


def test_stage_process_writes_tracked_signs(tmp_path):
    from twin.calib import Calibration
    from twin.geometry import Camera, Intrinsics, mounting_rotation, transform
    from twin.stage import Context, FrameInput

    cam = Camera(Intrinsics(500.0, 500.0, 320.0, 180.0, 640, 360), transform(mounting_rotation(0, 0, 0), [0, 0, 1.5]))
    stage = Signs()
    out = []
    for i in range(3):
        img = scene_with("limit_50", 44 + 2 * i, (420 + 3 * i, 60), seed=i)
        frame = FrameInput(i, i * 0.1, Calibration(cam), load_image=lambda img=img: img)
        out.append(stage.process(Context(frame, None, {}))["signs"])
    assert all(len(s) == 1 for s in out)
    assert len({s[0]["track_id"] for s in out}) == 1
    s = out[-1][0]
    assert (s["kind"], s["value"], s["unit"], s["text"]) == ("speed_limit", 50.0, "km/h", "50")


def test_eval_signs_reads_layouts(tmp_path):
    from twin.errors import InputError
    from twin.eval.signs import kind_of, match, read_gtsdb, read_gtsrb

    (tmp_path / "gt.txt").write_text("00001.ppm;10;20;29;39;14\n00001.ppm;50;20;69;39;2\n")
    gt = read_gtsdb(tmp_path / "gt.txt")
    assert np.allclose(gt["00001"][0][0], [10, 20, 30, 40]) and gt["00001"][1][1] == 2
    assert (kind_of(14), kind_of(2), kind_of(6), kind_of(22), kind_of(38)) == \
        ("stop", "speed_limit", "end_of_limit", "speed_bump", "other")
    m = match(np.array([[11, 21, 30, 40], [100, 100, 120, 120]], float), gt["00001"], 0.5)
    assert m["pairs"] == [(0, 0)] and m["unmatched"] == [1]
    (tmp_path / "bad.txt").write_text("x;1;2\n")
    with pytest.raises(InputError, match="bad.txt:1"):
        read_gtsdb(tmp_path / "bad.txt")
    (tmp_path / "gt.csv").write_text("Filename;Width;Height;Roi.X1;Roi.Y1;Roi.X2;Roi.Y2;ClassId\na.ppm;30;30;3;3;26;26;1\n")
    rows = read_gtsrb(tmp_path / "gt.csv")
    assert rows[0][0] == "a.ppm" and rows[0][2] == 1 and np.allclose(rows[0][1], [3, 3, 27, 27])


def _eval(*args: str) -> tuple[int, str, str]:
    r = subprocess.run([sys.executable, "-m", "twin", "eval", "signs", *args, "--quiet"], capture_output=True,
                       text=True, timeout=900)
    return r.returncode, r.stdout, r.stderr


def test_eval_signs_refuses_a_folder_without_labels(tmp_path):
    rc, _, err = _eval(str(tmp_path))
    assert rc != 0 and "neither gt.txt" in err and "Traceback" not in err


def test_eval_gtsrb_on_real_crops():
    rc, out, err = _eval(str(data_path("gtsrb")))
    assert rc == 0, err
    m = json.loads(out.strip().splitlines()[-1])
    # measured 2026-12-22: accuracy 0.905, kind accuracy 0.929 (0.619 / 0.857 without reading the text)
    assert m["crops"] >= 42 and m["accuracy"] >= 0.85 and m["kind_accuracy"] >= 0.85


def test_eval_gtsdb_on_real_frames():
    rc, out, err = _eval(str(data_path("gtsdb")))
    assert rc == 0, err
    m = json.loads(out.strip().splitlines()[-1])
    # measured 2026-12-22: recall 0.47, precision 0.91, stop 0.80, speed limits 0.71 with every value right
    # (unread: 0.39, 0.81, 0.53, 0.65 and 0.73)
    assert m["frames"] >= 38 and m["stop_recall"] >= 0.7 and m["precision"] >= 0.85 and m["speed_limit_recall"] >= 0.6
    assert m["speed_limit_value_accuracy"] >= 0.85


def test_ctc_likelihood_sums_the_alignments():
    from twin.stages.sign_ocr import ctc_log_likelihood

    p = np.array([[0.5, 0.3, 0.2], [0.4, 0.4, 0.2]])  # two columns over blank, "a", "b"
    lp = np.log(p)
    got = np.exp(ctc_log_likelihood(lp, [[1], [1, 2], [1, 1]]))
    # "a": a-, -a, aa; "ab": ab; "aa" needs a blank between, three columns
    assert got[0] == pytest.approx(0.3 * 0.4 + 0.5 * 0.4 + 0.3 * 0.4)
    assert got[1] == pytest.approx(0.3 * 0.2)
    assert got[2] == pytest.approx(0.0, abs=1e-12)


def test_a_sure_reading_replaces_the_value_and_none_leaves_it():
    from twin.stages.signs import with_values

    net = Signs().net
    k = len(net.classes)
    i50, i80, stop = (net.classes.index(n) for n in ("limit_50", "limit_80", "stop"))
    p = np.zeros((3, k))
    p[:, i50], p[:, stop], p[:, net.background] = 0.6, 0.2, 0.2
    unit, idx, values = net.limits[0]
    sure = np.zeros(len(values))
    sure[values.index(80)] = 0.99
    readings = np.stack([sure, np.zeros(len(values)), sure])

    def read(rows, vals, u):
        assert u == unit and vals == values
        return readings[rows]

    out = with_values(p, net.limits, np.array([True, True, False]), read, net.shows_number)
    np.testing.assert_allclose(out.sum(axis=1), p.sum(axis=1))
    assert out[0].argmax() == i80 and out[0, idx].sum() > p[0, idx].sum()  # a number: a speed limit, more surely
    assert out[1, i50] > 0 and out[1, idx].sum() < 0.5 * p[1, idx].sum()  # no number: less likely a speed limit
    assert out[1, i80] == 0
    np.testing.assert_allclose(out[2], p[2])  # not read


def test_text_evidence_weighs_the_classes_that_show_the_text():
    from twin.stages.signs import text_evidence

    p = np.array([[0.2, 0.3, 0.5], [0.2, 0.3, 0.5]])
    shows = np.array([1.0, 0.0, 0.0])
    out = text_evidence(p, np.array([1.0, 0.0]), shows, (0.1, 0.02))
    np.testing.assert_allclose(out.sum(axis=1), 1.0)
    assert out[0, 0] == pytest.approx(0.2 / (0.2 + 0.02 * 0.8))  # read: it shows the text
    assert out[1, 0] == pytest.approx(0.02 / (0.02 + 0.8))  # not read: likely not


def test_stop_is_read_on_a_stop_sign_and_on_no_other():
    from twin.stages.sign_ocr import TextReader

    box = np.array([[300, 80, 356, 136]], float)
    reader = TextReader()
    stop = reader.read(scene_with("stop", 56, (300, 80), seed=2), box, ("STOP",), "octagon")[0, 0]
    other = reader.read(scene_with("no_entry", 56, (300, 80), seed=2), box, ("STOP",), "octagon")[0, 0]
    assert stop > 0.5 and other < 0.05


@pytest.mark.parametrize("name,value,plate", [("limit_80", 80, False), ("limit_120", 120, False),
                                              ("us_limit_45", 45, True)])
def test_the_number_of_a_drawn_sign_is_read(name, value, plate):
    from twin.stages.sign_ocr import TextReader

    net = Signs().net
    values = next(v for u, _, v in net.limits if u == ("mph" if plate else "km/h"))
    img = scene_with(name, 56, (300, 80), seed=2)
    box = np.array([[300, 80, 356, 136]], float)
    q = TextReader().read(img, box, tuple(map(str, values)), "plate" if plate else "ring")[0]
    assert values[int(q.argmax())] == value and q.max() > 0.5
    q = TextReader().read(scene_with("stop", 56, (300, 80), seed=2), box, tuple(map(str, values)))[0]
    assert q.sum() < 0.1  # a sign without a number


def test_a_number_is_read_once_per_look(monkeypatch):
    stage = Signs()
    calls = []
    real = stage.reader.read

    def counted(img, boxes, texts, where="ring"):
        if where == "ring":
            calls.append(len(boxes))
        return real(img, boxes, texts, where)

    monkeypatch.setattr(stage.reader, "read", counted)
    img = scene_with("limit_60", 48, (400, 60), seed=3)
    *_, looks = stage.find(img)
    assert len(calls) == 1 and looks.read.all()  # every look marked read
    for _ in range(3):  # the look is taken over: its reading too
        boxes, probs, _, looks = stage.find(img, known=looks)
    assert len(calls) == 1
    best, _, _ = stage.net.decide(probs[:1])
    assert stage.net.classes[int(best[0])] == "limit_60"
    *_, looks = stage.find(img, known=looks)  # classified afresh after refresh frames: read again
    assert len(calls) == 2


def test_the_signs_stage_refuses_a_missing_text_model(tmp_path):
    from twin.errors import InputError
    from twin.stages.signs import SignsConfig

    with pytest.raises(InputError, match="signs: model not found"):
        Signs(SignsConfig(ocr_model=str(tmp_path / "none.onnx")))
    assert Signs(SignsConfig(ocr=False)).reader is None


def test_the_text_model_is_the_wheels_and_checked(tmp_path):
    import hashlib
    import importlib.util as iu

    from twin.stages.sign_ocr import DEFAULT_MODEL, TextReader

    spec = iu.spec_from_file_location("export_ocr", DEFAULT_MODEL.parent / "export_ocr.py")
    export = iu.module_from_spec(spec)
    spec.loader.exec_module(export)
    prov = json.loads(DEFAULT_MODEL.with_suffix(".json").read_text())
    assert prov["onnx_sha256"] == export.PINNED_SHA256 == hashlib.sha256(DEFAULT_MODEL.read_bytes()).hexdigest()
    assert prov["license"]["package"] == "Apache-2.0" and prov["source"]["package"] == "rapidocr-onnxruntime"
    bad = tmp_path / DEFAULT_MODEL.name
    bad.write_bytes(DEFAULT_MODEL.read_bytes()[:1000])
    bad.with_suffix(".json").write_text(DEFAULT_MODEL.with_suffix(".json").read_text())
    with pytest.raises(ValueError, match="sha256 mismatch"):
        TextReader(bad)


def test_paint_low_inside_a_vehicle_is_no_sign():
    stage = Signs()
    img = scene_with("limit_50", 40, (400, 100), seed=3)
    assert len(stage.find(img)[0]) == 1
    # the sign in the lower part of a (truck's) box: its panel, not a road sign
    truck = np.array([[360.0, 40.0, 480.0, 160.0]])
    assert len(Signs().find(img, vehicles=truck)[0]) == 0
    # a sign standing in front of a tall vehicle, in the top third of its box, stays
    bus = np.array([[360.0, 90.0, 480.0, 330.0]])
    assert len(Signs().find(img, vehicles=bus)[0]) == 1


def test_stop_unread_outweighs_the_detectors_stop_sign():
    # the detector takes round red things for stop signs: where no STOP is read, it is none
    img = scene_with("stop", 56, (300, 80), seed=2)
    blob = img.copy()
    cv2.circle(blob, (328, 108), 27, (40, 40, 200), -1)  # the same place, red, no word
    box = np.array([[300.0, 80.0, 356.0, 136.0]])
    for image, is_stop in ((blob, False), (img, True)):
        stage = Signs()
        _, probs, _, _ = stage.find(image, extra=box, extra_score=np.array([0.6]))
        kinds = [stage.net.kinds[stage.net.classes[int(b)]]["kind"] for b in stage.net.decide(probs)[0]]
        assert ("stop" in kinds) == is_stop, kinds
