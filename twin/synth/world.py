"""The synthetic scenario: a road and its actors as pure functions of (seed, time).

Everything here is closed-form in the frame time ``t = index / FPS``: no state is carried
from one frame to the next, so any frame can be produced on its own and long sequences
cost the same per frame as short ones.

Road coordinates: ``s`` is the arc length along the ego lane centre (the reference line),
``d`` the lateral offset from it, positive to the left, metres. The road has constant
curvature ``k`` (0 for a straight road), so the road seen from the ego, which always drives
on its lane centre tangent to it, is the same rigid picture at every ``s``: only the
paint, the texture and the actors slide along it. Right-hand traffic, the ego in the
rightmost lane (``d`` from right to left)::

    grass | sidewalk | kerb | parking strip | ego lane | left lane(s) | shoulder | kerb | grass
          -7.45     -4.45  -4.25          -1.75      1.75         yellow line

Ground truth is expressed in the ego frame of each frame (see :mod:`twin.geometry`).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

from .. import marking_shapes as marks
from .. import schema
from ..calib import Calibration
from ..geometry import Camera, Intrinsics, rot_z, transform
from ..vocab import DASH_LENGTH, DASH_PERIOD
from . import mesh as meshes
from .sign_art import sign_text

GENERATOR_VERSION = "1.0.0"
FPS = 10.0
CAMERA_HEIGHT = 1.65
CAMERA_PITCH = 0.02  # rad, optical axis tilted down (twin.geometry mounting convention)
BASELINE = 0.54
EGO_SPEED = 10.0

LANE_WIDTH = 3.5
PAINT_WIDTH = 0.15
RIGHT_LINE = -LANE_WIDTH / 2
KERB_RIGHT = -4.25  # inner edge of the right kerb (end of the parking strip)
KERB_WIDTH = 0.2
SIDEWALK_WIDTH = 3.0
LEFT_SHOULDER = 0.6
PED_D = -6.0
CONE_D = RIGHT_LINE - 0.45  # a row of cones just right of the ego lane
SIGN_D = -4.8
LIGHT_POLE_D = -5.0

BLOCK = 150.0  # the roadside furniture repeats every BLOCK metres
PARK_SLOTS = (8.0, 20.5, 80.0, 92.5, 105.0, 117.5, 130.0, 142.5)
SPEED_SIGN_AT, PED_AT, STOP_SIGN_AT, LIGHT_AT, BUMP_SIGN_AT = 38.0, 44.0, 54.0, 70.0, 110.0
LIGHT_CYCLE = (("red", 4.0), ("green", 4.0), ("yellow", 1.5))
BLINK_HZ = 1.5

RENDER_BEHIND, RENDER_AHEAD = 20.0, 160.0  # actors kept in the scene state (m of s)
TRUTH_RANGE = 80.0  # m, farther objects are drawn but not listed in the truth
MIN_BOX_AREA = 20.0  # px², smaller projections are not listed
MIN_VISIBLE_PX = 12  # with a label image: actors hidden behind others down to this are not listed
SPEED_VALUES = {"mph": (25, 30, 35, 40, 45, 50, 55), "km/h": (30, 40, 50, 60, 70, 80)}

# BGR body colours; the scripted actors avoid red bodies so lamp tests stay unambiguous.
PALETTE = {
    "white": (232, 234, 236), "silver": (182, 184, 186), "grey": (115, 118, 120),
    "black": (38, 36, 34), "dark_blue": (105, 52, 30), "light_blue": (190, 150, 100),
    "dark_green": (62, 92, 44), "beige": (150, 182, 200), "red": (42, 40, 180),
    "maroon": (40, 32, 110),
}
NON_RED = ("white", "silver", "grey", "black", "dark_blue", "light_blue", "dark_green", "beige")
BUS_COLOURS = ((228, 230, 230), (40, 170, 250), (150, 95, 40), (60, 120, 225))
CAR_TYPES = ("sedan", "hatchback", "suv", "van")


@dataclass(frozen=True)
class Preset:
    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float


PRESETS = {
    "small": Preset("small", 640, 360, 500.0, 500.0, 322.5, 178.0),
    "kitti": Preset("kitti", 1242, 375, 721.5, 721.5, 609.6, 172.9),
}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown synth preset {name!r}; choose from {', '.join(PRESETS)}") from None


def calibration(preset: str | Preset) -> Calibration:
    """The rig of a preset: the left camera 1.65 m up, pitched down, and the stereo baseline."""
    p = get_preset(preset) if isinstance(preset, str) else preset
    intr = Intrinsics(p.fx, p.fy, p.cx, p.cy, p.width, p.height)
    return Calibration(Camera.mounted(intr, CAMERA_HEIGHT, pitch=CAMERA_PITCH), baseline=BASELINE)


def right_camera(calib: Calibration) -> Camera:
    """The right camera of the rectified pair: the left one moved ``baseline`` along camera +x."""
    cam = calib.camera
    return Camera(cam.intrinsics, cam.T_ego_cam @ transform(np.eye(3), [calib.baseline, 0.0, 0.0]))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


# ----------------------------------------------------------------------------- road


@dataclass(frozen=True)
class LaneLine:
    id: int
    d: float
    color: str
    style: str
    side: str


@dataclass(frozen=True)
class Road:
    curvature: float = 0.0  # 1/m, positive turning left
    lanes_left: int = 1  # same-direction lanes left of the ego lane

    @property
    def yellow_d(self) -> float:
        return -RIGHT_LINE + LANE_WIDTH * self.lanes_left

    def lines(self) -> tuple[LaneLine, ...]:
        out = [LaneLine(0, RIGHT_LINE, "white", "solid", "ego_right")]
        for i in range(self.lanes_left):
            out.append(LaneLine(i + 1, -RIGHT_LINE + LANE_WIDTH * i, "white", "dashed",
                                "ego_left" if i == 0 else "other"))
        out.append(LaneLine(self.lanes_left + 1, self.yellow_d, "yellow", "solid", "other"))
        return tuple(out)

    def to_ego(self, ds, d):
        """Ego-frame ``x, y`` and heading of road point ``(s_ego + ds, d)``."""
        ds = np.asarray(ds, dtype=np.float64)
        d = np.asarray(d, dtype=np.float64)
        k = self.curvature
        if abs(k) < 1e-12:
            return ds, d + 0.0 * ds, 0.0 * ds
        psi = k * ds
        x = np.sin(psi) / k - d * np.sin(psi)
        y = (1.0 - np.cos(psi)) / k + d * np.cos(psi)
        return x, y, psi

    def from_ego(self, x, y):
        """Road coordinates ``(ds, d)`` of ego-frame ground points (inverse of :meth:`to_ego`)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        k = self.curvature
        if abs(k) < 1e-12:
            return x.copy(), y.copy()
        R = 1.0 / k
        phi = np.arctan2(R * x, R * (R - y))
        return R * phi, R - math.copysign(1.0, R) * np.hypot(x, y - R)


