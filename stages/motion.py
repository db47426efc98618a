"""Motion stage: moving / parked / stopped per track, with the direction of motion.

Evidence, per track, over a sliding window of ``window`` seconds:

- **the track's world positions**: the raw lifted ground positions of the track's
  detections (not the tracker's smoothed state, whose errors are correlated in time),
  carried into a world frame dead-reckoned from the ego motion (the source's, or the ego
  stage's estimate), each with the lifting covariance of :func:`stages.track.measurement_cov`
  (long along the viewing ray, growing with range). Boxes cut by the image border are left
  out: their bottom edge and one side are not the object's, so their positions slide as
  the object leaves the image.
- **the residual flow** (when the flow stage ran and the object has a depth): the box's
  flow against the static-world prediction, as a metric world displacement over the frame
  pair (:func:`stages.flow.box_motion`), i.e. a direct velocity measurement with its
  covariance. It is what decides early (a new track has no history yet) and near (where
  flow is precise). A flow measurement that contradicts a track with enough history (an
  occluder in the box) is dropped.

Both enter one weighted least-squares fit of a constant world velocity (positions at
their times, flow velocities as they are); its speed ``s`` and significance ``m =
sqrt(vᵀ C⁻¹ v)`` make a sequential test with hysteresis in time: a track at rest turns
**moving** when ``s > on`` and ``m > sigmas_on``, a moving one comes to rest when
``s < off`` or ``m < sigmas_off`` (class thresholds: vehicles, people and bikes move at
different speeds). At rest, a track that was moving is **stopped** (e.g. in traffic),
one that never moved **parked**; people and bikes at rest are always "stopped". Because
the test is on world velocity, a slow car ahead driving with the ego (tiny image motion)
is moving, and a parked car passing by (large image motion) is parked.

Direction: in the image ``θ = atan2(−v_r, u_r)`` of the residual flow (the report's
formula, up positive); in 3D the heading of the world velocity, written as the object's
``yaw`` while it moves.

Without ego motion and flow the state stays "unknown".

Convention: world velocities in m/s, expressed in the current ego axes (x forward, y
left); angles rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from twin.geometry import Camera
from twin.stage import Context, Stage, StageConfig

from .flow import BoxMotion, EgoMotion, box_motion, flow_result
from .track import measurement_cov

VEHICLES = {"car", "truck", "bus", "motorcycle"}
SLOW = {"person", "bicycle"}  # at rest they are "stopped", never "parked"


@dataclass
class MotionConfig(StageConfig):
    window: float = 1.0  # s of history in the velocity fit
    min_measurements: int = 3  # positions before a track without flow evidence gets a state
    vehicle_on: float = 2.0  # m/s: a vehicle at rest turns moving above this ...
    vehicle_off: float = 1.4  # ... and a moving one comes to rest below this
    slow_on: float = 0.7  # the same for people and bikes
    slow_off: float = 0.45
    sigmas_on: float = 2.0  # significance of the speed to turn moving
    sigmas_off: float = 1.0  # ... below which a moving track comes to rest
    range_sigma: float = 0.05  # relative range noise of lifted positions (as the tracker's)
    use_flow: bool = True  # use the flow stage's residual flow when it ran
    flow_gate: float = 3.0  # Mahalanobis distance beyond which a flow velocity contradicts the track
    flow_rel_sigma: float = 0.3  # relative error of flow displacements (depth, shape, textureless bodies)
    max_gap: float = 1.0  # s: history older than this when a track reappears is dropped
    prior_dof: float = 4.0  # weight (degrees of freedom) of the nominal noise against the fit's residuals


@dataclass
class TrackMotion:
    """What the stage remembers of one track."""

    cls: str
    positions: list = field(default_factory=list)  # (t, xy (2,), cov (2, 2)) in the world frame
    flows: list = field(default_factory=list)  # (t, v (2,), cov (2, 2)) world velocities from flow
    state: str | None = None  # None (undecided), "moving", "rest"
    was_moving: bool = False
    last_seen: float = 0.0
    direction: float | None = None  # image direction θ of the last residual flow, rad
    fit: "Fit | None" = None  # the last velocity fit


@dataclass
class Fit:
    v: np.ndarray  # world velocity (2,)
    cov: np.ndarray  # (2, 2)
    n_pos: int
    n_flow: int

    @property
    def speed(self) -> float:
        return float(np.hypot(*self.v))

    @property
    def significance(self) -> float:
        try:
            return float(math.sqrt(max(self.v @ np.linalg.solve(self.cov, self.v), 0.0)))
        except np.linalg.LinAlgError:
            return 0.0


def rot2(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s], [s, c]])


def fit_velocity(t: float, positions: list, flows: list = (), prior_dof: float | None = None) -> Fit | None:
    """Weighted least squares of ``p(τ) = p0 + v·(τ − t)`` to world positions and direct
    velocity measurements; None when the velocity is not determined.

    With ``prior_dof`` the covariance is scaled by the a-posteriori variance factor
    ``(ν0 + χ²) / (ν0 + dof)``: the nominal noise with the weight of ``ν0`` degrees of
    freedom, the fit's own residuals with theirs (precise boxes give a confident test,
    jittery ones a cautious one)."""
    if not positions and not flows:
        return None
    if not positions:  # velocity measurements only
        W = sum(np.linalg.inv(C) for _, _, C in flows)
        cov = np.linalg.inv(W)
        return Fit(cov @ sum(np.linalg.inv(C) @ v for _, v, C in flows), cov, 0, len(flows))
    A = np.zeros((4, 4))
    y = np.zeros(4)
    for ti, p, C in positions:
        W = np.linalg.inv(C)
        H = np.hstack((np.eye(2), np.eye(2) * (ti - t)))
        A += H.T @ W @ H
        y += H.T @ W @ p
    for _, v, C in flows:
        W = np.linalg.inv(C)
        A[2:, 2:] += W
        y[2:] += W @ v
    try:
        cov = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(cov)) or np.linalg.cond(A) > 1e14:
        return None
    x = cov @ y
    C = cov[2:, 2:]
    if prior_dof is not None:
        chi2 = 0.0
        for ti, p, Cp in positions:
            r = p - x[:2] - x[2:] * (ti - t)
            chi2 += float(r @ np.linalg.solve(Cp, r))
        for _, v, Cf in flows:
            r = v - x[2:]
            chi2 += float(r @ np.linalg.solve(Cf, r))
        dof = max(2 * len(positions) + 2 * len(flows) - 4, 0)
        C = C * (prior_dof + chi2) / (prior_dof + dof)
    return Fit(x[2:], C, len(positions), len(flows))


def decide(state: str | None, fit: Fit, on: float, off: float, k_on: float, k_off: float) -> str:
    """One step of the hysteresis test: "moving" or "rest"."""
    s, m = fit.speed, fit.significance
    if state == "moving":
        return "rest" if (s < off or m < k_off) else "moving"
    return "moving" if (s > on and m > k_on) else "rest"


def label(tm: TrackMotion) -> str:
    if tm.state is None:
        return "unknown"
    if tm.state == "moving":
        return "moving"
    if tm.was_moving or tm.cls in SLOW:
        return "stopped"
    return "parked"


def visible_face_depth(camera: Camera, center: list, size: list | None, yaw: float | None) -> float | None:
    """Camera depth of the visible surface of a road-aligned box: the centre's depth less
    the distance from the centre to the box side along the viewing ray."""
    c = np.asarray(center, np.float64)
    z_c = float(camera.ego_to_cam(c)[0, 2])
    if not z_c > 0.5:
        return None
    if not size:
        return z_c
    d = c[:2] - camera.t[:2]
    bearing = math.atan2(d[1], d[0]) - (yaw or 0.0)
    cb, sb = abs(math.cos(bearing)), abs(math.sin(bearing))
    l2, w2 = size[0] / 2, size[1] / 2
    to_side = min(l2 / cb if cb > 1e-6 else math.inf, w2 / sb if sb > 1e-6 else math.inf)
    ray = d / max(float(np.linalg.norm(d)), 1e-6)
    fwd = camera.R.T @ np.array([ray[0], ray[1], 0.0])  # ray direction in camera axes (level)
    return max(z_c - to_side * float(fwd[2]), 0.5 * z_c)


def _key(box: dict) -> tuple:
    return tuple(round(float(box[k]), 3) for k in ("x1", "y1", "x2", "y2"))


def pre_track_objects(ctx: Context) -> list[dict]:
    """The raw (unfiltered) lifted positions of this frame: the lift stage's objects.

    The classifier's noise model is that of ground-plane lifting; stereo-refined positions
    (the stereo stage's fragment) made parked cars look moving on synthetic sequences
    (state accuracy 0.62 against 0.73), so they are not used here until the model covers
    them."""
    return ctx.outputs.get("lift", {}).get("objects", [])


class MotionClassifier:
    """The per-track state machine (pure of I/O; the stage feeds it)."""

    def __init__(self, cfg: MotionConfig) -> None:
        self.cfg = cfg
        self.tracks: dict[int, TrackMotion] = {}
        self.pose = np.zeros(3)  # world x, y, heading of the ego
        self.last_time: float | None = None
        self.world_ok = False

    # -- ego pose -----------------------------------------------------------------------
    def advance(self, timestamp: float, ego: dict | None) -> float:
        """Dead-reckon the ego pose to ``timestamp``; returns dt (0 on the first frame)."""
        dt = 0.0 if self.last_time is None else max(timestamp - self.last_time, 0.0)
        self.last_time = timestamp
        ego = ego or {}
        v, w = ego.get("speed"), ego.get("yaw_rate")
        if v is None or w is None:
            if dt > 0 or self.world_ok:
                # the world frame is lost: positions before and after cannot be compared
                for tm in self.tracks.values():
                    tm.positions.clear()
            self.world_ok = False
            return dt
        if dt > 0:
            x, y, psi = self.pose
            mid = psi + w * dt / 2
            self.pose = np.array([x + v * dt * math.cos(mid), y + v * dt * math.sin(mid), psi + w * dt])
        self.world_ok = True
        return dt

    def to_world(self, xy: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        R = rot2(float(self.pose[2]))
        return self.pose[:2] + R @ xy, R @ cov @ R.T

    # -- per frame ----------------------------------------------------------------------
    def thresholds(self, cls: str) -> tuple[float, float]:
        c = self.cfg
        return (c.slow_on, c.slow_off) if cls in SLOW else (c.vehicle_on, c.vehicle_off)

    def update(self, track_id: int, cls: str, t: float, xy: np.ndarray | None, cov: np.ndarray | None,
               flow_v: tuple[np.ndarray, np.ndarray] | None = None, direction: float | None = None) -> TrackMotion:
        """Add one frame's evidence for a track (``xy``/``cov``: raw ego-frame ground
        position, None to add none; ``flow_v``: world velocity and covariance in ego axes)
        and run the test."""
        c = self.cfg
        tm = self.tracks.get(track_id)
        if tm is None:
            tm = self.tracks[track_id] = TrackMotion(cls)
        elif t - tm.last_seen > c.max_gap:
            tm.positions.clear()
            tm.flows.clear()
        tm.cls, tm.last_seen = cls, t
        if direction is not None:
            tm.direction = direction
        horizon = t - c.window + 1e-6
        tm.positions = [p for p in tm.positions if p[0] > horizon]
        tm.flows = [f for f in tm.flows if f[0] > horizon]
        if xy is not None and self.world_ok:
            tm.positions.append((t, *self.to_world(np.asarray(xy, np.float64), np.asarray(cov, np.float64))))
        if flow_v is not None and self.world_ok:
            R = rot2(float(self.pose[2]))
            v, C = R @ flow_v[0], R @ flow_v[1] @ R.T
            ref = fit_velocity(t, tm.positions, tm.flows) if len(tm.positions) >= 2 else None
            consistent = True
            if ref is not None:
                dv = v - ref.v
                S = C + ref.cov
                consistent = float(dv @ np.linalg.solve(S, dv)) <= c.flow_gate**2
            if consistent:
                tm.flows.append((t, v, C))
        if len(tm.positions) < c.min_measurements and not tm.flows:
            return tm
        fit = fit_velocity(t, tm.positions, tm.flows, c.prior_dof)
        if fit is None:
            return tm
        on, off = self.thresholds(cls)
        tm.state = decide(tm.state, fit, on, off, c.sigmas_on, c.sigmas_off)
        tm.was_moving |= tm.state == "moving"
        tm.fit = fit
        return tm

    def prune(self, t: float) -> None:
        self.tracks = {k: v for k, v in self.tracks.items() if t - v.last_seen <= self.cfg.max_gap * 3}

    def heading(self, tm: TrackMotion) -> float | None:
        """Direction of the world velocity in the current ego axes."""
        fit = tm.fit
        if fit is None or tm.state != "moving":
            return None
        v = rot2(-float(self.pose[2])) @ fit.v
        return float(math.atan2(v[1], v[0]))

    def state(self) -> dict:
        return {"tracks": self.tracks, "pose": self.pose, "last_time": self.last_time, "world_ok": self.world_ok}

    def load(self, s: dict | None) -> None:
        s = s or {}
        self.tracks = dict(s.get("tracks", {}))
        self.pose = np.asarray(s.get("pose", np.zeros(3)), np.float64)
        self.last_time = s.get("last_time")
        self.world_ok = bool(s.get("world_ok", False))


def flow_velocity(bm: BoxMotion, camera: Camera, dt: float) -> tuple[np.ndarray, np.ndarray] | None:
    """World velocity (ego axes, m/s) and covariance from a box's flow displacement."""
    if bm is None or bm.displacement is None or not dt > 0:
        return None
    return bm.displacement / dt, bm.displacement_cov / dt**2 + np.eye(2) * 1e-4


