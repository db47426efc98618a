import numpy as np
import pytest

from twin.geometry import Camera, Intrinsics
from twin.lifting import lift_ground, lift_mounted, near_depth_from_height
from twin.vocab import SIZE_PRIORS

K = Intrinsics(fx=721.0, fy=707.0, cx=611.5, cy=178.25, width=1242, height=375)


def box_of(cam: Camera, centre_xy, size, yaw=0.0):
    """2D box of a road-aligned 3D box standing on the ground (projected corners)."""
    l, w, h = size
    c, s = np.cos(yaw), np.sin(yaw)
    corners = []
    for dx in (-l / 2, l / 2):
        for dy in (-w / 2, w / 2):
            for z in (0.0, h):
                corners.append([centre_xy[0] + c * dx - s * dy, centre_xy[1] + s * dx + c * dy, z])
    uv, front = cam.project_ego(np.array(corners))
    assert front.all()
    return np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])


@pytest.mark.parametrize("pitch", [0.0, 0.02])
@pytest.mark.parametrize("xy", [(8.0, 0.0), (15.0, 3.5), (25.0, -3.5), (40.0, 0.5), (12.0, -7.0)])
def test_lift_recovers_centre_of_projected_box(pitch, xy):
    cam = Camera.mounted(K, 1.65, pitch=pitch)
    size = SIZE_PRIORS["car"]
    box = box_of(cam, xy, size)
    res = lift_ground(cam, box[None], np.array([size]), np.array([False]))
    centre = res["center"][0]
    rng = np.hypot(*xy)
    # exact size prior and flat ground: the fit is close to exact
    assert np.hypot(centre[0] - xy[0], centre[1] - xy[1]) < 0.02 * rng + 0.05
    assert centre[2] == pytest.approx(size[2] / 2, rel=0.05)
    assert res["confidence"][0] > 0.3


@pytest.mark.parametrize("pitch_error", [0.0, 0.01])
def test_far_objects_lean_on_the_height_cue(pitch_error):
    truth = Camera.mounted(K, 1.65, pitch=pitch_error)  # the road tilts against the calibration
    cam = Camera.mounted(K, 1.65)
    size = SIZE_PRIORS["car"]
    box = box_of(truth, (90.0, 0.0), size)
    res = lift_ground(cam, box[None], np.array([size]), np.array([False]))
    assert res["center"][0][0] == pytest.approx(90.0, rel=0.1)
    assert res["confidence"][0] < 0.7


def test_truncated_side_uses_the_visible_edge():
    cam = Camera.mounted(K, 1.65)
    size = SIZE_PRIORS["car"]
    box = box_of(cam, (6.0, -4.0), size)
    assert box[2] > K.width  # the car leaves the image on the right
    box[2] = K.width - 1.0
    res = lift_ground(cam, box[None], np.array([size]), np.array([True]))
    assert np.hypot(res["center"][0][0] - 6.0, res["center"][0][1] + 4.0) < 0.4
    full = lift_ground(cam, box_of(cam, (6.0, 0.0), size)[None], np.array([size]), np.array([False]))
    assert res["confidence"][0] < full["confidence"][0]


def test_near_depth_from_height_inverts_projection():
    cam = Camera.mounted(K, 1.65)
    for size in (SIZE_PRIORS["car"], SIZE_PRIORS["bus"]):
        box = box_of(cam, (20.0, 0.0), size)
        z = near_depth_from_height(np.array([box[3] - box[1]]), np.array([size]), K.fy, 1.65)
        assert z[0] == pytest.approx(20.0 - size[0] / 2, rel=0.01)


def test_mounted_lights_and_signs():
    cam = Camera.mounted(K, 1.65)
    light = np.array([[30.0, 2.0, 5.0]])
    uv, _ = cam.project_ego(light)
    half = K.fy * 0.5 / 30.0  # a 1 m housing
    box = np.array([[uv[0, 0] - 6, uv[0, 1] - half, uv[0, 0] + 6, uv[0, 1] + half]])
    pos, conf_light = lift_mounted(cam, box, 5.0, 1.0)
    np.testing.assert_allclose(pos[0], light[0], atol=0.05)
    # mounted at the camera height: the plane is useless, the size cue takes over
    level = np.array([[25.0, -3.0, 1.65]])
    uv, _ = cam.project_ego(level)
    h = K.fy * 0.75 / 25.0
    box = np.array([[uv[0, 0] - 5, uv[0, 1] - h / 2, uv[0, 0] + 5, uv[0, 1] + h / 2]])
    pos, conf = lift_mounted(cam, box, 1.65, 0.75)
    assert pos[0][0] == pytest.approx(25.0, rel=0.05) and conf[0] < conf_light[0]
    # a wrong mounting height moves a high light less than a sign near the camera's height
    pos, _ = lift_mounted(cam, box, 2.15, 0.75)  # the plate is at 1.65 m, 0.5 m off
    assert pos[0][0] == pytest.approx(25.0, rel=0.15)


def test_empty_inputs():
    cam = Camera.mounted(K, 1.65)
    assert lift_ground(cam, np.zeros((0, 4)), np.zeros((0, 3)), np.zeros(0, bool))["center"].shape == (0, 3)
    assert lift_mounted(cam, np.zeros((0, 4)), 5.0, 1.0)[0].shape == (0, 3)


