import math

import cv2
import numpy as np
import pytest

from twin.geometry import Camera
from twin.flowfield import EgoMotion, ground_flow, sample_flow, sampson_distance, static_flow
from twin.stages.box_flow import box_motion, box_tracks, cuboid_depth, fit_displacement
from twin.stages.flow import (FlowConfig, FlowEngine, analyse, compute_flow, draw_clusters, ego_flow_dbscan,
                              fit_fundamental, flow_to_color)

from .golden import assert_golden


def texture(h=240, w=400, seed=0):
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.integers(0, 255, (h // 4, w // 4), dtype=np.uint8), (w, h), interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(img, (3, 3), 0)


@pytest.mark.parametrize("method", ["dis", "farneback"])
def test_flow_of_a_known_shift(method):
    prev = texture()
    M = np.float32([[1, 0, 3.0], [0, 1, -2.0]])  # the current frame is the previous moved right 3, up 2
    cur = cv2.warpAffine(prev, M, (prev.shape[1], prev.shape[0]), borderMode=cv2.BORDER_REFLECT)
    f = compute_flow(prev, cur, method, scale=0.5)
    inner = f[40:-40, 40:-40].reshape(-1, 2)
    np.testing.assert_allclose(np.median(inner, axis=0), [3.0, -2.0], atol=0.25)


def test_flow_of_a_known_homography(asym_intrinsics):
    k = asym_intrinsics
    prev = texture(k.height, k.width, 3)
    H = np.array([[1.02, 0.01, -4.0], [0.005, 1.02, 2.0], [0.0, 0.0, 1.0]])  # prev pixel -> current pixel
    cur = cv2.warpPerspective(prev, H, (k.width, k.height), borderMode=cv2.BORDER_REFLECT)
    f = compute_flow(prev, cur, "dis", scale=0.5, dis_preset="medium")
    vv, uu = np.mgrid[60:300:20, 60:580:20]
    uv = np.column_stack((uu.ravel(), vv.ravel())).astype(float)
    back = np.column_stack((uv, np.ones(len(uv)))) @ np.linalg.inv(H).T
    expected = uv - back[:, :2] / back[:, 2:]
    err = np.linalg.norm(f[vv.ravel(), uu.ravel()] - expected, axis=1)
    assert np.median(err) < 0.3


def test_sample_flow_scales_to_full_resolution():
    f = np.zeros((50, 80, 2), np.float32)
    f[..., 0] = 1.5
    np.testing.assert_allclose(sample_flow(f, np.array([[10.0, 20.0], [150.0, 90.0]]), 0.5), [[1.5, 0.0]] * 2)


def test_dbscan_ego_flow_picks_the_background():
    rng = np.random.default_rng(0)
    uv = np.column_stack((rng.uniform(0, 640, 600), rng.uniform(0, 360, 600)))
    vec = np.tile([2.0, 0.5], (600, 1)) + rng.normal(0, 0.1, (600, 2))
    mover = (uv[:, 0] > 500) & (uv[:, 1] > 250)  # a patch moving differently
    vec[mover] = [-6.0, 1.0]
    vec[:20] = rng.normal(0, 0.05, (20, 2))  # below ε: not clustered
    ego = ego_flow_dbscan(uv, vec, 640, 360, min_flow=0.3)
    np.testing.assert_allclose(ego.mean, [2.0, 0.5], atol=0.05)
    assert not ego.inliers[mover].any()
    assert (ego.labels[:20] == -2).all()


def test_box_tracks_follow_the_box_content():
    prev = texture(240, 400, 5)
    M = np.float32([[1, 0, 2.5], [0, 1, -1.5]])  # everything moved right 2.5, up 1.5
    cur = cv2.warpAffine(prev, M, (400, 240), borderMode=cv2.BORDER_REFLECT)
    dense = np.zeros((120, 200, 2), np.float32)  # a poor guess: no motion at all (half resolution)
    (uv, vec), (uv2, _) = box_tracks(cur, prev, [[100, 60, 220, 160], [390, 0, 399, 5]], dense, 0.5)
    assert len(uv) >= 15 and len(uv2) == 0
    assert (uv[:, 0] >= 112).all() and (uv[:, 0] <= 209).all()  # inside the shrunk box
    np.testing.assert_allclose(np.median(vec, axis=0), [2.5, -1.5], atol=0.05)


def test_common_flow_error_enters_the_displacement_covariance(asym_intrinsics):
    """The covariance term for a flow error common to the box is that of the fit's own
    response to shifting every flow vector alike."""
    cam = camera(asym_intrinsics)
    m = EgoMotion.from_ego(cam, 0.1, 10.0, 0.0)
    center, size = [20.0, 2.0, 0.75], [3.9, 1.6, 1.5]
    corners = np.array([[x, y, z] for x in (18.05, 21.95) for y in (1.2, 2.8) for z in (0.0, 1.5)])
    c, _ = cam.project_ego(corners)
    vv, uu = np.mgrid[c[:, 1].min() + 4:c[:, 1].max() - 4:3.0, c[:, 0].min() + 4:c[:, 0].max() - 4:3.0]
    uv = np.column_stack((uu.ravel(), vv.ravel()))
    z = cuboid_depth(cam, uv, center, size)
    uv, z = uv[np.isfinite(z)], z[np.isfinite(z)]
    flow = static_flow(cam, m, uv, z)
    D0, C0, _ = fit_displacement(uv, flow, cam, m, z, sigma_min=0.1)
    _, C1, _ = fit_displacement(uv, flow, cam, m, z, sigma_min=0.1, bias_px=0.5)
    np.testing.assert_allclose(D0, [0.0, 0.0], atol=1e-6)
    dC = C1 - C0
    Du, _, _ = fit_displacement(uv, flow + [0.5, 0.0], cam, m, z, sigma_min=0.1)
    Dv, _, _ = fit_displacement(uv, flow + [0.0, 0.5], cam, m, z, sigma_min=0.1)
    np.testing.assert_allclose(np.outer(Du, Du) + np.outer(Dv, Dv), dC, rtol=0.05, atol=1e-6)


def car_ahead(cam):
    """Ego at 10 m/s over 0.1 s and a car-sized box 15 m ahead: its motion, centre, size and 2D box."""
    m = EgoMotion.from_ego(cam, 0.1, 10.0, 0.0)
    center, size = [15.0, 0.0, 0.75], [3.9, 1.6, 1.5]
    corners = np.array([[x, y, z] for x in (13.05, 16.95) for y in (-0.8, 0.8) for z in (0.0, 1.5)])
    uv, _ = cam.project_ego(corners)
    return m, center, size, [uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()]


def test_box_motion_uses_corner_tracks_when_there_are_enough(asym_intrinsics):
    cam = camera(asym_intrinsics)
    k = cam.intrinsics
    m, center, size, box = car_ahead(cam)
    wrong = np.zeros((k.height, k.width, 2), np.float32)  # dense flow that saw nothing move
    rng = np.random.default_rng(0)
    uv = np.column_stack((rng.uniform(box[0] + 5, box[2] - 5, 30), rng.uniform(box[1] + 5, box[3] - 5, 30)))
    tracks = (uv, static_flow(cam, m, uv, cuboid_depth(cam, uv, center, size)))
    cub = (center, size, 0.0)
    with_tracks = box_motion(wrong, 1.0, box, cam, np.zeros(2), None, m, None, cub, tracks=tracks)
    dense = box_motion(wrong, 1.0, box, cam, np.zeros(2), None, m, None, cub, tracks=(uv[:5], tracks[1][:5]))
    np.testing.assert_allclose(with_tracks.displacement, [0.0, 0.0], atol=0.05)  # at rest
    assert dense.displacement[0] > 0.8  # too few tracks: the dense flow, which says it drives with the ego
    assert with_tracks.n <= 30 < dense.n  # the tracks (less the ones on the road plane), not the grid


def test_sampson_distance_matches_kornia():
    torch = pytest.importorskip("torch")
    epi = pytest.importorskip("kornia.geometry.epipolar")
    rng = np.random.default_rng(1)
    F = rng.normal(size=(3, 3))
    a, b = rng.uniform(0, 500, (30, 2)), rng.uniform(0, 500, (30, 2))
    ref = epi.sampson_epipolar_distance(torch.tensor(a)[None], torch.tensor(b)[None], torch.tensor(F)[None]).numpy()[0]
    np.testing.assert_allclose(sampson_distance(a, b, F), ref, rtol=1e-6)


def camera(k):
    return Camera.mounted(k, 1.6, pitch=0.03)


def test_static_flow_and_ego_motion_agree_with_projection(asym_intrinsics):
    cam = camera(asym_intrinsics)
    m = EgoMotion.from_ego(cam, 0.1, 12.0, 0.2)
    # a world point seen now and one frame ago, the ego having driven the arc
    p_cur = np.array([[15.0, -2.0, 0.4]])
    dpsi = 0.02
    chord = np.array([math.cos(dpsi / 2), math.sin(dpsi / 2), 0.0]) * 1.2
    c, s = math.cos(dpsi), math.sin(dpsi)
    p_prev = p_cur @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]).T + chord
    uv1, _ = cam.project_ego(p_cur)
    uv0, _ = cam.project_ego(p_prev)
    z = cam.ego_to_cam(p_cur)[0, 2]
    np.testing.assert_allclose(static_flow(cam, m, uv1, z), uv1 - uv0, atol=1e-6)