class Motion(Stage):
    """Moving / parked / stopped per track from world velocity over time and residual flow, with direction."""

    name = "motion"
    Config = MotionConfig
    requires = ("track",)
    after = ("flow", "ego")
    stateful = True

    def __init__(self, config: MotionConfig | None = None) -> None:
        super().__init__(config)
        self.classifier = MotionClassifier(self.config)
        self.last: dict[int, BoxMotion] = {}

    def process(self, ctx: Context) -> dict:
        c = self.config
        cam = ctx.calib.camera
        ego = ctx.get("ego") or ctx.frame.ego
        t = ctx.frame.timestamp
        dt = self.classifier.advance(t, ego)
        objects = [dict(o) for o in ctx.get("objects", [])]
        raw = {_key(o["box"]): o for o in pre_track_objects(ctx) if o.get("box") and o.get("center")}
        fr = flow_result(ctx) if c.use_flow else None
        motion = None
        if fr is not None and ego and ego.get("speed") is not None and ego.get("yaw_rate") is not None and dt > 0:
            motion = EgoMotion.from_ego(cam, dt, ego["speed"], ego["yaw_rate"])
        origin = cam.t[:2]
        self.last = {}
        for o in objects:
            tid = o.get("track_id")
            if tid is None or o.get("box") is None:
                continue
            r = raw.get(_key(o["box"]), o)
            xy = cov = None
            if r.get("center") is not None and not r.get("truncated"):
                xy = np.asarray(r["center"][:2], np.float64)
                cov = measurement_cov(xy, origin, c.range_sigma, r.get("confidence", 1.0))
            flow_v, direction = None, None
            if fr is not None:
                box = [o["box"][k] for k in ("x1", "y1", "x2", "y2")]
                depth = cuboid = None
                if o.get("center") is not None:
                    if o.get("size"):
                        cuboid = (o["center"], o["size"], o.get("yaw") or 0.0)
                    else:
                        depth = visible_face_depth(cam, o["center"], None, None)
                bm = box_motion(fr.flow, fr.scale, box, cam, fr.ego.mean, fr.F, motion, depth, cuboid,
                                c.flow_rel_sigma)
                if bm is not None:
                    self.last[tid] = bm
                    direction = bm.direction
                    if not o.get("truncated"):
                        flow_v = flow_velocity(bm, cam, dt)
            tm = self.classifier.update(tid, o["cls"], t, xy, cov, flow_v, direction)
            o["motion"] = label(tm)
            h = self.classifier.heading(tm)
            if h is not None and o["cls"] in VEHICLES | SLOW:
                o["yaw"] = round(h, 4)
        self.classifier.prune(t)
        if ctx.frame.load_image is not None:
            ctx.debug("motion", lambda: draw_motion(ctx.frame.image, objects, self.last))
        return {"objects": objects}

    def state_dict(self) -> dict:
        return self.classifier.state()

    def load_state(self, state: dict | None) -> None:
        self.classifier.load(state)


