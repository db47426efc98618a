"""Checks of the procedural meshes in assets/meshes (made by assets/make_meshes.py)."""

from __future__ import annotations

import hashlib
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

trimesh = pytest.importorskip("trimesh")

ROOT = Path(__file__).resolve().parents[1]
MESH_DIR = ROOT / "assets" / "meshes"
MANIFEST = MESH_DIR / "manifest.json"
SCRIPT = ROOT / "assets" / "make_meshes.py"
MAX_FACES = 3000

# real-world class sizes [length x, width y, height z] in metres (independent of the manifest)
EXPECTED = {
    "car": (4.5, 1.8, 1.5),
    "truck": (8.0, 2.5, 3.2),
    "bus": (12.0, 2.55, 3.2),
    "motorcycle": (2.1, 0.8, 1.4),
    "bicycle": (1.8, 0.6, 1.1),
    "pedestrian": (0.5, 0.6, 1.75),
    "traffic_light": (None, None, 4.5),
    "stop_sign": (None, 0.75, 2.2),
    "speed_limit_sign": (None, 0.6, 2.2),
    "cone": (0.3, 0.3, 0.7),
}
CLASSES = list(EXPECTED)

RED = lambda c: (c[:, 0] > 150) & (c[:, 1] < 90) & (c[:, 2] < 90)  # noqa: E731
GREEN = lambda c: (c[:, 1] > 150) & (c[:, 0] < 90)  # noqa: E731
AMBER = lambda c: (c[:, 0] > 200) & (c[:, 1] > 120) & (c[:, 1] < 200) & (c[:, 2] < 60)  # noqa: E731
ORANGE = lambda c: (c[:, 0] > 200) & (c[:, 1] > 60) & (c[:, 1] < 140) & (c[:, 2] < 60)  # noqa: E731
WHITE = lambda c: (c[:, :3] > 235).all(axis=1)  # noqa: E731


@pytest.fixture(scope="module")
def manifest() -> dict:
    assert MANIFEST.is_file(), "run: python assets/make_meshes.py"
    return json.loads(MANIFEST.read_text())


def load(name: str, manifest: dict) -> "trimesh.Trimesh":
    path = MESH_DIR / manifest["classes"][name]["file"]
    mesh = trimesh.load(path, force="mesh", process=False)
    assert isinstance(mesh, trimesh.Trimesh)
    return mesh


def face_colors(mesh) -> np.ndarray:
    return np.asarray(mesh.visual.vertex_colors)[mesh.faces[:, 0]]


def test_manifest_lists_all_classes(manifest):
    assert set(manifest["classes"]) == set(CLASSES)
    assert (ROOT / manifest["generator"]).is_file()
    for entry in manifest["classes"].values():
        assert (ROOT / entry["generator"]).is_file()
        assert len(entry["size"]) == 3


@pytest.mark.parametrize("name", CLASSES)
def test_file_and_sha256(name, manifest):
    entry = manifest["classes"][name]
    path = MESH_DIR / entry["file"]
    assert path.is_file()
    assert path.suffix == ".glb"
    assert hashlib.sha256(path.read_bytes()).hexdigest() == entry["sha256"]


@pytest.mark.parametrize("name", CLASSES)
def test_geometry(name, manifest):
    entry = manifest["classes"][name]
    mesh = load(name, manifest)
    lo, hi = mesh.bounds
    # stands on the ground, centred in the ground plane
    assert abs(lo[2]) < 1e-3
    assert abs(lo[0] + hi[0]) / 2 < 0.01 and abs(lo[1] + hi[1]) / 2 < 0.01
    # size: mesh vs manifest, manifest vs the real-world class size
    np.testing.assert_allclose(mesh.extents, entry["size"], rtol=0.05)
    for got, want in zip(entry["size"], EXPECTED[name]):
        if want is not None:
            assert got == pytest.approx(want, rel=0.05)
    # face budget, coloured, non-degenerate, outward-facing overall
    assert 12 < len(mesh.faces) < MAX_FACES
    assert len(mesh.faces) == entry["faces"]
    assert mesh.visual.kind == "vertex"
    assert (mesh.area_faces > 0).all()
    assert mesh.volume > 0


def _height_at(mesh, x: float) -> float:
    segs = trimesh.intersections.mesh_plane(mesh, plane_normal=[1, 0, 0], plane_origin=[x, 0, 0])
    assert len(segs), f"no section at x={x}"
    return float(segs[..., 2].max())


