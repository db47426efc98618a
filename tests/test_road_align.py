"""Direct road alignment (stages.road_align): the drive's length from the road's pixels."""

import math

import cv2
import numpy as np
import pytest

from twin.flowfield import EgoMotion
from twin.geometry import Camera, Intrinsics
from twin.stages.ego import road_down
from twin.stages.road_align import RoadView, highpass, road_distance

DT = 0.1
RES = 0.02  # m per texture pixel


def _texture(seed: int) -> np.ndarray:
    """A road's faint texture over x 0..80 m, y -10..10 m (row = x / RES, column = (y + 10) / RES):
    blurred noise, like worn asphalt, plus a few dark shadow bars across the road."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.normal(0, 1, (4000, 1000)).astype(np.float32), (0, 0), 2.0) * 40 + 120
    for x in rng.uniform(5, 75, 12):
        r = int(x / RES)
        tex[r:r + 15] -= 40
    return tex


def _render(tex: np.ndarray, camera: Camera, ego_x: float, ss: int = 4) -> np.ndarray:
    """The camera's grey image of the textured road with the ego at world x ``ego_x``,
    rendered ``ss`` times finer and shrunk (a lens integrates: no aliasing of the far road).
    Pixel centres at integer coordinates, as OpenCV's camera model has them."""
    k = camera.intrinsics
    uu, vv = np.meshgrid((np.arange(k.width * ss) + 0.5) / ss - 0.5, (np.arange(k.height * ss) + 0.5) / ss - 0.5)
    g, hit = camera.pixel_to_ground(np.column_stack((uu.ravel(), vv.ravel())))
    mx = ((g[:, 1] + 10) / RES).reshape(uu.shape).astype(np.float32)
    my = ((g[:, 0] + ego_x) / RES).reshape(uu.shape).astype(np.float32)
    mx[~hit.reshape(uu.shape)] = my[~hit.reshape(uu.shape)] = -1
    img = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderValue=200)
    img = cv2.resize(img, (k.width, k.height), interpolation=cv2.INTER_AREA)
    return np.clip(img, 0, 255).astype(np.uint8)


def _align(camera: Camera, prev: np.ndarray, cur: np.ndarray):
    """Direct road alignment of two frames driven straight ahead, searched over 0-4 m."""
    view = RoadView.of(camera, 6.0, 30.0, 4.0)

    def move(d: float) -> np.ndarray:
        return EgoMotion.from_ego(camera, DT, d / DT, 0.0).t

    return road_distance(view.undistort(prev), view.undistort(cur), view, view.mask, np.eye(3), move,
                         road_down(camera), camera.height, 0.0, 4.0)


@pytest.fixture(scope="module")
def camera() -> Camera:
    return Camera.mounted(Intrinsics(700.0, 700.0, 320.0, 240.0, 640, 480), height=1.5, pitch=0.03)


@pytest.mark.parametrize("drive", [0.6, 1.47, 2.9])
def test_road_distance_finds_the_drive(camera: Camera, drive: float) -> None:
    tex = _texture(3)
    prev, cur = _render(tex, camera, 0.0), _render(tex, camera, drive)
    al = _align(camera, prev, cur)
    assert al is not None and not al.at_edge
    assert al.distance == pytest.approx(drive, abs=0.03)
    assert al.score > 0.5 and al.sigma < 0.05
    assert al.candidates[0][0] == pytest.approx(drive, abs=0.05)  # the whole road's most prominent peak
    assert all(p > 0 for _, p in al.candidates) and len(al.candidates) <= 3


def test_what_moves_with_the_camera_does_not_pull_to_standstill(camera: Camera) -> None:
    """A strong pattern fixed in the image (the bonnet, a reflection on the windscreen) is
    left out: the road's own drive is found."""
    tex = _texture(5)
    prev, cur = _render(tex, camera, 0.0), _render(tex, camera, 1.8)
    glare = np.zeros_like(prev, np.int16)
    glare[380:480:12] = 90  # bright fixed stripes over the near road
    prev, cur = (np.clip(x + glare, 0, 255).astype(np.uint8) for x in (prev, cur))
    al = _align(camera, prev, cur)
    assert al is not None
    assert al.distance == pytest.approx(1.8, abs=0.05)


def test_a_blank_road_gives_nothing_to_trust(camera: Camera) -> None:
    blank = np.full((480, 640), 128, np.uint8)
    view = RoadView.of(camera, 6.0, 30.0, 4.0)
    al = road_distance(view.undistort(blank), view.undistort(blank), view, view.mask, np.eye(3),
                       lambda d: np.array([0.0, 0.0, d]), road_down(camera), camera.height, 0.0, 3.0)
    assert al is None or al.score < 0.2


def test_road_view_undistorts_onto_the_road(camera: Camera) -> None:
    """The view's road mask lies between the near and far limits: below the horizon, above
    the row of the near limit."""
    view = RoadView.of(camera, 6.0, 30.0, 4.0)
    rows = np.flatnonzero(view.mask.any(axis=1))
    horizon = camera.horizon_v() * view.scale
    near_row = (camera.project_ego(np.array([[6.0, 0.0, 0.0]]))[0][0, 1]) * view.scale
    assert rows[0] > horizon and rows[-1] <= math.ceil(near_row) + 1
    assert highpass(np.full((10, 10), 50, np.float32)).max() == pytest.approx(0.0, abs=1e-4)


def test_halves_that_disagree_make_the_alignment_uncertain(camera: Camera) -> None:
    """Each half of the road is searched on its own: where the left half moved 0.5 m and the
    right half 2.0 m (something sliding along beside the road, a dash matched to a gap),
    the uncertainty says so instead of trusting the combined peak."""
    tex = _texture(7)
    prev = _render(tex, camera, 0.0)
    cur = _render(tex, camera, 2.0)
    cur[:, :320] = _render(tex, camera, 0.5)[:, :320]
    al = _align(camera, prev, cur)
    assert al is not None
    assert al.sigma == pytest.approx(0.75, abs=0.1)