STATE_COLORS = {"moving": (0, 200, 255), "parked": (255, 160, 0), "stopped": (0, 0, 255), "unknown": (160, 160, 160)}


def draw_motion(image: np.ndarray, objects: list[dict], flows: dict[int, BoxMotion], arrow_scale: float = 4.0
                ) -> np.ndarray:
    """Boxes coloured by state (moving orange, parked blue, stopped red, unknown grey),
    the residual flow of each box as a thin arrow (×``arrow_scale``) from its centre and
    the direction of motion θ of moving objects as a thick unit arrow."""
    import cv2

    out = image.copy()
    for o in objects:
        b = o.get("box")
        if not b:
            continue
        x1, y1, x2, y2 = (int(round(b[k])) for k in ("x1", "y1", "x2", "y2"))
        state = o.get("motion", "unknown")
        col = STATE_COLORS.get(state, STATE_COLORS["unknown"])
        cv2.rectangle(out, (x1, y1), (x2, y2), col, 2)
        cx, cy = (x1 + x2) // 2, (y1 + y2) // 2
        bm = flows.get(o.get("track_id"))
        if bm is not None:
            r = bm.residual if bm.residual is not None else bm.relative_flow
            cv2.arrowedLine(out, (cx, cy), (int(round(cx + arrow_scale * r[0])), int(round(cy + arrow_scale * r[1]))),
                            (255, 255, 255), 1, cv2.LINE_AA, tipLength=0.25)
            if state == "moving" and bm.direction is not None:
                L = max(12, (x2 - x1) // 2)
                th = bm.direction
                end = (int(round(cx + L * math.cos(th))), int(round(cy - L * math.sin(th))))
                cv2.arrowedLine(out, (cx, cy), end, col, 2, cv2.LINE_AA, tipLength=0.3)
        cv2.putText(out, state[0].upper(), (x1, max(y1 - 3, 9)), cv2.FONT_HERSHEY_SIMPLEX, 0.4, col, 1, cv2.LINE_AA)
    return out
