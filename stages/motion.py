"""Motion stage: moving / parked / stopped per track, with the direction of motion.

Evidence, per track, over a sliding window of ``window`` seconds:

- **the track's world positions**: the raw lifted ground positions of the track's
  detections (not the tracker's smoothed state, whose errors are correlated in time),
  carried into a world frame dead-reckoned from the ego motion (the source's, or the ego
  stage's estimate; a frame or two without one keep the last), each with the
  frame-to-frame noise of :func:`stages.track.measurement_cov` (long along the viewing
  ray, growing with range). Boxes cut by the image border are left out: their bottom edge
  and one side are not the object's, so their positions slide as the object leaves the
  image.
- **the residual flow** (when the flow stage ran and the object has a depth): the flow
  at the corners in the box (:func:`stages.box_flow.box_tracks`; dense flow where there are
  too few) against the static-world prediction, as a metric world displacement over the
  frame pair (:func:`stages.flow.box_motion`), i.e. a direct velocity measurement with its
  covariance. It is what decides early (a new track has no history yet) and near (where
  flow is precise). A flow velocity that contradicts the positions (an occluder in the
  box) is dropped; it is tested against the positions alone, since flow errors repeat
  from frame to frame and would confirm themselves.

Both enter one weighted least-squares fit of a constant world velocity (positions at
their times, flow velocities as they are, ``n`` of them counting as ``n / (1 + ρ(n − 1))``
independent ones: ``flow_correlation``). Then the error that no number of frames
averages away: **the range scale of lifting**. A class size prior that does not fit the
object (a van lifted as a car, a short person) puts every position, and every flow depth,
a relative ``ε`` too far, so an object at rest appears to move at ``−ε·v_cam``, along
the ego's own motion (:func:`scale_cov`; measured on KITTI tracking labels: 5.5 % rms
per car track, 6 % per pedestrian, vans 23 % too near). ``scale_sigma`` enters the fit's
covariance as it would for an object at rest, and a car at rest turns moving only on the
velocity that a scale error within ``[−scale_near, scale_far]`` does not explain
(:func:`unexplained_velocity`: the one car prior covers vans and SUVs, which are taller,
and few lower cars); a moving one comes to rest on its fitted velocity (a car slowing
down stays moving until it is nearly still).

The speed ``s`` and its significance ``m = s / σ`` (``σ`` along the velocity:
:func:`speed_significance`) make a sequential test with hysteresis in time: a track at
rest turns **moving** when ``s > on`` and ``m > sigmas_on``, a moving one comes to rest
when ``s < off`` or ``m < sigmas_off`` (class thresholds: vehicles, people and bikes move
at different speeds). At rest, a track that was moving is **stopped** (e.g. in
traffic), one that never moved **parked**; people and bikes at rest are always
"stopped". Because the test is on world velocity, a slow car ahead driving with the ego
(tiny image motion) is moving, and a parked car passing by (large image motion) is
parked. What lifting from size priors cannot tell apart is an object at rest from one
moving slowly along the ego's direction: with the ego at 10 m/s, a car ahead setting off
or first seen at under about 5 m/s, reads as at rest, and so does a pedestrian walking
along at 1.3 m/s whose height is a few per cent under the prior (lifted too far, so
slower); one of the prior's height turns moving after about two seconds (synthetic).

**Stereo measures that scale error** where the stereo stage ran: per track, the log ratio
of the lifted to the stereo depth of its box (the nearest surface's middle, from boxes no
nearer object's box overlaps), over ``scale_window``, gives a posterior of ``ε`` with the
class prior (:func:`scale_estimate`). The fit's velocity is corrected by ``ε̂·v_cam`` and
the scale term shrinks to the posterior's. **Without stereo, the ground cue** (the box's
bottom edge on the road, which errs with the road's pitch and not with the size prior)
is that measurement instead, with lifting's own error of the cue (weak at range). Positions and flow depths both stay lifted
(stereo-fused ranges err differently, with range, and would look like motion). People and
bikes are fitted over ``slow_window`` (two strides: a gait sways the box, and so the
lifted range, about once a second).

Direction: in the image ``θ = atan2(−v_r, u_r)`` of the residual flow (the report's
formula, up positive); in 3D the heading of the world velocity, written as the object's
``yaw`` while it moves.

Without ego motion and flow the state stays "unknown".

Convention: world velocities in m/s, expressed in the current ego axes (x forward, y
left); angles rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from twin.flowfield import EgoMotion
from twin.geometry import Camera
from twin.lifting import height_sigmas, measurement_cov
from twin.objects import Objects, box_intersection, boxes_of, rows
from twin.products import StereoResult
from twin.stage import Context, Stage, StageConfig, option
from twin.vocab import HEIGHT_SIGMA, MOTOR_VEHICLES, SLOW_ROAD_USERS

from .box_depth import box_statistic_sigma, gated_box_depths, surface_depth
from .box_flow import BoxMotion, box_motion, box_tracks


@dataclass
class MotionConfig(StageConfig):
    window: float = option(1.0, gt=0)  # s of history in the velocity fit
    slow_window: float = option(2.0, gt=0)  # s for people and bikes: two strides, over which a gait's sway averages out
    min_measurements: int = option(3, 1)  # positions before a track without flow evidence gets a state
    vehicle_on: float = option(2.0, 0)  # m/s: a vehicle at rest turns moving above this ...
    vehicle_off: float = option(1.4, 0)  # ... and a moving one comes to rest below this
    slow_on: float = option(0.7, 0)  # the same for people and bikes
    slow_off: float = option(0.45, 0)
    sigmas_on: float = option(2.0, 0)  # significance of the speed to turn moving
    sigmas_off: float = option(1.0, 0)  # ... below which a moving track comes to rest
    range_sigma: float = option(0.05, 0)  # relative range noise of lifted positions, frame to frame (as the tracker's)
    scale_sigma: float = option(0.06, gt=0)  # relative range error common to a track's positions and flow depths (size prior)
    scale_near: float = option(0.35, 0, lt=1)  # a car at rest may read this much too near (a van, taller than the prior) ...
    scale_far: float = option(0.1, 0)  # ... or this much too far (lower) before it can turn moving
    use_flow: bool = True  # use the flow stage's residual flow when it ran
    flow_gate: float = option(3.0, gt=0)  # Mahalanobis distance beyond which a flow velocity contradicts the track
    flow_rel_sigma: float = option(0.3, 0)  # relative error of flow displacements (depth, shape, textureless bodies)
    flow_correlation: float = option(0.5, 0, 1)  # correlation of a track's flow velocity errors from frame to frame
    box_tracks: bool = True  # flow from Lucas-Kanade tracks of the box's corners (dense flow where too few)
    use_stereo: bool = True  # measure each track's range scale against stereo box depths (when stereo ran)
    scale_window: float = option(2.0, gt=0)  # s of lifted-over-stereo depth ratios in a track's scale estimate
    scale_correlation: float = option(0.6, 0, 1)  # lag-1 correlation of those ratios' errors (measured 0.4-0.6 on synthetic)
    stereo_scale_floor: float = option(0.03, 0)  # relative error of a stereo box depth no window averages (which surface)
    ground_scale: bool = True  # without stereo, measure each track's range scale against lifting's ground cue alone
    ground_scale_floor: float = option(0.02, 0)  # relative error of the ground cue no window averages (camera height)
    max_gap: float = option(1.0, 0)  # s: history older than this when a track reappears is dropped
    ego_hold: float = option(0.3, 0)  # s: frames without ego motion this soon after the last keep its motion
    prior_dof: float = option(4.0, gt=0)  # weight (degrees of freedom) of the nominal noise against the fit's residuals


@dataclass
class TrackMotion:
    """What the stage remembers of one track."""

    cls: str
    positions: list = field(default_factory=list)  # (t, xy (2,), cov (2, 2)) in the world frame
    flows: list = field(default_factory=list)  # (t, v (2,), cov (2, 2)) world velocities from flow
    scales: list = field(default_factory=list)  # (t, ln(lifted / stereo or ground-cue depth), variance, floor)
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
        """Significance of the speed: ``|v| / σ`` with ``σ`` the standard deviation of the
        velocity along its own direction (a tiny but precise sideways drift of a parked car
        must not make a noisy forward estimate significant)."""
        return speed_significance(self.v, self.cov)


def speed_significance(v: np.ndarray, cov: np.ndarray) -> float:
    """``|v| / sqrt(v̂ᵀ C v̂)`` (0 for a zero velocity)."""
    s = float(np.hypot(*v))
    if not s > 0:
        return 0.0
    u = np.asarray(v, np.float64) / s
    var = float(u @ cov @ u)
    return s / math.sqrt(var) if var > 0 else math.inf


def rot2(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s], [s, c]])


def scale_cov(ego_velocity: np.ndarray, sigma: float) -> np.ndarray:
    """Velocity covariance of a static object lifted with a range scale error of relative
    ``sigma`` (the same in every frame of the track: a class size prior that does not fit
    the object). The lifted position is ``(1 + ε)·r``, so its world velocity is off by
    ``ε·(v − v_cam)``: for an object at rest ``−ε·v_cam``, a slide along the ego's motion
    (and the same for the flow, whose depths come from the same lifting)."""
    v = np.asarray(ego_velocity, np.float64).reshape(2)
    return np.outer(v, v) * sigma**2


def fit_velocity(t: float, positions: list, flows: list = (), prior_dof: float | None = None,
                 flow_correlation: float = 0.0, extra_cov: np.ndarray | None = None) -> Fit | None:
    """Weighted least squares of ``p(τ) = p0 + v·(τ − t)`` to world positions and direct
    velocity measurements; None when the velocity is not determined.

    With ``prior_dof`` the covariance is scaled by the a-posteriori variance factor
    ``(ν0 + χ²) / (ν0 + dof)``: the nominal noise with the weight of ``ν0`` degrees of
    freedom, the fit's own residuals with theirs (precise boxes give a confident test,
    jittery ones a cautious one). ``flow_correlation`` ``ρ`` is the correlation of the
    flow velocities' errors from frame to frame (flow errors come from the object's look,
    which barely changes): ``n`` of them count as ``n / (1 + ρ(n − 1))`` independent ones.
    ``extra_cov`` is added to the velocity covariance last: errors common to all the
    measurements (:func:`scale_cov`), which no number of frames averages away."""
    n_p, n_f = len(positions), len(flows)
    if not n_p and not n_f:
        return None
    deflate = 1.0 / (1.0 + flow_correlation * max(n_f - 1, 0))
    if n_f:
        vf = np.array([f[1] for f in flows], np.float64).reshape(-1, 2)
        Wf = np.linalg.inv(np.array([f[2] for f in flows], np.float64).reshape(-1, 2, 2)) * deflate
    A = np.zeros((4, 4))
    y = np.zeros(4)
    if n_p:
        tp = np.array([p[0] for p in positions], np.float64) - t
        pp = np.array([p[1] for p in positions], np.float64).reshape(-1, 2)
        Wp = np.linalg.inv(np.array([p[2] for p in positions], np.float64).reshape(-1, 2, 2))
        # H_i = [I, I·τ_i]: the blocks of Σ HᵀWH and Σ HᵀWp
        A[:2, :2] = Wp.sum(axis=0)
        A[:2, 2:] = A[2:, :2] = (Wp * tp[:, None, None]).sum(axis=0)
        A[2:, 2:] = (Wp * (tp**2)[:, None, None]).sum(axis=0)
        Wpp = np.einsum("nij,nj->ni", Wp, pp)
        y[:2] = Wpp.sum(axis=0)
        y[2:] = (Wpp * tp[:, None]).sum(axis=0)
    if n_f:
        A[2:, 2:] += Wf.sum(axis=0)
        y[2:] += np.einsum("nij,nj->i", Wf, vf)
    if not n_p:
        A[:2, :2] = np.eye(2)  # no positions: p0 is free and decoupled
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
        if n_p:
            r = pp - x[:2] - np.outer(tp, x[2:])
            chi2 += float(np.einsum("ni,nij,nj->", r, Wp, r))
        if n_f:
            r = vf - x[2:]
            chi2 += float(np.einsum("ni,nij,nj->", r, Wf, r))
        dof = max(2 * n_p + 2 * n_f * deflate - (4 if n_p else 2), 0.0)
        C = C * (prior_dof + chi2) / (prior_dof + dof)
    if extra_cov is not None:
        C = C + extra_cov
    return Fit(x[2:], C, n_p, n_f)


def scale_estimate(ratios: list, prior_sigma: float, correlation: float, floor: float = 0.0,
                   allowed: tuple[float, float] | None = None) -> tuple[float, float] | None:
    """Posterior mean and standard deviation of a track's range scale error ``ε`` (lifted
    depth ``(1 + ε)`` times the true one) from its log ratios of lifted to stereo depth
    ``(t, ln(z_lift / z_stereo), variance)``, and the class prior ``N(0, prior_sigma²)``;
    None without ratios or when they contradict the prior (stereo then saw something else:
    an occluder, the road).

    The ratios' errors drift slowly (the same surfaces are matched frame after frame): as
    an AR(1) series of lag-1 correlation ``φ``, ``n`` of them count as ``n (1 − φ) / (1 +
    φ)``; ``floor`` is the part that never averages away. They pass when within 3 sigmas
    of the prior, or of the interval ``allowed`` where the class's scale errors are not
    centred (cars include vans)."""
    if not ratios:
        return None
    e = np.array([r[1] for r in ratios], np.float64)
    w = 1.0 / np.array([r[2] for r in ratios], np.float64)
    n = len(e)
    mean = float((w * e).sum() / w.sum())
    n_eff = max(n * (1.0 - correlation) / (1.0 + correlation), 1.0)
    var = n / n_eff / float(w.sum()) + floor**2
    lo, hi = allowed if allowed is not None else (0.0, 0.0)
    if abs(mean - min(max(mean, lo), hi)) > 3.0 * math.sqrt(var + (0.0 if allowed else prior_sigma**2)):
        return None
    post_var = 1.0 / (1.0 / prior_sigma**2 + 1.0 / var)
    return post_var / var * mean, math.sqrt(post_var)


def unexplained_velocity(v: np.ndarray, cov: np.ndarray, ego_velocity: np.ndarray, near: float,
                         far: float) -> np.ndarray:
    """The part of a fitted world velocity ``v`` that no range scale error of lifting in
    ``[−near, far]`` explains: an object at rest lifted a relative ``ε`` too far appears
    to move at ``−ε·v_cam`` (:func:`scale_cov`), so ``v − λ·v_cam`` with ``λ ∈ [−far,
    near]`` the one nearest ``v`` in the metric of ``cov``."""
    v = np.asarray(v, np.float64)
    e = np.asarray(ego_velocity, np.float64).reshape(2)
    if not float(e @ e) > 0:
        return v
    W = np.linalg.inv(cov)
    lam = float(np.clip((e @ W @ v) / (e @ W @ e), -far, near))
    return v - lam * e


def decide(state: str | None, fit: Fit, on: float, off: float, k_on: float, k_off: float,
           onset: np.ndarray | None = None) -> str:
    """One step of the hysteresis test: "moving" or "rest". A track at rest turns moving
    on ``onset`` (the velocity a scale error of lifting does not explain; default the
    fit's), a moving one comes to rest on the fit's velocity."""
    if state == "moving":
        return "rest" if (fit.speed < off or fit.significance < k_off) else "moving"
    v = fit.v if onset is None else np.asarray(onset, np.float64)
    return "moving" if (float(np.hypot(*v)) > on and speed_significance(v, fit.cov) > k_on) else "rest"


def label(tm: TrackMotion) -> str:
    if tm.state is None:
        return "unknown"
    if tm.state == "moving":
        return "moving"
    if tm.was_moving or tm.cls in SLOW_ROAD_USERS:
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


class MotionClassifier:
    """The per-track state machine (pure of I/O; the stage feeds it)."""

    def __init__(self, cfg: MotionConfig) -> None:
        self.cfg = cfg
        self.tracks: dict[int, TrackMotion] = {}
        self.pose = np.zeros(3)  # world x, y, heading of the ego
        self.velocity = np.zeros(2)  # world velocity of the ego (camera), m/s
        self.last_ego: tuple[float, float, float] | None = None  # speed, yaw rate, time of the last ego motion
        self.last_time: float | None = None
        self.world_ok = False

    # -- ego pose -----------------------------------------------------------------------
    def advance(self, timestamp: float, ego: dict | None) -> float:
        """Dead-reckon the ego pose to ``timestamp``; returns dt (0 on the first frame)."""
        dt = 0.0 if self.last_time is None else max(timestamp - self.last_time, 0.0)
        self.last_time = timestamp
        ego = ego or {}
        v, w = ego.get("speed"), ego.get("yaw_rate")
        if v is not None and w is not None:
            self.last_ego = (float(v), float(w), timestamp)
        elif self.last_ego is not None and timestamp - self.last_ego[2] <= self.cfg.ego_hold:
            v, w = self.last_ego[:2]  # a frame or two without an estimate: the ego keeps its motion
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
        self.velocity = float(v) * np.array([math.cos(self.pose[2]), math.sin(self.pose[2])])
        self.world_ok = True
        return dt

    def to_world(self, xy: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        R = rot2(float(self.pose[2]))
        return self.pose[:2] + R @ xy, R @ cov @ R.T

    # -- per frame ----------------------------------------------------------------------
    def scale_sigma(self, cls: str) -> float:
        """Relative range scale error of lifting for a class: ``scale_sigma`` for cars,
        people and bikes (what it was measured on: 5.5 % per car track, 6 % per
        pedestrian), more for the other classes whose real heights spread more around their
        prior than cars' (:data:`twin.vocab.HEIGHT_SIGMA`: trucks run from pickups to box
        trucks). People's height prior is wider than cars' too, but scaling theirs by it
        (7.5 %) hid a pedestrian walking along with the ego, as if at rest."""
        if cls == "car" or cls in SLOW_ROAD_USERS:
            return self.cfg.scale_sigma
        h = float(height_sigmas([cls])[0])
        return self.cfg.scale_sigma * max(h / HEIGHT_SIGMA["car"], 1.0)

    def thresholds(self, cls: str) -> tuple[float, float]:
        c = self.cfg
        return (c.slow_on, c.slow_off) if cls in SLOW_ROAD_USERS else (c.vehicle_on, c.vehicle_off)

    def update(self, track_id: int, cls: str, t: float, xy: np.ndarray | None, cov: np.ndarray | None,
               flow_v: tuple[np.ndarray, np.ndarray] | None = None, direction: float | None = None,
               scale: tuple[float, float, float] | None = None) -> TrackMotion:
        """Add one frame's evidence for a track (``xy``/``cov``: raw ego-frame ground
        position, None to add none; ``flow_v``: world velocity and covariance in ego axes;
        ``scale``: ``ln(lifted / stereo or ground-cue depth)``, its variance and the floor
        of its error that no window averages) and run the test."""
        c = self.cfg
        tm = self.tracks.get(track_id)
        if tm is None:
            tm = self.tracks[track_id] = TrackMotion(cls)
        elif t - tm.last_seen > c.max_gap:
            tm.positions.clear()
            tm.flows.clear()
            tm.scales.clear()
        tm.cls, tm.last_seen = cls, t
        if direction is not None:
            tm.direction = direction
        horizon = t - (c.slow_window if cls in SLOW_ROAD_USERS else c.window) + 1e-6
        tm.positions = [p for p in tm.positions if p[0] > horizon]
        tm.flows = [f for f in tm.flows if f[0] > horizon]
        if xy is not None and self.world_ok:
            tm.positions.append((t, *self.to_world(np.asarray(xy, np.float64), np.asarray(cov, np.float64))))
        if scale is not None:
            tm.scales.append((t, *scale))
        tm.scales = [r for r in tm.scales if r[0] > t - c.scale_window + 1e-6]
        # the range scale error: measured against stereo where it can be, else the prior's
        sigma = self.scale_sigma(cls)
        est = scale_estimate(tm.scales, sigma, c.scale_correlation, max((r[3] for r in tm.scales), default=0.0),
                             (-c.scale_near, c.scale_far) if cls == "car" else None)
        bias, sigma = est if est is not None else (0.0, sigma)
        systematic = scale_cov(self.velocity, sigma)
        if flow_v is not None and self.world_ok:
            R = rot2(float(self.pose[2]))
            v, C = R @ flow_v[0], R @ flow_v[1] @ R.T
            # tested against the positions alone: against a fit that holds the earlier flows,
            # a flow biased the same way in every frame (an object's look barely changes)
            # would keep confirming itself
            ref = (fit_velocity(t, tm.positions, (), c.prior_dof, extra_cov=systematic)
                   if len(tm.positions) >= c.min_measurements else None)
            consistent = True
            if ref is not None:
                dv = v - ref.v
                S = C + ref.cov
                consistent = float(dv @ np.linalg.solve(S, dv)) <= c.flow_gate**2
            if consistent:
                tm.flows.append((t, v, C))
        if len(tm.positions) < c.min_measurements and not tm.flows:
            return tm
        fit = fit_velocity(t, tm.positions, tm.flows, c.prior_dof, c.flow_correlation, systematic)
        if fit is None:
            return tm
        if bias:  # an object lifted ε too far seems to move by −ε·v_cam more than it does
            fit = replace(fit, v=fit.v + bias * self.velocity)
        on, off = self.thresholds(cls)
        onset = None
        if cls == "car":  # one prior for cars to vans: a van at rest reads too near
            onset = unexplained_velocity(fit.v, fit.cov, self.velocity, c.scale_near, c.scale_far)
        tm.state = decide(tm.state, fit, on, off, c.sigmas_on, c.sigmas_off, onset)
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
        return {"tracks": self.tracks, "pose": self.pose, "velocity": self.velocity, "last_ego": self.last_ego,
                "last_time": self.last_time, "world_ok": self.world_ok}

    def load(self, s: dict | None) -> None:
        s = s or {}
        self.tracks = dict(s.get("tracks", {}))
        self.pose = np.asarray(s.get("pose", np.zeros(3)), np.float64)
        self.velocity = np.asarray(s.get("velocity", np.zeros(2)), np.float64)
        self.last_ego = s.get("last_ego")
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
    consumes = ("objects.track_id", "objects.box", "lifted")
    uses = ("objects.center", "objects.size", "objects.yaw", "objects.truncated", "flow", "disparity", "ego", "ground")
    refines = ("objects.motion", "objects.yaw")
    stateful = True
    state_types = (TrackMotion, Fit)

    def __init__(self, config: MotionConfig | None = None) -> None:
        super().__init__(config)
        self.classifier = MotionClassifier(self.config)
        self.last: dict[int, BoxMotion] = {}

    def process(self, ctx: Context) -> dict:
        c = self.config
        ground = ctx.product("ground")  # the camera on the measured road plane, as lifting used it
        cam = ground.camera if ground is not None else ctx.calib.camera
        ego = ctx.get("ego") or ctx.frame.ego
        t = ctx.frame.timestamp
        dt = self.classifier.advance(t, ego)
        # the raw lifted positions: the classifier's noise model is that of ground-plane
        # lifting; stereo-refined positions made parked cars look moving on synthetic
        # sequences (state accuracy 0.62 against 0.73): stereo enters as a measurement of
        # the lifted ranges' scale instead (:meth:`stereo_scales`)
        raw = {r["key"]: r for r in ctx.product("lifted", required=True).to_rows() if r.get("box") and r.get("center")}
        fr = ctx.product("flow") if c.use_flow else None
        motion = None
        if fr is not None and ego and ego.get("speed") is not None and ego.get("yaw_rate") is not None and dt > 0:
            motion = EgoMotion.from_ego(cam, dt, ego["speed"], ego["yaw_rate"])
        origin = cam.t[:2]
        self.last = {}
        tracked = [dict(o) for o in ctx.get("objects", []) if o.get("track_id") is not None and o.get("box") is not None]
        boxes = boxes_of(tracked).tolist()
        corner_tracks = None
        if fr is not None and c.box_tracks and boxes and fr.grey is not None and fr.prev_grey is not None:
            corner_tracks = box_tracks(fr.grey, fr.prev_grey, boxes, fr.flow, fr.scale)
        stereo = ctx.product("disparity")
        stereo_ran = stereo is not None
        if c.use_stereo and stereo_ran:
            scales = self.stereo_scales(ctx, stereo, tracked, raw)
        else:
            scales = self.ground_scales(tracked, raw) if c.ground_scale else {}
        for i, o in enumerate(tracked):
            tid = o["track_id"]
            r = raw.get(o["key"], o)
            xy = cov = None
            if r.get("center") is not None and not r.get("truncated"):
                xy = np.asarray(r["center"][:2], np.float64)
                # frame-to-frame noise only: what makes lifting unsure (the class size prior)
                # is the same in every frame, and enters the fit once (scale_sigma)
                cov = measurement_cov(xy, origin, c.range_sigma)
            flow_v, direction = None, None
            if fr is not None:
                box = boxes[i]
                depth = cuboid = None
                # the flow's depths from the same lifting as the positions, so that both
                # share one range scale error: the track's (filtered) lifted box, or the
                # raw one where stereo refined the track's (its ranges err differently)
                src = r if stereo_ran else o
                if src.get("center") is not None:
                    if src.get("size"):
                        cuboid = (src["center"], src["size"], o.get("yaw") or 0.0)
                    else:
                        depth = visible_face_depth(cam, src["center"], None, None)
                bm = box_motion(fr.flow, fr.scale, box, cam, fr.ego.mean, fr.F, motion, depth, cuboid,
                                c.flow_rel_sigma, tracks=corner_tracks[i] if corner_tracks else None)
                if bm is not None:
                    self.last[tid] = bm
                    direction = bm.direction
                    if not o.get("truncated"):
                        flow_v = flow_velocity(bm, cam, dt)
            tm = self.classifier.update(tid, o["cls"], t, xy, cov, flow_v, direction, scales.get(i))
            o["motion"] = label(tm)
            h = self.classifier.heading(tm)
            o["yaw"] = round(h, 4) if h is not None and o["cls"] in MOTOR_VEHICLES | SLOW_ROAD_USERS else None
        self.classifier.prune(t)
        if ctx.frame.load_image is not None:
            ctx.debug("motion", lambda: draw_motion(ctx.frame.image, tracked, self.last))
        return {"objects": rows([o["key"] for o in tracked], motion=[o["motion"] for o in tracked],
                                yaw=[o["yaw"] for o in tracked])}

    def ground_scales(self, tracked: list[dict], raw: dict) -> dict[int, tuple[float, float, float]]:
        """Per index into ``tracked``: ``ln(lifted / ground-cue depth)`` of its near face,
        the variance of that log ratio and its floor, where no stereo ran. The ground cue
        (the box's bottom edge on the road) errs with the road's pitch, apart from the
        class size prior, so over a track it measures the prior's misfit as stereo does,
        with lifting's own error model of the cue. Left out as for stereo: boxes cut by
        the border, and boxes overlapped by a nearer object's box (their bottom edge may be
        hidden)."""
        out = {}
        for i in unoccluded(tracked):
            r = raw.get(tracked[i]["key"], tracked[i])
            zn, zg, sg = (r.get(k) for k in ("near_depth", "ground_depth", "ground_sigma"))
            if zn is None or zg is None or sg is None or not (np.isfinite(zg) and zg > 0 and zn > 0):
                continue
            out[i] = (math.log(zn / zg), (sg / zg) ** 2 + self.config.range_sigma**2, self.config.ground_scale_floor)
        return out

    def stereo_scales(self, ctx: Context, res: StereoResult, tracked: list[dict],
                      raw: dict) -> dict[int, tuple[float, float, float]]:
        """Per index into ``tracked``: ``ln(lifted / stereo depth)`` of its box and the
        variance of that log ratio, from the stereo product ``res`` of this frame. Left out: boxes
        cut by the border and boxes that overlap a nearer object's box (lower bottom
        edge), whose pixels partly show that object. The stereo statistic is the nearest
        surface's middle (:func:`stages.box_depth.surface_depth`), not a near quantile, which
        disparity noise biases nearer."""
        use = unoccluded(tracked)
        if not use:
            return {}
        lifted = Objects.from_rows([raw.get(tracked[i]["key"], tracked[i]) for i in use])
        z_mono, z_stereo, sigma = gated_box_depths(lifted, res.depth, ctx.calib, res, surface_depth)
        out = {}
        boxes = boxes_of(tracked)
        for i, zm, zs, sg in zip(use, z_mono, z_stereo, sigma):
            if np.isfinite(zs) and zs > 0 and np.isfinite(zm) and zm > 0:
                sg = box_statistic_sigma(sg, boxes[i], res.scale, res.block_size)
                # the lifted depth's own frame-to-frame noise adds to the stereo depth's
                out[i] = (math.log(zm / zs), (sg / zs) ** 2 + self.config.range_sigma**2,
                          self.config.stereo_scale_floor)
        return out

    def state_dict(self) -> dict:
        return self.classifier.state()

    def load_state(self, state: dict | None) -> None:
        self.classifier.load(state)


def unoccluded(objects: list[dict]) -> list[int]:
    """Indices of the boxes neither cut by the border nor overlapped by a nearer object's
    box (one with a lower bottom edge): those whose pixels and bottom edge are their own."""
    if not objects:
        return []
    boxes = boxes_of(objects)
    inter = box_intersection(boxes, boxes)
    np.fill_diagonal(inter, 0.0)
    overlapped = ((inter > 0) & (boxes[None, :, 3] > boxes[:, None, 3])).any(axis=1)
    return [i for i, o in enumerate(objects) if not overlapped[i] and not o.get("truncated")]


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