def test_fundamental_matrix_of_a_static_scene_and_a_mover(asym_intrinsics):
    cam = camera(asym_intrinsics)
    m = EgoMotion.from_ego(cam, 0.1, 10.0, 0.05)
    rng = np.random.default_rng(2)
    uv = np.column_stack((rng.uniform(0, 640, 400), rng.uniform(0, 360, 400)))
    z = rng.uniform(5, 60, 400)
    flow = static_flow(cam, m, uv, z)
    F, inl = fit_fundamental(uv - flow, uv)
    assert F is not None and inl.mean() > 0.9
    assert np.median(sampson_distance(uv - flow, uv, F)) < 0.05
    crossing = flow + [4.0, 0.0]  # a car crossing: off the epipolar lines
    assert np.median(sampson_distance(uv - crossing, uv, F)) > 1.0


def test_ground_flow_marks_road_pixels(asym_intrinsics):
    cam = camera(asym_intrinsics)
    m = EgoMotion.from_ego(cam, 0.1, 10.0, 0.0)
    uv = np.array([[300.0, 300.0], [100.0, 340.0]])
    g, hit = ground_flow(cam, m, uv)
    assert hit.all() and (g[:, 1] > 0).all()  # road below the horizon streams down


def test_box_motion_tells_a_car_driving_with_the_ego_from_a_parked_one(asym_intrinsics):
    """The Einstein report's failure case: a car ahead moving with the ego has almost no
    image motion, like the background far ahead; the static-world prediction at its depth
    says it should expand, so its world displacement is the ego's."""
    cam = camera(asym_intrinsics)
    k = cam.intrinsics
    m, center, size, box = car_ahead(cam)
    vv, uu = np.mgrid[0:k.height, 0:k.width].astype(np.float64)
    pix = np.column_stack((uu.ravel(), vv.ravel()))
    z = cuboid_depth(cam, pix, center, size)
    z = np.where(np.isfinite(z), z, 200.0)
    static = static_flow(cam, m, pix, z).reshape(k.height, k.width, 2).astype(np.float32)
    inside = np.isfinite(cuboid_depth(cam, pix, center, size)).reshape(k.height, k.width)
    with_ego = static.copy()
    with_ego[inside] = 0.0  # the lead car keeps its place in the image
    for flow, expect in ((static, [0.0, 0.0]), (with_ego, [1.0, 0.0])):
        bm = box_motion(flow, 1.0, box, cam, np.zeros(2), None, m, None, (center, size, 0.0))
        np.testing.assert_allclose(bm.displacement, expect, atol=0.08)
    bm = box_motion(with_ego, 1.0, box, cam, np.zeros(2), None, m, None, (center, size, 0.0))
    assert bm.displacement_cov[0, 0] ** 0.5 < 0.5


def synthetic_pair():
    from twin.synth import Renderer, Scenario

    sc = Scenario(0, "small")
    r = Renderer(sc.camera, sc)
    s0, s1 = sc.state(20), sc.state(21)
    return sc, r.render(s0), r.render(s1), sc.truth(s1)


@pytest.fixture(scope="module")
def synth_pair():
    return synthetic_pair()


def test_goldens_flow_and_clusters(synth_pair):
    sc, prev, cur, truth = synth_pair
    cfg = FlowConfig()
    eng = FlowEngine(cfg.method, cfg.scale, cfg.dis_preset)
    f = eng.compute(prev, cur)
    h, w = cur.shape[:2]
    boxes = np.array([[o.box.x1, o.box.y1, o.box.x2, o.box.y2] for o in truth.objects])
    res = analyse(f, eng.scale, w, h, boxes, cfg)
    assert res.ego.dominant >= 0 and res.F is not None
    assert_golden("motion/flow", flow_to_color(res.full(w, h), max_flow=20.0), tol=3.0)
    assert_golden("motion/clusters", draw_clusters(cur, res.uv, res.vec, res.ego), tol=3.0)
