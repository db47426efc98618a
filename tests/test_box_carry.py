import cv2
import numpy as np
import pytest

from twin.objects import Objects
from twin.stages.box_carry import carry, carry_box, continues, follow


def textured(seed: int = 0, size: tuple[int, int] = (240, 320)) -> np.ndarray:
    """Smooth random texture: corners everywhere, Lucas-Kanade can follow it."""
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur((rng.random(size) * 255).astype(np.uint8), (5, 5), 1.5)


def scene(shift: tuple[float, float], scale: float = 1.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A flat background and a textured object of box (100, 80, 180, 140) moved by ``shift``
    and scaled by ``scale`` about its centre: the image and the object's true box."""
    img = np.full((240, 320), 90, np.uint8)
    obj = textured(seed, (60, 80))
    w, h = round(80 * scale), round(60 * scale)
    cx, cy = 140 + shift[0], 110 + shift[1]
    x0, y0 = round(cx - w / 2), round(cy - h / 2)
    img[y0:y0 + h, x0:x0 + w] = cv2.resize(obj, (w, h), interpolation=cv2.INTER_LINEAR)
    return img, np.array([x0, y0, x0 + w, y0 + h], np.float64)


@pytest.mark.parametrize("shift,scale", [((6, 3), 1.0), ((-12, 0), 1.0), ((4, 2), 1.1), ((0, 0), 0.92)])
def test_carry_box_follows_the_object_it_holds(shift, scale):
    prev, box = scene((0, 0))
    cur, true = scene(shift, scale)
    got = carry_box(prev, cur, box)
    assert got is not None
    assert np.abs(got - true).max() < 2.0


def test_carry_box_refuses_a_box_with_nothing_to_follow():
    flat = np.full((240, 320), 90, np.uint8)
    assert carry_box(flat, flat, np.array([100, 80, 180, 140.0])) is None
    prev, box = scene((0, 0))
    other = textured(7)  # the object is gone: nothing comes back to where it started
    assert carry_box(prev, other, box) is None


def test_follow_pairs_boxes_by_overlap_and_kind():
    prev = np.array([[0, 0, 10, 10], [20, 0, 30, 10.0]])
    cur = np.array([[21, 0, 31, 10], [1, 0, 11, 10], [100, 0, 110, 10.0]])
    assert follow(prev, ["car", "person"], cur, ["person", "truck", "car"]).tolist() == [1, 0, -1]
    assert follow(prev, ["car", "person"], cur[:1], ["car"]).tolist() == [-1]  # a person is no car


def dets(*boxes, cls="car") -> Objects:
    return Objects.create(np.array(boxes, np.float64).reshape(-1, 4), [0.8] * len(boxes), [cls] * len(boxes))


def test_a_missed_object_is_carried_after_two_finds_for_at_most_three_frames():
    frames = [scene((2 * k, 0)) for k in range(8)]
    memory = None
    carried = []
    for k, (img, box) in enumerate(frames):
        prev = frames[k - 1][0] if k else None
        det = dets(box) if k < 2 else dets()  # found twice, then missed
        out, memory = carry(prev, img, det, memory, frames=3, after=2, decay=0.9)
        carried.append(out.column("carried", 0))
        if k in (2, 3, 4):
            assert np.abs(out.xyxy[0] - box).max() < 2.0  # it follows the object
            assert out.score[0] == pytest.approx(0.8 * 0.9 ** (k - 1))
    assert carried == [[0], [0], [1], [2], [3], [], [], []]


def test_no_carry_after_one_find_onto_a_found_box_or_out_of_the_image():
    (a, box_a), (b, box_b) = scene((0, 0)), scene((4, 0))
    _, memory = carry(None, a, dets(box_a), None)
    out, _ = carry(a, b, dets(), memory)
    assert len(out) == 0  # found once: maybe a false box, not carried
    _, memory = carry(a, b, dets(box_b), memory)  # found twice
    c, box_c = scene((8, 0))
    out, _ = carry(b, c, dets(box_c + [3, 0, 3, 0]), memory)  # found again, box a little off
    assert len(out) == 1 and out.column("carried", 0) == [0]
    memory = {"xyxy": [[-60, 80, 20, 140]], "cls": ["car"], "score": [0.8], "hits": [5], "carried": [0]}
    out, _ = carry(b, c, dets(), memory)
    assert len(out) == 0  # most of it outside the image


def test_lights_and_signs_are_not_carried():
    (a, box_a), (b, _) = scene((0, 0)), scene((4, 0))
    memory = None
    for _ in range(2):
        _, memory = carry(a, a, dets(box_a, cls="traffic_light"), memory)
    out, memory = carry(a, b, dets(), memory)
    assert len(out) == 0 and memory["xyxy"] == []


def test_continues_marks_boxes_that_follow_the_last_frame():
    memory = {"xyxy": [[0, 0, 10, 10]], "cls": ["car"], "score": [0.8], "hits": [1], "carried": [0]}
    det = dets([1, 0, 11, 10], [50, 0, 60, 10])
    assert continues(det, memory).tolist() == [True, False]
    assert continues(det, None) is None


def test_detect_every_second_frame_carries_the_frames_between(tmp_path):
    """detect.every=2: the networks see frames 0, 2, 4; frames 1, 3 hold the last frame's road
    objects, carried; the frames the networks see are as without the option."""
    import json

    from twin.cli import build_stages
    from twin.runner import Runner
    from twin.sources import open_source
    from twin.synth import synthesize

    data = synthesize(tmp_path / "synth", frames=5, seed=1, preset="small", progress=False)

    def run(name: str, *options: str) -> list[dict]:
        Runner(open_source(data / "left", data / "calib.yaml"), tmp_path / name,
               build_stages("detect", list(options))).run(progress=False)
        return [json.loads(p.read_text()) for p in sorted((tmp_path / name / "frames").glob("*.json"))]

    every, base = run("every", "detect.every=2"), run("base")
    for i in (1, 3):
        objs = every[i]["objects"]
        assert objs and all(o.get("carried", 0) >= 1 for o in objs)
        assert len(objs) <= len(every[i - 1]["objects"])
    assert all(o.get("carried", 0) == 0 for o in every[0]["objects"])
    assert [o["cls"] for o in every[0]["objects"]] == [o["cls"] for o in base[0]["objects"]]
