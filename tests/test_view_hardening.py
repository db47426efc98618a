"""`twin view` against hostile or awkward input: paths that lead out of the run folder,
files that are not images, a planted temporary file, unwritable outputs, read-only run
folders, bad or busy server addresses. Servers run in subprocesses with timeouts, bound
to 127.0.0.1, and are killed at the end."""

from __future__ import annotations

import json
import os
import queue
import re
import shutil
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path
from urllib.parse import unquote

import cv2
import numpy as np
import pytest

from twin.errors import InputError
from twin.viewer import rerun_view
from twin.viewer.rerun_view import encode_image, record_run
from twin.viewer.run_folder import RunFolder, bind_address, free_port, port_open, read_image, server_port
from twin.viewer.screenshots import sample_run

FRAMES = 3
MARKER = b"TWIN-SECRET-MARKER-0123456789"
ENV = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")} | {
    "PYTHONUNBUFFERED": "1", "RERUN_ANALYTICS": "0"}


@pytest.fixture(scope="module")
def sample(tmp_path_factory) -> Path:
    return sample_run(tmp_path_factory.mktemp("hardening") / "run", FRAMES)


@pytest.fixture
def run(sample, tmp_path) -> Path:
    """A fresh copy of the sample run (tests edit it)."""
    return Path(shutil.copytree(sample, tmp_path / "run", symlinks=True))


def _edit(run: Path, i: int, **fields) -> None:
    p = run / "frames" / f"{i:06d}.json"
    doc = json.loads(p.read_text())
    doc.update(fields)
    p.write_text(json.dumps(doc))


