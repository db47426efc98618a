"""What both viewers read from disk, and the scene quantities they derive from it.

The scene JSON is the only contract: this module reads a run folder (``frames/`` written
by ``twin run``, or the ``truth/`` folder of a ``twin synth`` sequence), resolves image
paths (only to files inside the run folder, or the source folder for camera images),
decodes images, integrates the ego's odometry into a world pose, loads the class meshes
of ``assets/meshes`` and turns scene fields into drawable pieces (dashed lane strips, lamp
cubes, labels, skeletons, road-marking polygons); it also holds the address checks of the
viewers' servers. Nothing here imports stage code.

Frames: ego frame (x forward, y left, z up, m); the world frame is the ego frame of the
first frame, Z up, with the ego moved by its logged speed and yaw rate.
"""

from __future__ import annotations

import errno
import json
import math
import os
import socket
import struct
import sys
import time
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Iterator

import numpy as np

from twin import marking_shapes, palette
from twin.errors import InputError
from twin.geometry import rot_z
from twin.schema import Frame, Keypoint, Lane, Marking, Object, load_frame
from twin.units import DEFAULT_UNITS, speed_label, speed_text, to_units
from twin.vocab import COCO_KEYPOINTS, COCO_SKELETON, DASH_LENGTH, DASH_PERIOD, MOTOR_VEHICLES

FRAME_DIRS = ("frames", "truth")


# ------------------------------------------------------------------------ run folder --
class RunFolder:
    """A run folder: ``RUN/frames/NNNNNN.json`` (or ``RUN/truth/`` of a synthetic
    sequence, or any ``frames_dir`` inside RUN). Image, debug and side-file paths in a
    frame are absolute or relative to RUN; they are used only where they resolve (symlinks
    followed) to a place inside RUN, or, for the camera image, inside the folder of the
    recorded source (``run.json`` ``config.source.path``: image sources reference their
    own files). Any other path is ignored, never read, with one warning line on stderr
    per run."""

    def __init__(self, path: str | Path, frames_dir: str | None = None) -> None:
        self.root = Path(path)
        if not self.root.is_dir():
            raise InputError(f"no such run folder: {self.root}")
        if frames_dir is None:
            for name in FRAME_DIRS:
                if any((self.root / name).glob("*.json")):
                    frames_dir = name
                    break
            else:
                raise InputError(f"{self.root} holds no frames (looked for {' or '.join(d + '/*.json' for d in FRAME_DIRS)})")
        self.frames_dir = self.root / frames_dir
        self.paths = sorted(p for p in self.frames_dir.glob("*.json") if not p.name.startswith("."))
        if not self.paths:
            raise InputError(f"no frames in {self.frames_dir}")
        self._cache: dict[int, Frame] = {}
        self.refused = 0  # paths of frames ignored because they lead outside the run

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, i: int) -> Frame:
        """The i-th frame file (position in the folder, not ``Frame.index``)."""
        f = self._cache.get(i)
        if f is None:
            f = self._cache[i] = self._load(i)
        return f

    def _load(self, i: int) -> Frame:
        try:
            return load_frame(self.paths[i])
        except ValueError as e:
            raise InputError(f"{self.paths[i]} is not a valid scene frame: {str(e).splitlines()[0]}") from None

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def frames(self, keep: bool = False) -> Iterator[Frame]:
        """Frames in order; with ``keep`` False they are not cached (long runs)."""
        for i in range(len(self.paths)):
            yield self._cache.get(i) or (self[i] if keep else self._load(i))

    @cached_property
    def real_root(self) -> Path:
        """The run folder with every symlink resolved."""
        return self.root.resolve()

    @cached_property
    def source_root(self) -> Path | None:
        """The recorded source's folder (``run.json`` ``config.source.path``, as written
        there, normalised) when it is a folder; None for video files, synthetic samples and runs without run.json."""
        cfg = self.run_json.get("config")
        src = cfg.get("source") if isinstance(cfg, dict) else None
        path = src.get("path") if isinstance(src, dict) else None
        if not isinstance(path, str) or not path or not Path(path).is_absolute():
            return None
        folder = Path(os.path.normpath(path))
        if folder == Path(folder.anchor) or not folder.is_dir():  # never the file system's root
            return None
        return folder

    def resolve(self, path: str | None, *, source: bool = False, what: str = "path") -> Path | None:
        """The file ``path`` (absolute or relative to RUN) names, symlinks resolved, when it
        lies inside RUN, or, with ``source``, inside :attr:`source_root`; None otherwise (an
        existing place outside is reported once per run, see :meth:`_refuse`)."""
        if not path or not isinstance(path, str):
            return None
        p = Path(path)
        real = _resolved(p if p.is_absolute() else self.root / p)
        if real is not None:
            if real.is_relative_to(self.real_root):
                return real
            # a source's own files are the user's data: they lie in its folder as named there
            # (data set layouts link their images in from elsewhere), and are decoded as images
            if source and self.source_root is not None and p.is_absolute() and \
                    Path(os.path.normpath(p)).is_relative_to(self.source_root):
                return real
            if not real.exists():  # nothing there to read: as a missing file inside the run
                return None
        self._refuse(what, path)
        return None

    def _refuse(self, what: str, path: str) -> None:
        self.refused += 1
        if self.refused == 1:
            where = "the run folder" + (" or the source folder" if what == "image" else "")
            print(f"twin: warning: {self.root}: ignoring {what} {path!r} and any other path that leads outside "
                  f"{where}", file=sys.stderr, flush=True)

    def image_path(self, frame: Frame) -> Path | None:
        """The camera image of a frame: inside RUN (video frames, synthetic folders) or inside
        the source folder (image sources reference their files by absolute path)."""
        p = self.resolve(frame.image, source=True, what="image")
        return p if p is not None and p.is_file() else None

    def debug_paths(self, frame: Frame) -> dict[str, Path]:
        out = {}
        for name, rel in frame.debug.items():
            p = self.resolve(rel, what="debug image")
            if p is not None and p.is_file():
                out[name] = p
        return out

    def file_paths(self, frame: Frame) -> dict[str, Path]:
        """Side files of the frame (``Frame.files``: e.g. ``stereo/points`` point clouds)."""
        out = {}
        for name, rel in (getattr(frame, "files", None) or {}).items():
            p = self.resolve(rel, what="side file")
            if p is not None and p.is_file():
                out[name] = p
        return out

    def point_clouds(self, frame: Frame):
        """``(name, xyz (N, 3) float32, rgb (N, 3) uint8 or None)`` of each readable PLY side
        file of the frame; unreadable ones are skipped."""
        for name, path in self.file_paths(frame).items():
            if path.suffix.lower() != ".ply":
                continue
            try:
                xyz, rgb = read_ply_points(path)
            except (ValueError, KeyError, OSError):
                continue
            yield name, xyz, rgb

    @cached_property
    def run_json(self) -> dict:
        p = self.root / "run.json"
        try:
            doc = json.loads(p.read_text()) if p.is_file() else {}
        except (OSError, ValueError):
            return {}
        return doc if isinstance(doc, dict) else {}

    @property
    def name(self) -> str:
        return self.root.resolve().name

    def frame_rate(self, sample: int = 20) -> float | None:
        """Frames per second from the first frames' timestamps (median step; None when they
        do not advance)."""
        t = [self[i].timestamp for i in range(min(sample, len(self)))]
        dt = np.diff(t)
        dt = dt[dt > 0]
        return float(round(1.0 / np.median(dt), 3)) if len(dt) else None

    @cached_property
    def timing_note(self) -> str | None:
        """A line for the viewers when the run's frame times were not measured (run.json
        ``config.source.timing``): speeds then rest on an assumed frame rate; or when the
        frames are unrelated stills."""
        cfg = self.run_json.get("config")
        src = cfg.get("source") if isinstance(cfg, dict) else None
        if not isinstance(src, dict):
            return None
        if src.get("timing") == "unrelated stills":
            return "unrelated stills: every frame stands alone (no tracks, speeds or motion across frames)"
        if src.get("timing") != "assumed":
            return None
        fps = src.get("fps")
        rate = f"{fps:g} fps" if isinstance(fps, (int, float)) else "a guessed rate"
        return f"frame times assumed ({rate}): the source has none, so speeds are only as right as that rate"


