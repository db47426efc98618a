"""The Viser scene: one node per track updated in place, lamps and lights by state, layers,
loopback binding, differential updates and the update rate of a 300-frame playback."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from twin import palette
from twin.marking_shapes import shape
from twin.viewer.run_folder import indicator_lit, yaw_quat_wxyz
from twin.viewer.screenshots import free_port, sample_run
from twin.viewer.viser_view import HeadlessClient, ViserTwin

from .test_viewer_rerun import MARKINGS, with_markings

FRAMES = 12


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return sample_run(tmp_path_factory.mktemp("viser") / "run", FRAMES)


@pytest.fixture
def twin(run_dir):
    t = ViserTwin(run_dir, port=free_port())
    yield t
    t.stop()


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(1.0)
        return s.connect_ex(("127.0.0.1", port)) == 0


def test_binds_loopback_and_stops(run_dir):
    port = free_port()
    t = ViserTwin(run_dir, port=port)
    try:
        assert t.server.get_host() == "127.0.0.1"
        assert t.url == f"http://127.0.0.1:{port}"
        assert _port_open(port)
    finally:
        t0 = time.monotonic()
        t.stop()
        assert time.monotonic() - t0 < 15
    assert not _port_open(port)


def test_one_node_per_track_updated_in_place(twin):
    f = twin.frames[FRAMES - 1]
    twin.show(0)
    handles = {k: t.frame.handle for k, t in twin._tracks.items()}
    twin.show(FRAMES - 1)
    for k, h in handles.items():  # the same handles, moved
        assert twin._tracks[k].frame.handle is h
    car1 = next(o for o in f.objects if o.track_id == 1)
    node = twin._tracks["t1"].frame.handle
    assert np.allclose(node.position, car1.center, atol=1e-3)
    assert np.allclose(node.wxyz, yaw_quat_wxyz(car1.yaw), atol=1e-3)
    assert twin._tracks["t1"].label.handle.text.startswith("car #1 ")
    assert twin._tracks["t1"].body.handle.scale[0] == pytest.approx(car1.size[0] / 4.5, rel=1e-3)
    assert twin.ego.handle.position[0] == pytest.approx(twin.poses[FRAMES - 1].x, abs=1e-3)
    # tracks no longer in the frame are hidden, not removed
    seen = {f"t{o.track_id}" for o in f.objects if o.center is not None} | {"l30", "s20", "s21"}
    assert twin._visible_tracks == seen


def test_lamps_and_traffic_light_by_state(twin):
    for i in range(FRAMES):
        twin.show(i)
        f = twin.frames[i]
        car1 = next(o for o in f.objects if o.track_id == 1)
        lamps = twin._tracks["t1"].lamps
        assert lamps["brake_left"].handle.visible == (car1.brake == "on")
        truck = twin._tracks["t2"].lamps  # indicator right, blinking
        assert truck["rear_right"].handle.visible == indicator_lit(f.timestamp)
        assert not truck["rear_left"].handle.visible
        light = twin._tracks["l30"]
        state = f.traffic_lights[0].state
        assert {s for s, n in light.variants.items() if n.handle.visible} == {state}
        assert tuple(light.glow.handle.color) == palette.light_color(state)
    assert twin._tracks["s20"].label.handle.text == "speed limit 50 km/h"


def test_only_changes_are_sent(twin):
    twin.show(3)
    n = twin.updates
    twin.show(3)  # same frame: nothing
    assert twin.updates == n
    twin.show(4)
    step = twin.updates - n
    objects = len(twin.frames[4].objects)
    assert 0 < step < 6 * objects  # poses and a few labels, not whole objects


def test_layers_hide_groups(twin):
    twin.show(5)
    twin.layers["objects"].value = False
    twin._apply_layer("objects")
    assert twin.groups["objects"].handle.visible is False
    twin.layers["labels"].value = False
    twin._apply_layer("labels")
    assert all(not t.label.handle.visible for t in twin._tracks.values())
    twin.layers["lamps"].value = False
    twin._apply_layer("lamps")
    assert not any(n.handle.visible for t in twin._tracks.values() for n in t.lamps.values())
    twin.layers["objects"].value = True
    twin._apply_layer("objects")
    assert twin.groups["objects"].handle.visible is True


def test_markings_layer(run_dir, tmp_path):
    t = ViserTwin(with_markings(run_dir, tmp_path / "run"), port=free_port(), camera_image=False)
    try:
        t.show(1)
        node = t._batched["markings"].handle
        edges = sum(len(p) for m in MARKINGS for p in shape(m["kind"], m.get("arrow", "none"), m["width"]))
        assert node.name.startswith("/ego/markings/") and node.points.shape == (edges, 2, 3)
        assert node.visible and tuple(node.colors) == palette.MARKING
        assert "3 markings" in t.info.content
        t.layers["markings"].value = False
        t._apply_layer("markings")
        assert t.groups["markings"].handle.visible is False
        t.layers["markings"].value = True
        t._apply_layer("markings")
        t.show(2)  # no markings on this frame
        assert t.groups["markings"].handle.visible is True and not node.visible
    finally:
        t.stop()


def test_pick_fills_info_panel(twin):
    twin.show(2)
    twin._pick("t1")
    assert "car #1" in twin.picked.content and "distance" in twin.picked.content
    assert "frame 2" in twin.info.content


def test_follow_ego_moves_client_camera(twin):
    client = HeadlessClient(twin.url)
    try:
        end = time.monotonic() + 20
        while not twin.server.get_clients() and time.monotonic() < end:
            time.sleep(0.05)
        assert twin.server.get_clients()
        twin.show(0)
        cam = next(iter(twin.server.get_clients().values())).camera
        before = np.array(cam.position)
        twin.show(10)
        moved = np.array(cam.position) - before
        assert moved[0] == pytest.approx(twin.poses[10].x - twin.poses[0].x, abs=0.3)
    finally:
        client.close()


def test_playback_loop_advances(twin):
    twin.show(0)
    twin.speed.value = 4.0
    twin.set_playing(True)
    end = time.monotonic() + 15  # a loaded machine may be slow; the rate is benchmarked elsewhere
    while twin.current <= 2 and time.monotonic() < end:
        time.sleep(0.1)
    twin.set_playing(False)
    assert twin.current > 2
    assert twin.play_button.label == "Play"


def test_playback_300_frames_at_20_updates_per_second(tmp_path):
    """The acceptance bar: 300 frames through a connected client at >= 20 scene updates/s."""
    run = sample_run(tmp_path / "long", 300)
    t = ViserTwin(run, port=free_port())
    client = HeadlessClient(t.url)
    try:
        end = time.monotonic() + 20
        while not t.server.get_clients() and time.monotonic() < end:
            time.sleep(0.05)
        client.wait_quiet()
        t0 = time.perf_counter()
        for i in range(1, 300):
            t.show(i)
        t.server.flush()
        client.wait_quiet(quiet=0.2)
        rate = 299 / (time.perf_counter() - t0 - 0.2)
        assert rate >= 20, f"{rate:.1f} scene updates/s"
    finally:
        client.close()
        t.stop()


def test_cli_defaults_bind_loopback():
    from twin.cli import parser

    args = parser().parse_args(["view", "RUN", "--viser"])
    assert args.host == "127.0.0.1" and args.viser and args.port is None