def _image_bytes(ext: str = ".png", seed: int = 0) -> bytes:
    img = np.random.default_rng(seed).integers(0, 255, (24, 32, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(ext, img)
    assert ok
    return buf.tobytes()


def _rows(rrd: Path) -> dict[str, dict[int, set[str]]]:
    """Per entity, the component names logged at each frame."""
    from rerun.chunk import RrdReader

    rows: dict[str, dict[int, set[str]]] = {}
    for chunk in RrdReader(rrd).store().stream():
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        frames = batch.column("frame").to_pylist()
        for name in batch.schema.names:
            if ":" not in name:
                continue
            for f, v in zip(frames, batch.column(name).to_pylist()):
                if v is not None:
                    rows.setdefault(chunk.entity_path, {}).setdefault(f, set()).add(name)
    return rows


# ------------------------------------------------------------ 1. paths stay inside the run --
def test_paths_leading_outside_the_run_are_not_read(run, tmp_path, capsys):
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "secret.png").write_bytes(_image_bytes(".png") + MARKER)  # a real image: shown if it were read
    (outside / "secret.jpg").write_bytes(_image_bytes(".jpg") + MARKER)
    (outside / "secret.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 0\n"
                                         b"property float x\nproperty float y\nproperty float z\nend_header\n")
    _edit(run, 0, debug={"x/secret": str(outside / "secret.png")}, files={"stereo/points": str(outside / "secret.ply")})
    (run / "images" / "000001.jpg").unlink()
    (run / "images" / "000001.jpg").symlink_to(outside / "secret.jpg")  # a symlink in the run, pointing out
    (run / "debug" / "link").symlink_to(outside, target_is_directory=True)
    _edit(run, 2, image=str(outside / "secret.jpg"), debug={"y/secret": "debug/link/secret.png"})

    folder = RunFolder(run)
    assert folder.resolve("../outside/secret.png") is None  # also when the schema lets '..' through
    assert folder.resolve(str(outside / "secret.png")) is None
    assert folder.image_path(folder[0]) == (run / "images" / "000000.jpg").resolve()  # inside: kept
    assert folder.image_path(folder[1]) is None and folder.image_path(folder[2]) is None
    assert folder.debug_paths(folder[0]) == {} and folder.file_paths(folder[0]) == {}
    assert folder.debug_paths(folder[2]) == {}
    capsys.readouterr()

    out = tmp_path / "t.rrd"
    record_run(run, out)
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and err.startswith("twin: warning:"), err  # once per run, not per frame
    assert MARKER not in out.read_bytes()
    rows = _rows(out)
    assert "/debug/x/secret" not in rows and "/debug/y/secret" not in rows
    assert "/world/ego/points/stereo/points" not in rows
    cam = rows["/world/ego/camera/image"]
    assert "EncodedImage:blob" in cam[0]
    assert "EncodedImage:blob" not in cam.get(1, set()) and "EncodedImage:blob" not in cam.get(2, set())


def test_image_sources_keep_their_absolute_paths(image_folder, calib_file, tmp_path, capsys):
    """A real run of an image folder references the source's files by absolute path: shown."""
    from twin.runner import Runner
    from twin.sources import open_source

    out = tmp_path / "run"
    Runner(open_source(image_folder, calib_file), out, []).run(progress=False)
    folder = RunFolder(out)
    first = folder[0]
    assert Path(first.image).is_absolute()
    assert folder.source_root == image_folder.resolve()
    assert folder.image_path(first) == (image_folder / "000000.png").resolve()
    assert folder.image_path(folder[len(folder) - 1]) is not None
    assert capsys.readouterr().err == ""


def test_source_folder_admits_images_only_from_itself(run, tmp_path):
    src, other = tmp_path / "src", tmp_path / "other"
    src.mkdir()
    other.mkdir()
    (src / "a.png").write_bytes(_image_bytes())
    (other / "b.png").write_bytes(_image_bytes())
    doc = json.loads((run / "run.json").read_text())
    doc["config"]["source"] = {"path": str(src), "kind": "images"}
    (run / "run.json").write_text(json.dumps(doc))
    _edit(run, 0, image=str(src / "a.png"), debug={"x/a": str(src / "a.png")})
    _edit(run, 1, image=str(other / "b.png"))
    folder = RunFolder(run)
    assert folder.image_path(folder[0]) == (src / "a.png").resolve()
    assert folder.debug_paths(folder[0]) == {}  # debug images and side files: only inside the run
    assert folder.image_path(folder[1]) is None
    # a data set layout that links its images in from elsewhere is still the user's source
    (src / "c.png").symlink_to(other / "b.png")
    _edit(run, 1, image=str(src / "c.png"))
    assert RunFolder(run).image_path(RunFolder(run)[1]) == (other / "b.png").resolve()
    doc["config"]["source"]["path"] = "/"  # never the whole file system
    (run / "run.json").write_text(json.dumps(doc))
    assert RunFolder(run).source_root is None


# ----------------------------------------------------------------- 2. images are decoded --
def test_images_are_decoded_never_copied(run, tmp_path):
    jpg = run / "images" / "000000.jpg"
    jpg.write_bytes(jpg.read_bytes() + MARKER)  # trailing data after a valid JPEG
    dbg = json.loads((run / "frames" / "000000.json").read_text())["debug"]
    for rel in dbg.values():
        p = run / rel
        p.write_bytes(p.read_bytes() + MARKER)
    (run / "images" / "000001.jpg").write_bytes(MARKER * 10)  # not an image at all
    for fmt in ("jpeg", "keep"):
        out = tmp_path / f"{fmt}.rrd"
        record_run(run, out, image_format=fmt)
        assert MARKER not in out.read_bytes()
        rows = _rows(out)
        cam = rows["/world/ego/camera/image"]
        assert "EncodedImage:blob" in cam[0] and "EncodedImage:blob" in cam[2]
        assert "EncodedImage:blob" not in cam.get(1, set())
        for name in dbg:
            assert "EncodedImage:blob" in rows[f"/debug/{name}"][0]


def test_encode_image_formats(tmp_path):
    img16 = (np.arange(24 * 32, dtype=np.uint16).reshape(24, 32) * 80)
    p16 = tmp_path / "depth.png"
    cv2.imwrite(str(p16), img16)
    data, media = encode_image(p16, "jpeg")  # deeper than 8 bits: lossless PNG even for "jpeg"
    assert media == "image/png" and (cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) == img16).all()
    jpg = tmp_path / "a.jpg"
    jpg.write_bytes(_image_bytes(".jpg") + MARKER)
    for fmt, media_type in (("jpeg", "image/jpeg"), ("keep", "image/png")):
        data, media = encode_image(jpg, fmt)
        assert media == media_type and MARKER not in data
        assert (cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape == (24, 32, 3))
    junk = tmp_path / "junk.png"
    junk.write_bytes(MARKER)
    empty = tmp_path / "empty.jpg"
    empty.write_bytes(b"")
    for p in (junk, empty, tmp_path / "missing.png"):
        assert encode_image(p, "jpeg") is None and encode_image(p, "keep") is None and read_image(p) is None