def test_car_is_not_a_box(manifest):
    mesh = load("car", manifest)
    length, _, height = mesh.extents
    assert len(mesh.faces) > 12
    hood = _height_at(mesh, 0.40 * length)
    cabin = _height_at(mesh, -0.10 * length)
    trunk = _height_at(mesh, -0.45 * length)
    assert cabin > 0.95 * height
    assert hood < 0.75 * height and trunk < 0.75 * height
    # the cabin is narrower than the body (greenhouse), checked near the roof
    roof = mesh.vertices[mesh.vertices[:, 2] > 0.97 * height]
    assert np.ptp(roof[:, 1]) < 0.9 * mesh.extents[1]


def test_vehicle_colours(manifest):
    for name in ("car", "truck", "bus"):
        mesh = load(name, manifest)
        c = face_colors(mesh)
        n = mesh.face_normals
        x = mesh.triangles_center[:, 0]
        rear_red = RED(c) & (n[:, 0] < -0.9) & (x < -0.45 * mesh.extents[0])
        assert rear_red.any(), f"{name}: no red rear lamp faces"
        dark = (c[:, :3] < 40).all(axis=1)
        assert dark.sum() > 50, f"{name}: no black tyres"
        glass = (c[:, 2] > c[:, 0] + 10) & (c[:, :3] < 80).all(axis=1)
        assert glass.any(), f"{name}: no window faces"


def _clusters(values, gap: float) -> int:
    v = np.sort(np.asarray(values))
    return 1 + int((np.diff(v) > gap).sum()) if len(v) else 0


@pytest.mark.parametrize("name,wheels", [("car", 4), ("truck", 6), ("bus", 4),
                                         ("motorcycle", 2), ("bicycle", 2)])
def test_wheel_count(name, wheels, manifest):
    # only the tyres touch the ground: count contact patches (axles x sides)
    mesh = load(name, manifest)
    low = mesh.vertices[mesh.vertices[:, 2] < 0.005]
    assert _clusters(low[:, 0], 0.3) * _clusters(low[:, 1], 0.5) == wheels


def test_signals_and_signs_face_minus_x(manifest):
    tl = load("traffic_light", manifest)
    c, n = face_colors(tl), tl.face_normals
    front = n[:, 0] < -0.9
    for pick, label in ((RED, "red"), (AMBER, "amber"), (GREEN, "green")):
        assert (pick(c) & front).any(), f"traffic light: no {label} lamp facing -x"
    z = tl.triangles_center[:, 2]
    assert z[RED(c) & front].mean() > z[AMBER(c) & front].mean() > z[GREEN(c) & front].mean()

    stop = load("stop_sign", manifest)
    c, n = face_colors(stop), stop.face_normals
    assert (RED(c) & (n[:, 0] < -0.9)).sum() >= 6
    assert (WHITE(c) & (n[:, 0] < -0.9)).any()
    back = n[:, 0] > 0.999
    x = stop.triangles_center[:, 0]
    plate_back = back & (x > x[back].max() - 1e-4)
    assert plate_back.sum() >= 6
    assert not (RED(c) | WHITE(c))[plate_back].any(), "stop sign back is painted"

    sl = load("speed_limit_sign", manifest)
    c, n = face_colors(sl), sl.face_normals
    front = n[:, 0] < -0.9
    assert (WHITE(c) & front).any() and ((c[:, :3] < 30).all(axis=1) & front).any()


def test_cone_colours(manifest):
    cone = load("cone", manifest)
    c = face_colors(cone)
    assert ORANGE(c).sum() > WHITE(c).sum() > 0


def _load_script():
    spec = importlib.util.spec_from_file_location("make_meshes", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_generator_is_deterministic_and_matches_files(tmp_path, manifest):
    mod = _load_script()
    a = mod.export_all(tmp_path / "a")
    b = mod.export_all(tmp_path / "b")
    for name in CLASSES:
        assert a["classes"][name]["sha256"] == b["classes"][name]["sha256"]
        fresh = trimesh.load(tmp_path / "a" / f"{name}.glb", force="mesh", process=False)
        stored = load(name, manifest)
        assert len(fresh.faces) == len(stored.faces)
        np.testing.assert_allclose(fresh.vertices, stored.vertices, atol=1e-5)
        assert a["classes"][name]["size"] == manifest["classes"][name]["size"]