def dash_painted(s: float) -> bool:
    """Whether arc length ``s`` lies on a dash of the dashed lines."""
    return (s % DASH_PERIOD) < DASH_LENGTH


# ----------------------------------------------------------------------------- motion


@dataclass(frozen=True)
class Kinematics:
    """Motion along the road with piecewise-constant acceleration.

    ``knots`` are ``(t, s, v, a)``: from time ``t`` on (until the next knot) the actor at
    ``s`` with speed ``v`` accelerates at ``a``.
    """

    knots: tuple[tuple[float, float, float, float], ...]

    @classmethod
    def plan(cls, s0: float, v0: float, phases: tuple = ()) -> "Kinematics":
        """``phases``: ``(t_start, accel, v_limit)``; each accelerates until the next phase
        or until the speed reaches ``v_limit``, then holds it."""
        knots: list[tuple[float, float, float, float]] = []
        t, s, v, a, lim = 0.0, float(s0), float(v0), 0.0, float(v0)
        bounds = [(float(p[0]), float(p[1]), float(p[2])) for p in phases] + [(math.inf, 0.0, 0.0)]
        for t_next, a_next, lim_next in bounds:
            if a != 0.0:
                tau = (lim - v) / a
                if 0 <= tau < t_next - t:
                    knots.append((t, s, v, a))
                    s, v, t = s + v * tau + 0.5 * a * tau * tau, lim, t + tau
                    a = 0.0
            knots.append((t, s, v, a))
            if math.isinf(t_next):
                break
            dt = t_next - t
            s, v, t = s + v * dt + 0.5 * a * dt * dt, v + a * dt, t_next
            a, lim = a_next, lim_next
        return cls(tuple(knots))

    def at(self, t: float) -> tuple[float, float, float]:
        """``(s, v, a)`` at time ``t``."""
        i = max(0, bisect.bisect_right([k[0] for k in self.knots], t) - 1)
        t0, s0, v0, a = self.knots[i]
        dt = t - t0
        return s0 + v0 * dt + 0.5 * a * dt * dt, max(0.0, v0 + a * dt), a