# ------------------------------------------------------------- 3. the temporary recording --
def test_planted_temporary_file_is_not_followed(run, tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    out = tmp_path / "out" / "twin.rrd"
    out.parent.mkdir()
    planted = out.parent / f".{out.name}.tmp"  # the name the writer used to use
    planted.symlink_to(victim)
    record_run(run, out)
    assert victim.read_text() == "keep me" and planted.is_symlink()
    assert out.is_file() and not out.is_symlink() and out.stat().st_size > 0
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(out.stat().st_mode) == 0o666 & ~mask  # as open() would make it, not mkstemp's 0600
    assert sorted(p.name for p in out.parent.iterdir()) == sorted([out.name, planted.name])


def test_temporary_file_removed_on_failure(run, tmp_path, monkeypatch):
    out = tmp_path / "out" / "twin.rrd"

    def fail(self, frame):
        raise RuntimeError("boom")

    monkeypatch.setattr(rerun_view.RecordingWriter, "log_frame", fail)
    with pytest.raises(RuntimeError, match="boom"):
        record_run(run, out)
    assert list(out.parent.iterdir()) == []


# ---------------------------------------------------- 4. unwritable outputs, read-only runs --
_CLI_SCRIPT = r"""
import contextlib, io, json, sys, traceback
from twin.cli import main
results = []
for argv in json.loads(sys.argv[1]):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as e:
            rc = e.code
        except BaseException:
            rc, err = "traceback", io.StringIO(traceback.format_exc())
    results.append({"argv": argv, "rc": rc, "out": out.getvalue(), "err": err.getvalue()})
print(json.dumps(results))
"""


def _cli(cases: list[list[str]], wrap: list[str] = (), timeout: float = 300) -> list[dict]:
    """Each ``twin`` command line of ``cases`` through ``twin.cli.main`` in one subprocess."""
    res = subprocess.run([*wrap, sys.executable, "-c", _CLI_SCRIPT, json.dumps(cases)], capture_output=True,
                         text=True, timeout=timeout, env=ENV, cwd=Path(__file__).resolve().parents[1])
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def _one_line_error(r: dict, text: str) -> None:
    lines = r["err"].strip().splitlines()
    assert r["rc"] == 2, r
    assert len(lines) == 1 and lines[0].startswith("twin: error: ") and text in lines[0], r
    assert "Traceback" not in r["err"], r


def test_unwritable_save_and_bad_addresses_are_one_line_errors(run, tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    cases = [(["view", str(run), "--save", str(a_file / "x.rrd")], "is not a folder"),
             (["view", str(run), "--save", str(tmp_path)], "it is a folder"),
             (["view", str(run), "--viser", "--port", "99999"], "between 1 and 65535"),
             (["view", str(run), "--viser", "--port", "0"], "between 1 and 65535"),
             (["view", str(run), "--viser", "--host", "not.a.host"], "cannot resolve host 'not.a.host'"),
             (["view", str(run), "--serve", "--port", "70000"], "between 1 and 65535"),
             (["view", str(run), "--serve", "--host", "not.a.host"], "cannot resolve host 'not.a.host'"),
             (["view", str(run), "--viser", "--host", "192.0.2.1"], "cannot listen on 192.0.2.1")]  # not ours
    if Path("/proc/self").is_dir():
        cases.append((["view", str(run), "--save", "/proc/x.rrd"], "cannot write the recording /proc/x.rrd"))
    for r, (_, text) in zip(_cli([argv for argv, _ in cases], timeout=240), cases):
        _one_line_error(r, text)
    assert not (run / "twin.rrd").exists() and list(tmp_path.glob("**/.*.tmp")) == []


def _read_only_wrapper(folder: Path) -> list[str]:
    """A command prefix that runs the rest with ``folder`` read-only; skips where none can."""
    if os.geteuid() != 0:
        folder.chmod(0o555)  # the test's tmp_path goes away with it; permissions suffice
        return []
    # root writes through permission bits: a read-only bind mount in a private mount namespace
    script = 'mount --bind -o ro "$1" "$1" && shift && exec "$@"'
    wrap = ["unshare", "-m", "sh", "-c", script, "sh", str(folder)]
    if not shutil.which("unshare") or subprocess.run([*wrap, "true"], capture_output=True, timeout=30).returncode:
        pytest.skip("cannot make a read-only folder here (root without mount namespaces)")
    return wrap


def test_read_only_run_folder(run, tmp_path):
    before = sorted(p.relative_to(run) for p in run.rglob("*"))
    wrap = _read_only_wrapper(run)
    try:
        viewed, saved = _cli([["view", str(run)], ["view", str(run), "--save", str(run / "x.rrd")]], wrap)
    finally:
        run.chmod(0o755)
    assert viewed["rc"] == 0 and "Traceback" not in viewed["err"], viewed
    m = re.search(r"is read-only: writing the recording to (\S+)", viewed["out"])
    assert m, viewed
    rrd = Path(m.group(1))
    try:
        assert rrd.is_file() and f"rerun {rrd}" in viewed["out"]
    finally:
        shutil.rmtree(rrd.parent, ignore_errors=True)
    _one_line_error(saved, f"cannot write the recording {run / 'x.rrd'}")
    assert sorted(p.relative_to(run) for p in run.rglob("*")) == before


# -------------------------------------------------------------------------- 5. servers --
def test_server_port_checks(capsys):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        other = server_port("127.0.0.1", port, "test port")
        assert other != port and 1 <= other <= 65535
        err = capsys.readouterr().err
        assert err == f"twin: test port {port} on 127.0.0.1 is busy; using {other} instead\n"
    free = free_port()
    assert server_port("127.0.0.1", free) == free and capsys.readouterr().err == ""
    assert server_port("127.0.0.1", free, avoid=(free,)) != free
    for bad in (0, -1, 65536, 99999):
        with pytest.raises(InputError, match="between 1 and 65535"):
            server_port("127.0.0.1", bad)
    with pytest.raises(InputError, match="cannot resolve host"):
        bind_address("not.a.host")
    assert bind_address("localhost") in ("127.0.0.1", "::1")


class _Server:
    """A ``twin view`` server in its own process group, its output read by threads."""

    def __init__(self, argv: list[str]) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "twin", *argv], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, env=ENV, start_new_session=True,
                                     cwd=Path(__file__).resolve().parents[1])
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.err: list[str] = []
        threading.Thread(target=self._read, args=(self.proc.stdout, self.lines.put), daemon=True).start()
        threading.Thread(target=self._read, args=(self.proc.stderr, self.err.append), daemon=True).start()

    @staticmethod
    def _read(stream, put) -> None:
        for line in stream:
            put(line.rstrip("\n"))
        put(None)

    def line(self, prefix: str, timeout: float = 180.0) -> str:
        end = time.monotonic() + timeout
        while True:
            try:
                line = self.lines.get(timeout=max(0.1, end - time.monotonic()))
            except queue.Empty:
                line = None
            if line is None or time.monotonic() > end:
                pytest.fail(f"no line starting {prefix!r} from {self.proc.args}; stderr: {''.join(self.err)[-2000:]}")
            if line.startswith(prefix):
                return line

    def stop(self) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)
            except ProcessLookupError:
                pass
        try:  # the rerun child, should it outlive its parent
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