def test_the_lift_stage_puts_objects_on_the_measured_road_plane():
    """Where the ego stage measured the road plane (product ``ground``), lifting uses it:
    a car on a road that tilts 0.03 rad against the calibration is placed where it is;
    with the calibrated plane alone its bottom-edge cue is metres off."""
    from twin.calib import Calibration
    from twin.products import GroundPlane
    from twin.stage import Context, FrameInput
    from twin.stages.ego import road_down
    from twin.stages.lift import Lift

    calibrated = Camera.mounted(K, 1.65)
    real = Camera.mounted(K, 1.65, pitch=0.03)  # the camera as the road ahead really sees it
    box = box_of(real, (15.0, 0.0), SIZE_PRIORS["car"])
    objects = [{"box": dict(zip(("x1", "y1", "x2", "y2"), map(float, box))), "cls": "car", "score": 0.9}]
    frame = FrameInput(0, 0.0, Calibration(calibrated))
    plane = GroundPlane.from_normal(calibrated, road_down(real), "mono")

    def lifted_x(products):
        out = Lift().process(Context(frame, None, {"objects": [dict(o) for o in objects]}, products))
        return out["objects"][0]["center"][0]

    on_plane, calibrated_only = abs(lifted_x({"ground": plane}) - 15.0), abs(lifted_x({}) - 15.0)
    assert on_plane < 0.3 and calibrated_only > 3 * on_plane


def test_a_surely_measured_plane_outweighs_the_height_prior():
    """A person 7 % shorter than the prior, 30 m ahead, is lifted about 7 % too far on the
    calibrated plane (15 mrad: the height prior wins); on a plane measured to 0.5 mrad
    the bottom edge (its error now the road's 5 mrad scatter under objects) weighs as
    much as the prior, and the error halves."""
    from twin.calib import Calibration
    from twin.lifting import plane_pitch_sigma
    from twin.products import GroundPlane
    from twin.stage import Context, FrameInput
    from twin.stages.ego import road_down
    from twin.stages.lift import Lift

    assert plane_pitch_sigma(None, 0.015, 0.005) == 0.015
    assert plane_pitch_sigma(0.0005, 0.015, 0.005) == pytest.approx(np.hypot(0.0005, 0.005))
    assert plane_pitch_sigma(0.05, 0.015, 0.005) == 0.015  # never less sure than the calibration
    cam = Camera.mounted(K, 1.65)
    size = np.array(SIZE_PRIORS["person"]) * [1, 1, 0.93]
    box = box_of(cam, (30.0, 1.0), size)
    objects = [{"box": dict(zip(("x1", "y1", "x2", "y2"), map(float, box))), "cls": "person", "score": 0.9}]
    frame = FrameInput(0, 0.0, Calibration(cam))

    def error(sigma):
        plane = GroundPlane.from_normal(cam, road_down(cam), "mono", pitch_sigma=sigma)
        out = Lift().process(Context(frame, None, {"objects": [dict(o) for o in objects]}, {"ground": plane}))
        return out["objects"][0]["center"][0] / 30.0 - 1

    sure, unsure = error(0.0005), error(None)
    assert unsure > 0.05 and 0 < sure < 0.6 * unsure


def test_vehicles_share_the_road_pitch_of_the_frame():
    """The road tilts 1 deg against the calibration: alone, a car's bottom edge puts it
    too near; three other cars whose heights disagree with their bottom edges by the same
    pitch move it back, and a person (not on the road's plane) keeps the calibrated plane."""
    truth = Camera.mounted(K, 1.65, pitch=0.0175)
    cam = Camera.mounted(K, 1.65)
    size = SIZE_PRIORS["car"]
    xys = [(12.0, 0.5), (18.0, -3.5), (25.0, 3.0), (32.0, -1.0)]
    boxes = np.array([box_of(truth, xy, size) for xy in xys])
    sizes = np.tile(size, (4, 1))
    flat = lift_ground(cam, boxes, sizes, np.zeros(4, bool))
    shared = lift_ground(cam, boxes, sizes, np.zeros(4, bool), on_road=np.ones(4, bool))
    alone = lift_ground(cam, boxes[:1], sizes[:1], np.zeros(1, bool), on_road=np.ones(1, bool))
    err = lambda res: abs(res["center"][0][0] - xys[0][0]) / xys[0][0]  # noqa: E731
    assert err(shared) < 0.5 * err(flat)
    assert alone["center"][0] == pytest.approx(flat["center"][0])  # no other object: the calibrated plane
    person = lift_ground(cam, boxes, sizes, np.zeros(4, bool), on_road=np.array([False, True, True, True]))
    assert person["center"][0] == pytest.approx(flat["center"][0])


def test_the_lift_stage_pools_the_pitch_on_stills_only():
    """On unrelated stills the stage lifts vehicles with the pitch the frame's vehicles agree
    on; in a video it keeps the plane (measured or calibrated) that holds from frame to frame."""
    from twin.calib import Calibration
    from twin.stage import Context, FrameInput
    from twin.stages.lift import Lift

    truth = Camera.mounted(K, 1.65, pitch=0.0175)
    cam = Camera.mounted(K, 1.65)
    size = SIZE_PRIORS["car"]
    xys = [(12.0, 0.5), (18.0, -3.5), (25.0, 3.0), (32.0, -1.0)]
    objects = [{"box": dict(zip(("x1", "y1", "x2", "y2"), map(float, box_of(truth, xy, size)))), "cls": "car",
                "score": 0.9} for xy in xys]

    def nearest_x(still: bool) -> float:
        frame = FrameInput(0, 0.0, Calibration(cam), still=still)
        out = Lift().process(Context(frame, None, {"objects": [dict(o) for o in objects]}, {}))
        return out["objects"][0]["center"][0]

    assert abs(nearest_x(True) - 12.0) < 0.5 * abs(nearest_x(False) - 12.0)