# ----------------------------------------------------------------------------- actors


@dataclass(frozen=True)
class VehicleSpec:
    track_id: int
    cls: str  # car / truck / bus
    subclass: str
    color: tuple[int, int, int]
    d: float
    kin: Kinematics | None = None  # None: parked at ``s``
    s: float = 0.0
    indicator: str = "none"  # none / left / right / hazard (blinking at BLINK_HZ)
    blink_phase: float = 0.0


@dataclass(frozen=True)
class PedestrianSpec:
    track_id: int
    s: float  # position at the block's reference time
    d: float
    speed: float  # signed, along +s; 0 standing
    t_ref: float
    height: float
    colors: tuple  # shirt, trousers, skin, hair (BGR)
    phase: float = 0.0


@dataclass(frozen=True)
class LightSpec:
    track_id: int
    s: float
    t_ref: float
    phase: float


@dataclass(frozen=True)
class SignSpec:
    track_id: int
    s: float
    kind: str  # stop / speed_limit / speed_bump
    value: int | None
    unit: str


@dataclass(frozen=True)
class MarkingSpec:
    track_id: int
    s: float  # anchor along the road, m
    d: float  # anchor across the road, m (left positive)
    kind: str  # twin.schema.MarkingKind
    arrow: str = "none"
    width: float = LANE_WIDTH  # across the road, m (stop lines and crosswalks)
    style: str = "none"  # a crosswalk's: twin.marking_shapes.CROSSWALK_STYLES


@dataclass(frozen=True)
class ConeSpec:
    track_id: int
    s: float
    d: float


@dataclass(frozen=True)
class Instance:
    """One actor at one time, placed in the ego frame; what rendering and truth both need."""

    kind: str  # vehicle / person / light / sign / cone
    track_id: int
    position: np.ndarray  # model origin (on the ground) in the ego frame
    yaw: float  # heading in the ego frame
    mesh: meshes.Mesh | None = None
    lamps: frozenset = frozenset()  # lit lamp tags
    joints: dict | None = None  # person: model-frame joint positions
    colors: tuple = ()
    info: dict = field(default_factory=dict)  # truth attributes

    @property
    def R(self) -> np.ndarray:
        return rot_z(self.yaw)

    def to_ego(self, p_model: np.ndarray) -> np.ndarray:
        return np.atleast_2d(np.asarray(p_model, dtype=np.float64)) @ self.R.T + self.position


@dataclass(frozen=True)
class SceneState:
    index: int
    t: float
    ego_s: float
    ego_heading: float  # world heading, rad (for the distant horizon)
    ego_speed: float
    ego_yaw_rate: float
    instances: tuple[Instance, ...]

    def find(self, track_id: int) -> Instance | None:
        return next((i for i in self.instances if i.track_id == track_id), None)


# ----------------------------------------------------------------------------- scenario


def _entropy(seed: int) -> int:
    return int(seed) % (1 << 63)