def _http_ok(url: str) -> bool:
    with urllib.request.urlopen(url, timeout=20) as r:
        return r.status == 200


def test_viser_busy_port_is_replaced_and_announced(run):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        server = _Server(["view", str(run), "--viser", "--host", "127.0.0.1", "--port", str(port)])
        try:
            line = server.line("twin viser:")
            url = re.search(r"at (http://\S+)", line).group(1)
            got = int(url.rsplit(":", 1)[1])
            assert url == f"http://127.0.0.1:{got}" and got != port
            assert port_open(got) and _http_ok(url)
            assert f"twin: Viser port {port} on 127.0.0.1 is busy; using {got} instead" in server.err
        finally:
            server.stop()


def _rerun_ports(line: str) -> tuple[int, int]:
    m = re.search(r"at (http://127\.0\.0\.1:(\d+)/\?url=(\S+))", line)
    assert m, line
    grpc = re.fullmatch(r"rerun\+http://127\.0\.0\.1:(\d+)/proxy", unquote(m.group(3)))
    assert grpc, line
    return int(m.group(2)), int(grpc.group(1))


def test_second_rerun_serve_gets_its_own_ports(run):
    web = free_port()
    first = _Server(["view", str(run), "--serve", "--host", "127.0.0.1", "--port", str(web)])
    second = None
    try:
        web1, grpc1 = _rerun_ports(first.line("serving the Rerun web viewer at"))
        assert web1 == web
        second = _Server(["view", str(run), "--serve", "--host", "127.0.0.1", "--port", str(web)])
        web2, grpc2 = _rerun_ports(second.line("serving the Rerun web viewer at"))
        assert len({web1, grpc1, web2, grpc2}) == 4
        assert any(f"web viewer port {web} on 127.0.0.1 is busy; using {web2} instead" in e for e in second.err)
        assert any(f"Rerun gRPC port {grpc1} on 127.0.0.1 is busy" in e for e in second.err) or grpc1 != 9876
        for port in (web1, grpc1, web2, grpc2):
            assert port_open(port)
        assert _http_ok(f"http://127.0.0.1:{web2}/")
        assert first.proc.poll() is None and second.proc.poll() is None
    finally:
        first.stop()
        if second is not None:
            second.stop()


def test_assumed_frame_times_are_shown(image_folder, calib_file, tmp_path):
    from twin.runner import Runner
    from twin.sources import open_source

    out = tmp_path / "run"
    Runner(open_source(image_folder, calib_file), out, []).run(progress=False)
    note = RunFolder(out).timing_note
    assert note is not None and "assumed (10 fps)" in note
    record_run(out, tmp_path / "t.rrd")  # logged beside the events
    assert (tmp_path / "t.rrd").stat().st_size > 0
    Runner(open_source(image_folder, calib_file, fps=30.0), tmp_path / "run30", []).run(progress=False)
    assert RunFolder(tmp_path / "run30").timing_note is None