def _resolved(path: Path) -> Path | None:
    try:
        return path.resolve()
    except (OSError, RuntimeError, ValueError):  # symlink loops, NUL bytes
        return None


def read_image(path: str | Path, flags: int | None = None) -> np.ndarray | None:
    """Decoded pixels of an image file (OpenCV's channel order; ``flags`` as for
    ``cv2.imdecode``, default unchanged depth and channels), None for a file that is not a
    decodable image. The viewers log and serve only pixels decoded here, never file bytes."""
    import cv2

    try:
        data = np.fromfile(str(path), np.uint8)
        return cv2.imdecode(data, cv2.IMREAD_UNCHANGED if flags is None else flags) if data.size else None
    except (OSError, ValueError, cv2.error):
        return None


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "<i2", "int16": "<i2",
              "ushort": "<u2", "uint16": "<u2", "int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4",
              "float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8"}


def read_ply_points(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Points ``(N, 3)`` float32 and colours ``(N, 3)`` uint8 (or None) of a binary
    little-endian PLY point cloud (the stereo stage's ``files/stereo/points``)."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise ValueError(f"{path} is not a PLY file")
    header = data[:end].decode("ascii", "replace").splitlines()
    body = data[data.index(b"\n", end) + 1:]
    if not any(line.startswith("format binary_little_endian") for line in header):
        raise ValueError(f"{path}: only binary little-endian PLY is read")
    count, fields, in_vertex = 0, [], False
    for line in header:
        parts = line.split()
        if parts[:1] == ["element"]:
            in_vertex = parts[1] == "vertex"
            if in_vertex:
                count = int(parts[2])
        elif parts[:1] == ["property"] and in_vertex:
            if parts[1] == "list":
                raise ValueError(f"{path}: list properties in vertices are not supported")
            fields.append((parts[2], _PLY_TYPES[parts[1]]))
    v = np.frombuffer(body, np.dtype(fields), count)
    xyz = np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float32)
    names = v.dtype.names
    rgb = np.column_stack([v["red"], v["green"], v["blue"]]).astype(np.uint8) if "red" in names else None
    return xyz, rgb


# ----------------------------------------------------------------- server addresses --
def check_port(port: int | None, what: str = "--port") -> None:
    """InputError unless ``port`` is None or a TCP port (1..65535)."""
    if port is not None and not (isinstance(port, int) and 1 <= port <= 65535):
        raise InputError(f"{what} must be a port between 1 and 65535, got {port}")


def bind_address(host: str) -> str:
    """The IP address a server for ``host`` (a name or an address) listens on; InputError
    when it does not resolve."""
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except (OSError, UnicodeError) as e:
        raise InputError(f"cannot resolve host {host!r}: {getattr(e, 'strerror', None) or e}") from None
    infos = [i for i in infos if i[0] in (socket.AF_INET, socket.AF_INET6)]
    if not infos:
        raise InputError(f"cannot resolve host {host!r} to an IP address")
    infos.sort(key=lambda i: i[0] != socket.AF_INET)  # IPv4 first, as a browser's "localhost"
    return infos[0][4][0]


def url_host(host: str) -> str:
    """``host`` as written in a URL (IPv6 addresses in brackets)."""
    return f"[{host}]" if ":" in host and not host.startswith("[") else host


def _family(host: str) -> int:
    return socket.AF_INET6 if ":" in host else socket.AF_INET


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``host`` now (the OS picks it)."""
    with socket.socket(_family(host)) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def wait_for_port(port: int, host: str = "127.0.0.1", timeout: float = 30.0) -> bool:
    """Whether something listens on ``host:port`` within ``timeout`` s."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if port_open(port, host):
            return True
        time.sleep(0.1)
    return False


def port_open(port: int, host: str = "127.0.0.1") -> bool:
    """Whether something listens on ``host:port`` (a wildcard host asks the loopback)."""
    host = {"0.0.0.0": "127.0.0.1", "::": "::1"}.get(host, host)
    with socket.socket(_family(host)) as s:
        s.settimeout(0.5)
        return s.connect_ex((host, port)) == 0


def server_port(host: str, port: int, what: str = "port", avoid: tuple[int, ...] = ()) -> int:
    """``port`` when a server can listen on it at ``host`` (an IP address, see
    :func:`bind_address`) now, else a free port, said in one line on stderr. InputError for
    a port outside 1..65535 or an address this machine cannot listen on."""
    check_port(port, what)
    err = None
    if port not in avoid:
        with socket.socket(_family(host)) as s:
            # as the servers do (asyncio, Rust's std): a port in TIME_WAIT counts as free
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind((host, port))
                return port
            except OverflowError as e:
                raise InputError(f"{what} must be a port between 1 and 65535, got {port}") from e
            except OSError as e:
                err = e
        if err.errno != errno.EADDRINUSE:
            raise InputError(f"cannot listen on {url_host(host)}:{port}: {err.strerror or err}")
    new = free_port(host)
    while new in avoid:
        new = free_port(host)
    reason = "is busy" if err is not None else "is taken by another server of this viewer"
    print(f"twin: {what} {port} on {host} {reason}; using {new} instead", file=sys.stderr, flush=True)
    return new


# ---------------------------------------------------------------------- ego odometry --
@dataclass
class EgoPose:
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    odometer: float = 0.0  # distance travelled since the first frame, m

    @property
    def translation(self) -> tuple[float, float, float]:
        return (self.x, self.y, 0.0)


@dataclass
class Odometry:
    """Integrates the ego's speed and yaw rate (midpoint rule) into a world pose.
    Frames without speed leave the ego where it is."""

    pose: EgoPose = field(default_factory=EgoPose)
    _last: tuple[float, float, float] | None = None  # timestamp, speed, yaw rate

    def step(self, frame: Frame) -> EgoPose:
        v = frame.ego.speed
        w = frame.ego.yaw_rate
        if self._last is not None:
            t0, v0, w0 = self._last
            dt = max(0.0, frame.timestamp - t0)
            vm = v0 if v is None else (v if v0 is None else 0.5 * (v0 + v))
            wm = w0 if w is None else (w if w0 is None else 0.5 * (w0 + w))
            vm, wm = vm or 0.0, wm or 0.0
            p = self.pose
            heading = p.yaw + 0.5 * wm * dt
            self.pose = EgoPose(p.x + vm * dt * math.cos(heading), p.y + vm * dt * math.sin(heading),
                                p.yaw + wm * dt, p.odometer + abs(vm) * dt)
        self._last = (frame.timestamp, v, w)
        return self.pose


def ego_poses(frames) -> list[EgoPose]:
    odo = Odometry()
    return [odo.step(f) for f in frames]


# the viewers' default eye, in the ego frame: behind, above and a little left of the ego
FOLLOW_EYE = ((-12.0, 5.0, 7.0), (18.0, 0.0, 0.0))  # position, look-at target
LABEL_LIFT = 0.5  # m between a box's top and its label


# ------------------------------------------------------------------------- rotations --
def yaw_quat_xyzw(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


def yaw_quat_wxyz(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def mat_to_quat_xyzw(R: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion of a rotation matrix (Shepperd's method)."""
    m = np.asarray(R, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = (0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = ((m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s)
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = ((m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s)
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = ((m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s)
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return (x / n, y / n, z / n, w / n)


# ---------------------------------------------------------------------------- meshes --
MESH_FOR_CLASS = {"car": "car", "truck": "truck", "bus": "bus", "motorcycle": "motorcycle",
                  "bicycle": "bicycle", "person": "pedestrian", "traffic_light": "traffic_light",
                  "stop_sign": "stop_sign", "cone": "cone"}
MESH_FOR_SIGN = {"stop": "stop_sign", "speed_limit": "speed_limit_sign"}
# point of a fixture mesh that the scene's ``position`` names: traffic-light housing
# centre, sign plate centre (mesh frame, m; see assets/make_meshes.py)
FIXTURE_ANCHORS = {"traffic_light": (-0.25, 0.0, 3.85), "stop_sign": (-0.045, 0.0, 1.825),
                   "speed_limit_sign": (-0.045, 0.0, 1.825)}
# lamp-disc colours of the traffic-light mesh (top to bottom) and the state each shows
_SIGNAL_DISCS = {"red": (235, 20, 20), "yellow": (255, 175, 0), "green": (20, 200, 80)}


def default_mesh_dir() -> Path:
    env = os.environ.get("TWIN_MESHES")
    return Path(env) if env else Path(__file__).resolve().parents[1] / "assets" / "meshes"


@dataclass
class MeshData:
    """Triangle mesh with per-vertex colours, z up, standing on z = 0."""

    vertices: np.ndarray  # (N, 3) float32
    faces: np.ndarray  # (M, 3) uint32
    colors: np.ndarray  # (N, 4) uint8
    normals: np.ndarray | None = None  # (N, 3) float32
    nominal_size: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def tinted(self, rgb: palette.RGB) -> "MeshData":
        """Body panels (the neutral grey of the asset generator) painted ``rgb``."""
        c = self.colors.copy()
        body = np.all(c[:, :3] == np.array(palette.MESH_BODY_GREY, dtype=np.uint8), axis=1)
        c[body, :3] = rgb
        return MeshData(self.vertices, self.faces, c, self.normals, self.nominal_size)

    def signal(self, state: str) -> "MeshData":
        """Traffic-light mesh with only the lamp of ``state`` lit (all dark for off/unknown)."""
        c = self.colors.copy()
        for name, disc in _SIGNAL_DISCS.items():
            sel = np.all(c[:, :3] == np.array(disc, dtype=np.uint8), axis=1)
            if name == state:
                c[sel, :3] = palette.light_color(name)
            else:
                c[sel, :3] = (np.array(disc) * 0.18 + 20).astype(np.uint8)
        return MeshData(self.vertices, self.faces, c, self.normals, self.nominal_size)

    def to_glb(self) -> bytes:
        return write_glb(self.vertices, self.faces, self.colors, self.normals)


_GLTF_DTYPES = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_GLTF_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def read_glb(data: bytes) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Vertices, faces, RGBA uint8 colours and normals of the triangle primitives of a
    binary glTF (node transforms ignored: the asset meshes are stored in place). A small
    reader, so the viewers do not pay for importing a mesh library."""
    magic, _version, _length = struct.unpack_from("<4sII", data, 0)
    if magic != b"glTF":
        raise ValueError("not a binary glTF file")
    off, doc, binary = 12, None, b""
    while off < len(data):
        clen, ctype = struct.unpack_from("<I4s", data, off)
        chunk = data[off + 8: off + 8 + clen]
        if ctype == b"JSON":
            doc = json.loads(chunk)
        elif ctype == b"BIN\x00":
            binary = chunk
        off += 8 + clen
    if doc is None:
        raise ValueError("binary glTF without a JSON chunk")

    def accessor(i: int) -> np.ndarray:
        acc = doc["accessors"][i]
        view = doc["bufferViews"][acc["bufferView"]]
        dt = np.dtype(_GLTF_DTYPES[acc["componentType"]])
        width = _GLTF_WIDTH[acc["type"]]
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        stride = view.get("byteStride", dt.itemsize * width)
        count = acc["count"]
        if stride == dt.itemsize * width:
            arr = np.frombuffer(binary, dt, count * width, start).reshape(count, width)
        else:
            raw = np.frombuffer(binary, np.uint8, stride * (count - 1) + dt.itemsize * width, start)
            arr = np.lib.stride_tricks.as_strided(raw, (count, dt.itemsize * width), (stride, 1)).copy().view(dt)
        return arr.reshape(count, width)

    verts, faces, cols, norms, base = [], [], [], [], 0
    for mesh in doc.get("meshes", []):
        for prim in mesh["primitives"]:
            if prim.get("mode", 4) != 4:
                continue
            v = accessor(prim["attributes"]["POSITION"]).astype(np.float32)
            f = (accessor(prim["indices"]).reshape(-1, 3).astype(np.uint32) if "indices" in prim
                 else np.arange(len(v), dtype=np.uint32).reshape(-1, 3))
            a = prim["attributes"]
            if "COLOR_0" in a:
                c = accessor(a["COLOR_0"])
                if c.dtype != np.uint8:
                    c = np.clip(np.round(c.astype(np.float64) * (255 if c.dtype == np.float32 else 255 / 65535)), 0, 255)
                c = c.astype(np.uint8)
                if c.shape[1] == 3:
                    c = np.column_stack([c, np.full(len(c), 255, np.uint8)])
            else:
                c = np.full((len(v), 4), 200, np.uint8)
            n = accessor(a["NORMAL"]).astype(np.float32) if "NORMAL" in a else None
            verts.append(v)
            faces.append(f + base)
            cols.append(c)
            norms.append(n)
            base += len(v)
    if not verts:
        raise ValueError("binary glTF without triangles")
    normals = np.vstack(norms) if all(n is not None for n in norms) else None
    return np.vstack(verts), np.vstack(faces), np.vstack(cols), normals


def write_glb(vertices: np.ndarray, faces: np.ndarray, colors_rgba: np.ndarray,
              normals: np.ndarray | None = None) -> bytes:
    """A binary glTF with one triangle mesh (positions, normals, vertex colours)."""
    v = np.ascontiguousarray(vertices, np.float32)
    f = np.ascontiguousarray(faces, np.uint32).ravel()
    c = np.ascontiguousarray(colors_rgba, np.uint8)
    parts = [(f.tobytes(), 34963), (v.tobytes(), 34962), (c.tobytes(), 34962)]
    if normals is not None:
        parts.append((np.ascontiguousarray(normals, np.float32).tobytes(), 34962))
    views, blob = [], b""
    for raw, target in parts:
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(raw), "target": target})
        blob += raw + b"\x00" * (-len(raw) % 4)
    accessors = [
        {"bufferView": 0, "componentType": 5125, "count": int(f.size), "type": "SCALAR"},
        {"bufferView": 1, "componentType": 5126, "count": len(v), "type": "VEC3",
         "min": v.min(axis=0).tolist(), "max": v.max(axis=0).tolist()},
        {"bufferView": 2, "componentType": 5121, "normalized": True, "count": len(c), "type": "VEC4"},
    ]
    attributes = {"POSITION": 1, "COLOR_0": 2}
    if normals is not None:
        accessors.append({"bufferView": 3, "componentType": 5126, "count": len(v), "type": "VEC3"})
        attributes["NORMAL"] = 3
    doc = {"asset": {"version": "2.0", "generator": "twin.viewer"}, "scene": 0, "scenes": [{"nodes": [0]}],
           "nodes": [{"mesh": 0}], "meshes": [{"primitives": [{"attributes": attributes, "indices": 0, "mode": 4}]}],
           "materials": [], "buffers": [{"byteLength": len(blob)}], "bufferViews": views, "accessors": accessors}
    del doc["materials"]
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    total = 12 + 8 + len(js) + 8 + len(blob)
    return (struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<I4s", len(js), b"JSON") + js
            + struct.pack("<I4s", len(blob), b"BIN\x00") + blob)


class MeshLibrary:
    """The class meshes of ``assets/meshes`` (manifest + GLB); absent meshes give None,
    so viewers fall back to boxes."""

    def __init__(self, folder: str | Path | None = None) -> None:
        self.folder = Path(folder) if folder else default_mesh_dir()
        self._cache: dict[str, MeshData | None] = {}
        try:
            self.manifest = json.loads((self.folder / "manifest.json").read_text()).get("classes", {})
        except (OSError, json.JSONDecodeError):
            self.manifest = {}

    @property
    def available(self) -> bool:
        return bool(self.manifest)

    def nominal_size(self, name: str) -> tuple[float, float, float] | None:
        entry = self.manifest.get(name)
        return tuple(entry["size"]) if entry and "size" in entry else None

    def get(self, name: str | None) -> MeshData | None:
        if name is None:
            return None
        if name not in self._cache:
            self._cache[name] = self._load(name)
        return self._cache[name]

    def _load(self, name: str) -> MeshData | None:
        entry = self.manifest.get(name)
        if not entry:
            return None
        path = self.folder / entry.get("file", f"{name}.glb")
        if not path.is_file():
            return None
        try:
            v, f, c, n = read_glb(path.read_bytes())
        except (ValueError, KeyError, IndexError, struct.error):
            return None
        if n is None:  # flat normals from the faces (the asset meshes share no vertices)
            fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
            n = np.zeros_like(v)
            np.add.at(n, f.ravel(), np.repeat(fn, 3, axis=0))
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        return MeshData(v, f, c, n.astype(np.float32), tuple(entry.get("size", (1, 1, 1))))


def mesh_for(obj: Object) -> str | None:
    return MESH_FOR_CLASS.get(obj.cls)


@dataclass
class Placement:
    """Pose of a mesh instance in the ego frame."""

    translation: tuple[float, float, float]
    yaw: float
    scale: tuple[float, float, float]


def object_size(obj: Object, nominal: tuple[float, float, float] | None) -> tuple[float, float, float]:
    if obj.size is not None and all(s > 0 for s in obj.size):
        return tuple(obj.size)
    return nominal or (1.0, 1.0, 1.0)


def object_placement(obj: Object, nominal: tuple[float, float, float] | None) -> Placement | None:
    """Mesh pose for an object: the mesh (origin at its ground centre) stretched to the
    object's box, yawed, standing on the bottom face of the box."""
    if obj.center is None:
        return None
    L, W, H = object_size(obj, nominal)
    n = nominal or (L, W, H)
    cx, cy, cz = obj.center
    return Placement((cx, cy, cz - H / 2), obj.yaw or 0.0, (L / n[0], W / n[1], H / n[2]))


def fixture_placement(mesh: str, position: list[float] | None) -> Placement | None:
    """Pose of a traffic-light or sign mesh whose anchor (housing / plate centre) sits at
    ``position``; the pole is stretched so the mesh still stands on the ground. They face
    the ego (-x) unrotated."""
    if position is None:
        return None
    ax, ay, az = FIXTURE_ANCHORS.get(mesh, (0.0, 0.0, 0.0))
    px, py, pz = position
    sz = min(3.0, max(0.3, pz / az)) if az > 0 and pz > 0 else 1.0
    return Placement((px - ax, py - ay, pz - az * sz), 0.0, (1.0, 1.0, sz))


def box_corners(center, size, yaw) -> np.ndarray:
    """The 8 corners of a yawed box, (8, 3)."""
    L, W, H = size
    s = np.array([[sx, sy, sz] for sx in (-0.5, 0.5) for sy in (-0.5, 0.5) for sz in (-0.5, 0.5)])
    return (s * [L, W, H]) @ rot_z(yaw).T + np.asarray(center)


# -------------------------------------------------------------------- derived pieces --
def is_moving(obj: Object, threshold: float = 0.5) -> bool:
    if obj.motion in ("parked", "stopped"):
        return False
    speed = obj.speed if obj.speed is not None else (
        float(np.hypot(obj.velocity[0], obj.velocity[1])) if obj.velocity is not None else None)
    return obj.motion == "moving" or (speed is not None and speed > threshold)


def velocity_arrow(obj: Object, horizon: float = 1.0) -> tuple[np.ndarray, np.ndarray] | None:
    """Origin (top centre of the box) and vector (where the object is in ``horizon`` s)."""
    if obj.center is None or not is_moving(obj):
        return None
    if obj.velocity is not None:
        v = np.array([obj.velocity[0], obj.velocity[1], 0.0])
    elif obj.speed is not None:
        yaw = obj.yaw or 0.0
        v = obj.speed * np.array([math.cos(yaw), math.sin(yaw), 0.0])
    else:
        return None
    if not np.linalg.norm(v) > 0.05:
        return None
    h = obj.size[2] if obj.size else 1.5
    origin = np.array([obj.center[0], obj.center[1], obj.center[2] + h / 2 + 0.25])
    return origin, v * horizon


BLINK_PERIOD = 0.7  # s; indicators flash at ~1.4 Hz


def indicator_lit(t: float) -> bool:
    """Indicator lamps are on for the first half of each blink period."""
    return ((t + 1e-6) / BLINK_PERIOD) % 1.0 < 0.5


LAMP_SLOTS = ("brake_left", "brake_right", "rear_left", "rear_right", "front_left", "front_right")


def lamp_offsets(size: tuple[float, float, float]) -> dict[str, tuple[float, float, float]]:
    """Lamp positions in the object frame (origin at the box centre)."""
    L, W, H = size
    zb = -H / 2 + min(0.9, 0.55 * H)  # brake lamps about waist height
    zi = -H / 2 + min(0.8, 0.5 * H)
    x_r, x_f, y = -L / 2 - 0.06, L / 2 + 0.06, W / 2
    return {"brake_left": (x_r, 0.3 * y, zb), "brake_right": (x_r, -0.3 * y, zb),
            "rear_left": (x_r, 0.85 * y, zi), "rear_right": (x_r, -0.85 * y, zi),
            "front_left": (x_f, 0.85 * y, zi), "front_right": (x_f, -0.85 * y, zi)}


def lamps_lit(obj: Object, t: float) -> dict[str, bool]:
    """Which lamp slots are lit now (brake on; indicators blinking)."""
    brake = obj.brake == "on"
    blink = indicator_lit(t)
    left = blink and obj.indicator in ("left", "hazard")
    right = blink and obj.indicator in ("right", "hazard")
    return {"brake_left": brake, "brake_right": brake, "rear_left": left, "front_left": left,
            "rear_right": right, "front_right": right}


def lamp_cubes(obj: Object, t: float, nominal=None) -> list[tuple[np.ndarray, palette.RGB]]:
    """Lit lamps of a vehicle as (ego-frame centre, colour)."""
    if obj.cls not in MOTOR_VEHICLES or obj.center is None:
        return []
    size = object_size(obj, nominal)
    R = rot_z(obj.yaw or 0.0)
    offs = lamp_offsets(size)
    out = []
    for slot, lit in lamps_lit(obj, t).items():
        if lit:
            c = palette.BRAKE_LIT if slot.startswith("brake") else palette.INDICATOR_LIT
            out.append((R @ np.array(offs[slot]) + np.asarray(obj.center), c))
    return out


def lamp_size(obj_cls: str) -> float:
    return 0.16 if obj_cls == "motorcycle" else 0.3


def object_label(obj: Object, units: str = DEFAULT_UNITS) -> str:
    """Class, track id and speed (in ``units``, :mod:`twin.units`) or else the motion state;
    "carried" where the detector missed it and its box was carried by the image."""
    tid = f"#{obj.track_id}" if obj.track_id is not None else "#?"
    parts = [f"{obj.cls} {tid}"]
    if obj.speed is not None:
        parts.append(speed_text(obj.speed, units))
    elif obj.motion != "unknown":
        parts.append(obj.motion)
    if obj.carried:
        parts.append("(carried)")
    return " ".join(parts)


ARROW_GLYPHS = {"left": " ←", "right": " →", "straight": " ↑"}


def light_label(tl) -> str:
    s = f"light {tl.state}{ARROW_GLYPHS.get(tl.arrow, '')}"
    if tl.flashing:
        s += " (flashing)"
    if tl.track_id is not None:
        s += f" #{tl.track_id}"
    return s


def sign_label(sign) -> str:
    if sign.kind == "speed_limit":
        v = f"{sign.value:g}" if sign.value is not None else "?"
        unit = f" {sign.unit}" if sign.unit != "unknown" else ""
        return f"speed limit {v}{unit}"
    if sign.kind == "stop":
        return "STOP"
    return sign.text or sign.kind.replace("_", " ")


def object_info(obj: Object, units: str = DEFAULT_UNITS) -> str:
    """Markdown for the info panel; the speed in ``units``."""
    def fmt(v, unit=""):
        if v is None:
            return "–"
        if isinstance(v, (list, tuple)):
            return "(" + ", ".join(f"{x:.2f}" for x in v) + ")" + unit
        return f"{v:.2f}{unit}" if isinstance(v, float) else f"{v}{unit}"

    speed = None if obj.speed is None else to_units(obj.speed, units)
    rows = [("class", f"{obj.cls}" + (f" / {obj.subclass}" if obj.subclass != "unknown" else "")),
            ("track", fmt(obj.track_id)), ("score", fmt(obj.score)),
            ("centre", fmt(obj.center, " m")), ("size", fmt(obj.size, " m")),
            ("yaw", fmt(obj.yaw, " rad")), ("speed", fmt(speed, f" {speed_label(units)}")),
            ("motion", obj.motion), ("brake", obj.brake), ("indicator", obj.indicator),
            ("3D confidence", fmt(obj.confidence))]
    if obj.center is not None:
        rows.insert(4, ("distance", fmt(float(np.hypot(obj.center[0], obj.center[1])), " m")))
    return "\n".join(f"- **{k}**: {v}" for k, v in rows)


# lanes ---------------------------------------------------------------------------------
DOUBLE_OFFSET = 0.12  # m either side of the centre line


def resample_polyline(points: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Polyline resampled every ``step`` m; returns points and their arc length."""
    seg = np.linalg.norm(np.diff(points[:, :2], axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return points[:1], s[:1]
    ss = np.unique(np.concatenate([np.arange(0.0, s[-1], step), [s[-1]]]))
    pts = np.column_stack([np.interp(ss, s, points[:, k]) for k in range(3)])
    return pts, ss


def offset_polyline(points: np.ndarray, d: float) -> np.ndarray:
    """The polyline moved ``d`` m to its left (in the ground plane)."""
    if len(points) < 2:
        return points
    t = np.gradient(points[:, :2], axis=0)
    n = np.linalg.norm(t, axis=1, keepdims=True)
    t = t / np.where(n > 0, n, 1)
    normal = np.column_stack([-t[:, 1], t[:, 0], np.zeros(len(t))])
    return points + d * normal


def dash_strips(points: np.ndarray, station0: float) -> list[np.ndarray]:
    """Cut a polyline into dashes. ``station0`` is the world arc length of its first point,
    so the paint stays put on the road while the ego drives along."""
    pts, s = resample_polyline(points, 0.5)
    if len(pts) < 2:
        return []
    first = math.floor((station0 + s[0]) / DASH_PERIOD) * DASH_PERIOD - station0
    strips = []
    a = first
    while a < s[-1]:
        b = a + DASH_LENGTH
        lo, hi = max(a, s[0]), min(b, s[-1])
        if hi - lo > 0.2:
            ss = np.concatenate([[lo], s[(s > lo) & (s < hi)], [hi]])
            strips.append(np.column_stack([np.interp(ss, s, pts[:, k]) for k in range(3)]))
        a += DASH_PERIOD
    return strips


def lane_strips(lane: Lane, odometer: float = 0.0) -> list[np.ndarray]:
    """Polylines to draw for a lane line: one for solid, two for double, dashes for dashed."""
    pts = np.asarray(lane.points, dtype=np.float64).reshape(-1, 3)
    if len(pts) < 2:
        return []
    if lane.style == "double":
        return [offset_polyline(pts, DOUBLE_OFFSET), offset_polyline(pts, -DOUBLE_OFFSET)]
    if lane.style == "dashed":
        return dash_strips(pts, odometer + float(pts[0, 0]))
    return [pts]


def ribbon(strip: np.ndarray, width: float, z: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """A flat ribbon (vertices, triangle faces) of ``width`` m along a polyline."""
    strip = np.asarray(strip, dtype=np.float64)
    left = offset_polyline(strip, width / 2)
    right = offset_polyline(strip, -width / 2)
    n = len(strip)
    v = np.empty((2 * n, 3))
    v[0::2], v[1::2] = left, right
    v[:, 2] = z
    i = np.arange(n - 1) * 2
    f = np.concatenate([np.column_stack([i, i + 1, i + 2]), np.column_stack([i + 1, i + 3, i + 2])])
    return v.astype(np.float32), f.astype(np.uint32)


def _boundary(points: np.ndarray, xs: np.ndarray, lead: float = 4.0) -> np.ndarray:
    """A lane line's y at ``xs``: along its points where seen, straight on backwards with
    the heading of its first ``lead`` metres, NaN beyond its far end."""
    p = points[np.argsort(points[:, 0], kind="stable")]
    x, y = p[:, 0], p[:, 1]
    out = np.interp(xs, x, y)
    k = max(1, int(np.searchsorted(x, x[0] + lead)))
    k = min(k, len(x) - 1)
    slope = (y[k] - y[0]) / max(x[k] - x[0], 1e-6)
    near = xs < x[0]
    out[near] = y[0] + slope * (xs[near] - x[0])
    out[xs > x[-1]] = np.nan
    return out


def lane_band(left: np.ndarray | None, right: np.ndarray | None, *, margin: float = 0.0, z: float = 0.005,
              behind: float = 12.0, width: float = 3.6, n: int = 40) -> tuple[np.ndarray, np.ndarray] | None:
    """A flat mesh between two lane lines (``(N, 3)`` ego-frame points, either may be
    None), following both: where one ends the other carries on at the width last measured
    between them; a missing side is ``width`` away from the other; ``behind`` metres
    behind the ego along the first metres' heading (lines are seen from a few metres ahead
    only, so the ego does not float in front of its road); widened by ``margin`` a side."""
    have = [p for p in (left, right) if p is not None and len(p) >= 2]
    if not have:
        return None
    x_far = max(float(p[:, 0].max()) for p in have)
    if x_far <= -behind + 1.0:
        return None
    xs = np.linspace(-behind, x_far, n)
    yl = _boundary(left, xs) if left is not None and len(left) >= 2 else np.full(n, np.nan)
    yr = _boundary(right, xs) if right is not None and len(right) >= 2 else np.full(n, np.nan)
    both = np.isfinite(yl) & np.isfinite(yr)
    if both.any():
        w = float(yl[both][-1] - yr[both][-1])
        if w <= 0.5:  # crossing or merging lines make no road between them
            return None
    else:
        w = width
    yl = np.where(np.isfinite(yl), yl, yr + w)
    yr = np.where(np.isfinite(yr), yr, yl - w)
    v = np.empty((2 * n, 3))
    v[0::2] = np.column_stack([xs, yl + margin, np.full(n, z)])
    v[1::2] = np.column_stack([xs, yr - margin, np.full(n, z)])
    i = np.arange(n - 1) * 2
    f = np.concatenate([np.column_stack([i, i + 1, i + 2]), np.column_stack([i + 1, i + 3, i + 2])])
    return v.astype(np.float32), f.astype(np.uint32)


def lead_label(lead, units: str = DEFAULT_UNITS) -> str:
    """One line on the lead (``twin.schema.Lead``): what, how far, how fast it closes (in ``units``)."""
    if lead is None:
        return "no lead"
    who = f"{lead.cls} #{lead.track_id}" if lead.track_id is not None else lead.cls
    out = f"lead {who} at {lead.distance:.1f} m"
    if lead.closing_speed is not None:
        out += f" · closing {speed_text(lead.closing_speed, units, signed=True)}"
    if lead.ttc is not None:
        out += f" · TTC {lead.ttc:.1f} s"
    return out


def _points(lane: Lane) -> np.ndarray:
    return np.asarray(lane.points, dtype=np.float64).reshape(-1, 3)


def road_surface(lanes: list[Lane], margin: float = 0.6, z: float = 0.005,
                 behind: float = 12.0) -> tuple[np.ndarray, np.ndarray] | None:
    """The road between its leftmost and rightmost lane lines (``margin`` beyond), following
    them over their whole range (:func:`lane_band`); one line alone bounds a road one lane
    wide on the ego's side of it."""
    usable = [_points(lane) for lane in lanes if len(lane.points) >= 2]
    if not usable:
        return None
    at = [float(np.interp(8.0, p[np.argsort(p[:, 0]), 0], p[np.argsort(p[:, 0]), 1])) for p in usable]
    left, right = usable[int(np.argmax(at))], usable[int(np.argmin(at))]
    if len(usable) == 1:
        left, right = (left, None) if at[0] > 0 else (None, right)
    return lane_band(left, right, margin=margin, z=z, behind=behind)


def ego_lane_surface(lanes: list[Lane], z: float = 0.01,
                     behind: float = 12.0) -> tuple[np.ndarray, np.ndarray] | None:
    """The ego's lane: between the ``ego_left`` and ``ego_right`` lines (one of them and a
    lane width where only one is seen)."""
    side = {lane.side: _points(lane) for lane in lanes if lane.side in ("ego_left", "ego_right") and len(lane.points) >= 2}
    if not side:
        return None
    return lane_band(side.get("ego_left"), side.get("ego_right"), z=z, behind=behind)


# markings ------------------------------------------------------------------------------
def marking_polygons(m: Marking) -> list[np.ndarray]:
    """The painted polygons ``(K, 3)`` of a road marking in the ego frame, as
    :mod:`twin.marking_shapes` shapes them; an arrow whose direction is not known is drawn as
    its footprint (``length`` by ``width``), there being no shape to draw."""
    if m.kind == "arrow" and m.arrow not in marking_shapes.ARROWS:
        h, w = m.length / 2, m.width / 2
        polys = [np.array([(-h, -w), (h, -w), (h, w), (-h, w)])]
    else:
        polys = marking_shapes.shape(m.kind, m.arrow, m.width, m.style)
    return marking_shapes.to_ego(polys, m.position, m.heading)


def marking_label(m: Marking) -> str:
    """Where an arrow points ("left arrow", "straight & right arrow"); empty for stop lines
    and crosswalks, whose shape says what they are."""
    return f"{m.arrow.replace('_', ' & ')} arrow" if m.kind == "arrow" else ""


# pedestrians ---------------------------------------------------------------------------
KEYPOINT_ID = {n: i for i, n in enumerate(COCO_KEYPOINTS)}
SKELETON_SCORE = 0.3  # keypoints scored lower are not drawn


def confident_keypoints(keypoints: list[Keypoint], space: str = "xyz",
                        min_score: float = SKELETON_SCORE) -> dict[int, list[float]]:
    """COCO index -> position (``xyz`` or ``uv``) of the keypoints sure enough to draw."""
    pos = {}
    for k in keypoints:
        val = k.xyz if space == "xyz" else k.uv
        if val is not None and k.score >= min_score and k.name in KEYPOINT_ID:
            pos[KEYPOINT_ID[k.name]] = val
    return pos


def skeleton_segments(keypoints: list[Keypoint], space: str = "xyz", min_score: float = SKELETON_SCORE) -> np.ndarray:
    """Bones of a COCO skeleton as ``(N, 2, D)`` segments between confident keypoints
    (D = 3 for ``xyz``, 2 for ``uv``)."""
    pos = confident_keypoints(keypoints, space, min_score)
    segs = [(pos[a], pos[b]) for a, b in COCO_SKELETON if a in pos and b in pos]
    d = 3 if space == "xyz" else 2
    return np.asarray(segs, dtype=np.float64).reshape(-1, 2, d)


def posed(obj: Object, min_bones: int = 6) -> bool:
    """Whether ``obj``'s skeleton is known well enough (``min_bones`` confident bones in 3D)
    to be drawn instead of the stock pedestrian mesh."""
    return bool(obj.keypoints) and len(skeleton_segments(obj.keypoints, "xyz")) >= min_bones