class Scenario:
    """The seeded world. ``state(index)`` places every actor near the ego at frame
    ``index``; ``truth(state)`` turns it into the schema's :class:`~twin.schema.Frame`.

    Scripted actors (track ids): 1 lead car in the ego lane (left indicator blinking),
    2 braking car in the left lane (brakes at 1.2 s, halts, moves on at 6.5 s), 3 box truck
    in the left lane, 4 bus in the ego lane behind the lead car, 5 car in the far-left lane
    (only on three-lane roads). Roadside furniture repeats every ``BLOCK`` m with ids
    ``100 * (block + 2) + slot``: parked vehicles (slots 0-7), pedestrian (10), speed-limit
    sign (20), stop sign (21), traffic light (30) and, with ``cones``, a row of traffic
    cones at the ego lane's right edge (40-44; drawn from a random stream of their own, so
    the rest of the world is the same with or without them). With ``markings``, paint on the
    road (50-59, a stream of their own too): a stop line at the stop sign, a stop line and a
    crosswalk before the traffic light (two lines across the road in mph worlds, as in the
    US; bars along it otherwise), and an arrow in each lane of the ego's direction 12 and 30
    m before that stop line.
    """

    def __init__(self, seed: int = 0, preset: str = "small", cones: bool = False, markings: bool = False):
        self.seed = int(seed)
        self.cones = bool(cones)
        self.markings = bool(markings)
        self.preset = get_preset(preset)
        self.calibration = calibration(self.preset)
        self.camera = self.calibration.camera
        rng = np.random.default_rng([_entropy(seed), 1])
        k = 0.0 if rng.random() < 0.4 else float(rng.choice([-1.0, 1.0]) * rng.uniform(1 / 2000, 1 / 450))
        self.road = Road(curvature=k, lanes_left=int(rng.integers(1, 3)))
        self.unit = "mph" if rng.random() < 0.5 else "km/h"
        self.first_limit = int(rng.choice(SPEED_VALUES[self.unit][2:5]))

        def colour(names=NON_RED):
            return PALETTE[str(rng.choice(names))]

        lead_v = 10.4 + rng.uniform(-0.15, 0.15)
        self.movers: list[VehicleSpec] = [
            VehicleSpec(1, "car", str(rng.choice(["sedan", "hatchback", "suv"])), colour(), 0.0,
                        Kinematics.plan(18.0 + rng.uniform(-1, 1), lead_v),
                        indicator="left", blink_phase=float(rng.random())),
            VehicleSpec(2, "car", str(rng.choice(["sedan", "hatchback", "suv"])), colour(), LANE_WIDTH,
                        Kinematics.plan(30.0 + rng.uniform(-1, 1), 10.0,
                                        ((1.2, -2.5, 0.0), (6.5, 2.0, 9.0)))),
            VehicleSpec(3, "truck", "box_truck", colour(("white", "silver", "beige")), LANE_WIDTH,
                        Kinematics.plan(64.0 + rng.uniform(-2, 2), 9.0)),
            VehicleSpec(4, "bus", "city_bus", BUS_COLOURS[int(rng.integers(len(BUS_COLOURS)))], 0.0,
                        Kinematics.plan(46.0 + rng.uniform(-2, 2), lead_v)),
        ]
        if self.road.lanes_left == 2:
            self.movers.append(VehicleSpec(5, "car", str(rng.choice(CAR_TYPES)), colour(tuple(PALETTE)),
                                           2 * LANE_WIDTH, Kinematics.plan(14.0 + rng.uniform(-2, 2), 12.0)))
        self._blocks: dict[int, tuple] = {}
        self._paint: dict[int, tuple[MarkingSpec, ...]] = {}

    # -- furniture -------------------------------------------------------------

    def block(self, b: int) -> tuple:
        """Parked vehicles, signs, traffic light and pedestrian of block ``b`` (cached)."""
        if b in self._blocks:
            return self._blocks[b]
        rng = np.random.default_rng([_entropy(self.seed), 2, b + (1 << 20)])
        base = b * BLOCK
        t_ref = base / EGO_SPEED
        tid = 100 * (b + 2)
        items: list = []
        for j, off in enumerate(PARK_SLOTS):
            present = rng.random() < 0.7
            cls_roll = rng.random()
            sub = str(rng.choice(CAR_TYPES))
            col = PALETTE[str(rng.choice(tuple(PALETTE)))]
            jitter = rng.uniform(-1.0, 1.0)
            hazard = rng.random() < 0.08
            if b == 0 and j < 2:  # always something parked right ahead of the start
                present, cls_roll, hazard = True, 0.5, False
                sub = ("van", "hatchback")[j]  # low car in front of the signs
            if not present:
                continue
            if cls_roll < 0.12:
                cls, sub = "truck", "box_truck"
            else:
                cls = "car"
            width = meshes.vehicle_dims(sub)[1]
            items.append(VehicleSpec(tid + j, cls, sub, col, KERB_RIGHT + 0.25 + width / 2,
                                     s=base + off + jitter, indicator="hazard" if hazard else "none",
                                     blink_phase=float(rng.random())))
        values = SPEED_VALUES[self.unit]
        value = self.first_limit if b == 0 else int(rng.choice(values))
        j1, j2 = rng.uniform(-1.0, 1.0, 2)
        items.append(SignSpec(tid + 20, base + SPEED_SIGN_AT + (0 if b == 0 else j1), "speed_limit",
                              value, self.unit))
        items.append(SignSpec(tid + 21, base + STOP_SIGN_AT + (0 if b == 0 else j2), "stop", None, "unknown"))
        items.append(SignSpec(tid + 22, base + BUMP_SIGN_AT, "speed_bump", None, self.unit))
        phase = 3.5 if b == 0 else 3.5 + rng.uniform(-1.0, 1.0)
        items.append(LightSpec(tid + 30, base + LIGHT_AT, t_ref, phase))
        mode = 0 if b == 0 else int(rng.integers(3))  # 0 walking along, 1 towards the ego, 2 standing
        speed = (1.3 + rng.uniform(-0.15, 0.15)) * (1, -1, 0)[mode]
        skin = ((140, 180, 225), (95, 135, 190), (60, 90, 140), (120, 160, 210))[int(rng.integers(4))]
        shirt = ((40, 40, 170), (170, 110, 40), (60, 150, 60), (200, 200, 200), (40, 160, 220),
                 (120, 60, 120))[int(rng.integers(6))]
        trousers = ((80, 50, 30), (40, 40, 40), (110, 110, 115), (40, 60, 90))[int(rng.integers(4))]
        hair = ((20, 25, 35), (40, 70, 110), (30, 30, 30))[int(rng.integers(3))]
        items.append(PedestrianSpec(tid + 10, base + PED_AT + (rng.uniform(-1, 1) if b else 0.0),
                                    PED_D + rng.uniform(-0.4, 0.4), float(speed), t_ref,
                                    float(rng.uniform(1.62, 1.86)), (shirt, trousers, skin, hair),
                                    float(rng.random())))
        if self.cones:
            crng = np.random.default_rng([_entropy(self.seed), 3, b + (1 << 20)])
            start = base + (26.0 if b == 0 else crng.uniform(24.0, 46.0))
            gap = crng.uniform(2.5, 4.0)
            for j in range(int(crng.integers(3, 6))):
                items.append(ConeSpec(tid + 40 + j, start + j * gap, CONE_D + crng.uniform(-0.15, 0.15)))
        out = tuple(items)
        if len(self._blocks) > 16:
            self._blocks.pop(next(iter(self._blocks)))
        self._blocks[b] = out
        return out

    def paint(self, b: int) -> tuple[MarkingSpec, ...]:
        """The road markings of block ``b`` (none without ``markings``; cached)."""
        if not self.markings:
            return ()
        if b not in self._paint:
            rng = np.random.default_rng([_entropy(self.seed), 4, b + (1 << 20)])
            base, tid = b * BLOCK, 100 * (b + 2) + 50
            right, left = RIGHT_LINE, self.road.yellow_d  # the ego's side of the road
            across, mid = left - right, (left + right) / 2
            stop = base + LIGHT_AT - 6.0
            items = [MarkingSpec(tid, base + STOP_SIGN_AT + 1.0, mid, "stop_line", width=across),
                     MarkingSpec(tid + 1, stop, mid, "stop_line", width=across),
                     MarkingSpec(tid + 2, stop + 0.5 + marks.STRIPE_LENGTH / 2 + 1.0,
                                 (left + KERB_RIGHT) / 2, "crosswalk", width=left - KERB_RIGHT,
                                 style="lines" if self.unit == "mph" else "bars")]
            lanes = self.road.lanes_left + 1
            for j, back in enumerate((12.0, 30.0)):
                for lane in range(lanes):
                    if lane == 0:
                        arrow = ("straight", "straight_right", "right")[int(rng.integers(3))]
                    elif lane == lanes - 1:
                        arrow = ("straight", "straight_left", "left")[int(rng.integers(3))]
                    else:
                        arrow = "straight"
                    items.append(MarkingSpec(tid + 3 + j * lanes + lane, stop - back - marks.ARROW_LENGTH / 2,
                                             lane * LANE_WIDTH, "arrow", arrow))
            if len(self._paint) > 16:
                self._paint.pop(next(iter(self._paint)))
            self._paint[b] = tuple(items)
        return self._paint[b]

    def paint_near(self, s_e: float) -> list[MarkingSpec]:
        """The road markings of the blocks around arc length ``s_e``."""
        b0 = math.floor(s_e / BLOCK)
        return [m for b in range(b0 - 1, b0 + 3) for m in self.paint(b)]

    # -- per-frame state ---------------------------------------------------------

    def light_state(self, spec: LightSpec, t: float) -> str:
        total = sum(d for _, d in LIGHT_CYCLE)
        tau = (t - spec.t_ref + spec.phase) % total
        for name, dur in LIGHT_CYCLE:
            if tau < dur:
                return name
            tau -= dur
        return LIGHT_CYCLE[-1][0]

    def state(self, index: int) -> SceneState:
        t = index / FPS
        s_e = EGO_SPEED * t
        road = self.road
        k = road.curvature
        b0 = math.floor(s_e / BLOCK)
        specs: list = list(self.movers)
        for b in range(b0 - 1, b0 + 3):
            specs.extend(self.block(b))
        out: list[Instance] = []
        for spec in specs:
            inst = self._place(spec, t, s_e)
            if inst is not None:
                out.append(inst)
        return SceneState(index, t, s_e, k * s_e, EGO_SPEED, k * EGO_SPEED, tuple(out))

    def _pose(self, s: float, d: float, s_e: float):
        ds = s - s_e
        if not -RENDER_BEHIND < ds < RENDER_AHEAD:
            return None
        x, y, psi = self.road.to_ego(ds, d)
        return np.array([float(x), float(y), 0.0]), float(psi)

    def _place(self, spec, t: float, s_e: float) -> Instance | None:
        k = self.road.curvature
        if isinstance(spec, VehicleSpec):
            if spec.kin is None:
                s, v, a = spec.s, 0.0, 0.0
            else:
                s, v, a = spec.kin.at(t)
            pose = self._pose(s, spec.d, s_e)
            if pose is None:
                return None
            pos, psi = pose
            speed = v * (1.0 - k * spec.d)
            lamps = set()
            braking = spec.kin is not None and (a < -0.05 or v < 0.05)
            if braking:
                lamps.add("brake")
            blink_on = ((BLINK_HZ * t + spec.blink_phase) % 1.0) < 0.5
            if blink_on and spec.indicator in ("left", "hazard"):
                lamps.add("ind_left")
            if blink_on and spec.indicator in ("right", "hazard"):
                lamps.add("ind_right")
            motion = "parked" if spec.kin is None else ("stopped" if v < 0.05 else "moving")
            info = dict(cls=spec.cls, subclass=spec.subclass, speed=speed, motion=motion,
                        brake="on" if braking else "off", indicator=spec.indicator)
            return Instance("vehicle", spec.track_id, pos, psi, meshes.vehicle_mesh(spec.subclass, spec.color),
                            frozenset(lamps), info=info)
        if isinstance(spec, PedestrianSpec):
            walked = spec.speed * (t - spec.t_ref)
            pose = self._pose(spec.s + walked, spec.d, s_e)
            if pose is None:
                return None
            pos, psi = pose
            if spec.speed > 0:
                yaw = psi
            elif spec.speed < 0:
                yaw = psi + math.pi
            else:
                yaw = psi + math.pi / 2  # standing, facing the road
            walking = spec.speed != 0
            phase = 2 * math.pi * (abs(walked) / meshes.STRIDE + spec.phase) if walking else 0.0
            joints = meshes.pedestrian_joints(spec.height, phase, walking)
            info = dict(cls="person", subclass="pedestrian", speed=abs(spec.speed) * (1.0 - k * spec.d),
                        motion="moving" if walking else "stopped", brake="unknown", indicator="unknown",
                        height=spec.height)
            return Instance("person", spec.track_id, pos, _wrap(yaw), None, frozenset(), joints,
                            spec.colors, info)
        if isinstance(spec, LightSpec):
            pose = self._pose(spec.s, LIGHT_POLE_D, s_e)
            if pose is None:
                return None
            state = self.light_state(spec, t)
            return Instance("light", spec.track_id, pose[0], pose[1], meshes.traffic_light_mesh(-LIGHT_POLE_D),
                            frozenset({f"tl_{state}"}), info=dict(state=state))
        if isinstance(spec, SignSpec):
            pose = self._pose(spec.s, SIGN_D, s_e)
            if pose is None:
                return None
            return Instance("sign", spec.track_id, pose[0], pose[1], meshes.sign_mesh(spec.kind, spec.value, spec.unit),
                            info=dict(kind=spec.kind, value=spec.value, unit=spec.unit))
        if isinstance(spec, ConeSpec):
            pose = self._pose(spec.s, spec.d, s_e)
            if pose is None:
                return None
            return Instance("cone", spec.track_id, pose[0], pose[1], meshes.cone_mesh(),
                            info=dict(cls="cone", subclass="traffic_cone", speed=0.0, motion="parked",
                                      brake="unknown", indicator="unknown"))
        raise TypeError(spec)

    # -- truth -------------------------------------------------------------------

    def schema_camera(self) -> schema.CameraInfo:
        k = self.camera.intrinsics
        return schema.CameraInfo(
            intrinsics=schema.IntrinsicsInfo(fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy, width=k.width,
                                         height=k.height, dist=list(k.dist)),
            T_ego_cam=self.camera.T_ego_cam.round(12).tolist(), baseline=self.calibration.baseline)

    def lanes(self) -> list[schema.Lane]:
        """Lane-line truth; the same in every frame (the road is rigid around the ego)."""
        if getattr(self, "_lanes", None) is None:
            self._lanes = self._lane_truth()
        return [lane.model_copy(deep=True) for lane in self._lanes]

    def _lane_truth(self) -> list[schema.Lane]:
        ds = np.arange(3.0, 60.0, 2.0)
        out = []
        for line in self.road.lines():
            x, y, _ = self.road.to_ego(ds, line.d)
            c2, c1, c0 = np.polyfit(x, y, 2)
            pts = [[_r(a, 4), _r(b, 4), 0.0] for a, b in zip(x, y)]
            out.append(schema.Lane(id=line.id, points=pts, color=line.color, style=line.style,
                                   side=line.side, confidence=1.0,
                                   coeffs=[_r(c0, 6), _r(c1, 8), _r(c2, 10)]))
        return out

    def truth(self, state: SceneState, image: str | None = None,
              visible: dict[int, int] | None = None) -> schema.Frame:
        """The schema frame of ``state`` seen by the left camera. ``visible`` (track id ->
        unoccluded pixels, from :meth:`Renderer.render` with labels) drops hidden actors."""
        cam = self.camera
        W, H = cam.intrinsics.width, cam.intrinsics.height
        objects, lights, signs = [], [], []
        for inst in state.instances:
            if inst.kind == "person":
                raw = meshes.figure_box(inst, cam)
                lo, hi = meshes.figure_bounds(inst)
            else:
                group = {"vehicle": "body", "cone": "body", "light": "housing", "sign": "plate"}[inst.kind]
                raw = meshes.mesh_box(inst.mesh, inst, cam, group)
                lo, hi = inst.mesh.bounds(group)
            if raw is None or (visible is not None and visible.get(inst.track_id, 0) < MIN_VISIBLE_PX):
                continue
            center = inst.to_ego((lo + hi) / 2)[0]
            if math.hypot(center[0], center[1]) > TRUTH_RANGE or cam.ego_to_cam(center)[0, 2] <= 0.5:
                continue
            x1, y1, x2, y2 = raw
            box = (max(x1, 0.0), max(y1, 0.0), min(x2, W - 1.0), min(y2, H - 1.0))
            if box[2] - box[0] < 1.0 or box[3] - box[1] < 1.0 or \
                    (box[2] - box[0]) * (box[3] - box[1]) < MIN_BOX_AREA:
                continue
            truncated = x1 < 0 or y1 < 0 or x2 > W - 1 or y2 > H - 1
            b2d = schema.Box2D(x1=_r(box[0], 3), y1=_r(box[1], 3), x2=_r(box[2], 3), y2=_r(box[3], 3))
            pos = [_r(v, 4) for v in center]
            info = inst.info
            if inst.kind in ("vehicle", "person", "cone"):
                size = hi - lo
                speed = info["speed"]
                vel = [speed * math.cos(inst.yaw), speed * math.sin(inst.yaw), 0.0]
                kps = meshes.keypoints(inst, cam) if inst.kind == "person" else []
                objects.append(schema.Object(
                    track_id=inst.track_id, cls=info["cls"], subclass=info["subclass"], score=1.0, box=b2d,
                    truncated=truncated, center=pos, size=[_r(v, 4) for v in size], yaw=_r(inst.yaw, 6),
                    velocity=[_r(v, 4) for v in vel], speed=_r(speed, 4), motion=info["motion"],
                    brake=info["brake"], indicator=info["indicator"], confidence=1.0, keypoints=kps))
            elif inst.kind == "light":
                lights.append(schema.TrafficLight(track_id=inst.track_id, score=1.0, box=b2d, position=pos,
                                                  state=info["state"], arrow="none", facing="front"))
            else:
                text = sign_text(info["kind"], info["value"], info["unit"])
                signs.append(schema.Sign(track_id=inst.track_id, kind=info["kind"],
                                         value=None if info["value"] is None else float(info["value"]),
                                         unit=info["unit"], text=text, score=1.0, box=b2d, position=pos))
        key = lambda o: o.track_id  # noqa: E731
        return schema.Frame(
            index=state.index, timestamp=_r(state.t, 6), image=image, camera=self.schema_camera(),
            ego=schema.EgoState(speed=_r(state.ego_speed, 6), yaw_rate=_r(state.ego_yaw_rate, 8), source="synthetic"),
            lanes=self.lanes(), objects=sorted(objects, key=key), traffic_lights=sorted(lights, key=key),
            signs=sorted(signs, key=key), markings=self._marking_truth(state), stages=["synth"])

    def _marking_truth(self, state: SceneState) -> list[schema.Marking]:
        """The markings on the road ahead in the image (their anchor or far end), up to ``TRUTH_RANGE``."""
        cam = self.camera
        k = cam.intrinsics
        out = []
        for m in self.paint_near(state.ego_s):
            ds = m.s - state.ego_s
            if not 0.0 < ds < TRUTH_RANGE:
                continue
            length, width = marks.footprint(m.kind, m.arrow, m.width, m.style)
            x, y, psi = (float(v) for v in self.road.to_ego(ds, m.d))
            ends = np.column_stack(self.road.to_ego(np.array([ds, ds + length / 2]), m.d)[:2] + (np.zeros(2),))
            uv, front = cam.project_ego(ends)  # the anchor, or the far end where the near part is out of view
            if not np.any(front & (0 <= uv[:, 0]) & (uv[:, 0] < k.width) & (0 <= uv[:, 1]) & (uv[:, 1] < k.height)):
                continue
            out.append(schema.Marking(track_id=m.track_id, kind=m.kind, arrow=m.arrow, style=m.style,
                                      position=[_r(x, 4), _r(y, 4), 0.0],
                                      length=_r(length, 4), width=_r(width, 4), heading=_r(psi, 6)))
        return out


def _r(v: float, nd: int) -> float:
    r = round(float(v), nd)
    return 0.0 if r == 0 else r
