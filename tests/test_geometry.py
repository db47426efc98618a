import numpy as np
import pytest

from twin.geometry import BevGrid, Camera, Intrinsics, StereoRig, mounting_rotation, warp_to_bev


def test_level_camera_axes():
    R = mounting_rotation()
    np.testing.assert_allclose(R @ [0, 0, 1], [1, 0, 0])  # optical axis -> ego forward
    np.testing.assert_allclose(R @ [1, 0, 0], [0, -1, 0])  # image right -> ego right (-y)
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, -1])  # image down -> ego down


def test_pixel_to_ground_hand_computed(asym_intrinsics):
    k = asym_intrinsics
    cam = Camera.mounted(k, height=1.5)
    # a level camera: the row v meets the ground at x = fy * h / (v - cy)
    v = k.cy + 48.0
    u = k.cx + 52.0
    pts, ok = cam.pixel_to_ground([u, v])
    assert ok[0]
    x = k.fy * 1.5 / 48.0  # 15 m
    y = -(52.0 / k.fx) * x  # right of the axis is negative y: -1.5 m
    np.testing.assert_allclose(pts[0], [x, y, 0.0], atol=1e-9)


def test_pitched_camera_ground_intersection(asym_intrinsics):
    pitch = 0.1
    cam = Camera.mounted(asym_intrinsics, height=2.0, pitch=pitch)
    # the principal ray of a camera pitched down by p meets the ground at h / tan(p)
    pts, ok = cam.pixel_to_ground([asym_intrinsics.cx, asym_intrinsics.cy])
    np.testing.assert_allclose(pts[0], [2.0 / np.tan(pitch), 0.0, 0.0], atol=1e-9)
    assert cam.pitch == pytest.approx(pitch)
    assert cam.height == pytest.approx(2.0)


def test_above_horizon_is_invalid(asym_intrinsics):
    cam = Camera.mounted(asym_intrinsics, height=1.5)
    pts, ok = cam.pixel_to_ground([[100.0, 10.0], [100.0, 300.0]])
    assert ok.tolist() == [False, True]
    assert np.isnan(pts[0]).all()
    assert cam.horizon_v() == pytest.approx(asym_intrinsics.cy)


@pytest.mark.parametrize("pitch,roll,yaw", [(0.0, 0.0, 0.0), (0.05, -0.02, 0.1), (-0.03, 0.04, -0.2)])
def test_ground_round_trip(asym_intrinsics, pitch, roll, yaw):
    cam = Camera.mounted(asym_intrinsics, 1.65, pitch, roll, yaw)
    ground = np.array([[5.0, 1.0, 0.0], [20.0, -3.0, 0.0], [40.0, 2.5, 0.0]])
    uv, front = cam.project_ego(ground)
    assert front.all()
    back, ok = cam.pixel_to_ground(uv)
    assert ok.all()
    np.testing.assert_allclose(back, ground, atol=1e-8)
    # homography agrees with full projection
    H = cam.ground_homography()
    h = np.column_stack((ground[:, :2], np.ones(3))) @ H.T
    np.testing.assert_allclose(h[:, :2] / h[:, 2:], uv, atol=1e-8)


def test_distorted_project_unproject_round_trip():
    k = Intrinsics(700.0, 690.0, 640.2, 355.7, 1280, 720, (-0.25, 0.05, 0.001, -0.0005, -0.01))
    cam = Camera.mounted(k, 1.4)
    p = np.array([[1.0, -0.5, 8.0], [-2.0, 0.7, 12.0], [0.0, 0.0, 5.0]])
    uv, _ = cam.project(p)
    rays = cam.pixel_to_ray(uv)
    np.testing.assert_allclose(rays, p / np.linalg.norm(p, axis=1, keepdims=True), atol=1e-6)


def test_bev_grid_and_warp(asym_intrinsics):
    grid = BevGrid(5.0, 40.0, -10.0, 10.0, 0.5)
    assert grid.shape == (70, 40)
    xy = np.array([[10.0, 2.0], [30.0, -4.0]])
    np.testing.assert_allclose(grid.to_ground(grid.to_bev(xy)), xy)
    cam = Camera.mounted(asym_intrinsics, 1.5)
    img = np.zeros((360, 640), np.uint8)
    img[int(asym_intrinsics.cy) + 20:, :] = 255  # everything below the horizon band is bright
    bev = warp_to_bev(img, cam, grid, interpolation=0)
    assert bev[-1, 20] == 255  # 5 m ahead is seen low in the image
    assert bev[0, 20] == 0  # 40 m ahead projects into the dark band above


def test_stereo_depth_and_triangulation(asym_intrinsics):
    rig = StereoRig(Camera.mounted(asym_intrinsics, 1.65), baseline=0.54)
    d = np.array([52.0, 0.0, -1.0])
    z = rig.depth(d)
    assert z[0] == pytest.approx(520.0 * 0.54 / 52.0)
    assert np.isnan(z[1:]).all()
    p = rig.triangulate(np.array([asym_intrinsics.cx + 26.0]), np.array([asym_intrinsics.cy - 12.0]), [52.0])
    np.testing.assert_allclose(p[0], [26.0 * z[0] / 520.0, -12.0 * z[0] / 480.0, z[0]])
    middlebury = StereoRig(rig.left, baseline=0.1933, doffs=124.343)
    assert middlebury.depth(np.array([100.0]))[0] == pytest.approx(520.0 * 0.1933 / 224.343)


def test_invalid_inputs_raise(asym_intrinsics):
    with pytest.raises(ValueError):
        Intrinsics(-1.0, 1.0, 0.0, 0.0, 10, 10)
    with pytest.raises(ValueError):
        Camera(asym_intrinsics, np.eye(3))
    with pytest.raises(ValueError):
        Camera.mounted(asym_intrinsics, 1.5).pixel_to_ground(np.zeros((3, 3)))
    with pytest.raises(ValueError):
        StereoRig(Camera.mounted(asym_intrinsics, 1.5), baseline=0.0)


def test_projection_refuses_points_where_the_distortion_folds_back():
    # a lens like the Tesla front camera's: k3 = -3.6 turns the radial polynomial back
    # near r = 0.56, so a point far outside the view would land inside the image
    k = Intrinsics(1600.0, 1600.0, 640.0, 480.0, 1280, 960, (-0.37, 0.30, 0.0, 0.0, -3.6))
    assert 0.5 < k.max_radius < 0.6
    assert Intrinsics(1600.0, 1600.0, 640.0, 480.0, 1280, 960).max_radius == float("inf")
    cam = Camera(k)
    uv, ok = cam.project(np.array([[0.3, 0.2, 1.0], [0.9, 0.0, 1.0]]))
    assert ok.tolist() == [True, False]
