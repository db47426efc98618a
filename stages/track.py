"""Tracking stage: ids across frames and a constant-velocity Kalman filter on the ground.

Association is ByteTrack-style: confident detections are matched to tracks first, the
rest then get a chance at the tracks left over; each match is an optimal assignment
(scipy's Hungarian solver) on 2D overlap and ground distance. Each track filters its
ground position ``(x, y)`` and velocity in the ego frame. When the frame knows the ego's
motion (speed, yaw rate) tracks are carried into the new ego frame first, so velocities
are world velocities (expressed in ego axes); otherwise they are relative to the ego, and
where the ego's motion becomes known or unknown the tracks' velocities change frame with it.

Convention: ego frame (x forward, y left, m), m/s, frame timestamps in s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from twin.lifting import measurement_cov
from twin.objects import box_array, box_iou, rows
from twin.stage import Context, Stage, StageConfig, option
from twin.vocab import same_kind

from .draw import bev_view, draw_boxes


@dataclass
class TrackConfig(StageConfig):
    high_score: float = option(0.5, 0, 1)  # first association round
    min_hits: int = option(2, 1)  # matches before a track reports velocity and motion
    max_age: int = option(4, 0)  # missed frames before a track is dropped
    accel_sigma: float = option(2.0, 0)  # m/s², process noise of the constant-velocity model
    range_sigma: float = option(0.05, 0)  # relative range noise of ground lifting (grows with range)
    gate_sigma: float = option(4.0, gt=0)  # Mahalanobis-like gate on ground distance
    min_iou: float = option(0.05, 0, 1)  # 2D overlap below which a pair needs a close ground match
    moving_speed: float = option(1.0, 0)  # m/s: above this a track is moving (with hysteresis below)
    moving_sigmas: float = option(2.0, 0)  # ... and above this many standard deviations of its speed


@dataclass
class TrackState:
    id: int
    cls: str
    x: np.ndarray  # state [x, y, vx, vy]
    P: np.ndarray  # 4x4 covariance
    box: np.ndarray  # last 2D box
    hits: int = 1
    misses: int = 0
    moving: bool = False
    was_moving: bool = False


def ego_transform(dt: float, speed: float | None, yaw_rate: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and translation taking points of the previous ego frame into the current one."""
    if speed is None or yaw_rate is None:
        return np.eye(2), np.zeros(2)
    dpsi = yaw_rate * dt
    # the ego drove an arc; for small dpsi the chord points at half the turn
    chord = np.array([np.cos(dpsi / 2), np.sin(dpsi / 2)]) * speed * dt
    c, s = np.cos(-dpsi), np.sin(-dpsi)
    R = np.array([[c, -s], [s, c]])
    return R, -R @ chord


def predict(t: TrackState, dt: float, R: np.ndarray, shift: np.ndarray, accel_sigma: float) -> None:
    """Carry a track into the current ego frame and advance it by ``dt``."""
    T = np.zeros((4, 4))
    T[:2, :2] = R
    T[2:, 2:] = R
    t.x = T @ t.x
    t.x[:2] += shift
    t.P = T @ t.P @ T.T
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt
    q = accel_sigma**2
    G = np.array([[dt**2 / 2, 0], [0, dt**2 / 2], [dt, 0], [0, dt]])
    t.x = F @ t.x
    t.P = F @ t.P @ F.T + G @ G.T * q


def update(t: TrackState, z: np.ndarray, Rz: np.ndarray) -> None:
    H = np.zeros((2, 4))
    H[0, 0] = H[1, 1] = 1.0
    S = H @ t.P @ H.T + Rz
    K = t.P @ H.T @ np.linalg.inv(S)
    t.x = t.x + K @ (z - H @ t.x)
    t.P = (np.eye(4) - K @ H) @ t.P


def match(tracks: list[TrackState], idx_t: list[int], dets: list[dict], idx_d: list[int],
          cfg: TrackConfig) -> list[tuple[int, int]]:
    """Optimal assignment of detections ``idx_d`` to tracks ``idx_t``."""
    if not idx_t or not idx_d:
        return []
    tb = np.array([tracks[i].box for i in idx_t])
    db = np.array([dets[j]["_box"] for j in idx_d])
    iou = box_iou(tb, db)
    cost = np.full(iou.shape, 1e6)
    for a, i in enumerate(idx_t):
        t = tracks[i]
        for b, j in enumerate(idx_d):
            d = dets[j]
            if not same_kind(t.cls, d["cls"]):
                continue
            S = t.P[:2, :2] + d["_R"]
            r = d["_xy"] - t.x[:2]
            m = float(np.sqrt(r @ np.linalg.solve(S, r)))
            if m > cfg.gate_sigma and iou[a, b] < 0.3:
                continue
            if iou[a, b] < cfg.min_iou and m > cfg.gate_sigma / 2:
                continue
            cost[a, b] = (1.0 - iou[a, b]) + 0.25 * min(m / cfg.gate_sigma, 1.0)
    rows, cols = linear_sum_assignment(cost)
    return [(idx_t[r], idx_d[c]) for r, c in zip(rows, cols) if cost[r, c] < 1e5]


class Tracker:
    """The tracking state machine over per-frame lifted objects (pure of I/O)."""

    def __init__(self, cfg: TrackConfig) -> None:
        self.cfg = cfg
        self.tracks: list[TrackState] = []
        self.next_id = 1
        self.last_time: float | None = None
        self.ego_speed: float | None = None  # the ego speed of the last frame; None: velocities are relative

    def step(self, objects: list[dict], timestamp: float, ego: dict | None, origin: np.ndarray) -> list[dict]:
        """Tracked copies of the objects that have a box and a 3D centre, with
        ``track_id``, the filtered ``center`` and, once confirmed, ``velocity``, ``speed``,
        a ``yaw`` from the velocity of fast ones and a ``motion`` state where the ego's
        motion is known; objects without a centre are left out."""
        cfg = self.cfg
        dt = 0.1 if self.last_time is None else max(timestamp - self.last_time, 1e-3)
        self.last_time = timestamp
        ego = ego or {}
        speed = ego.get("speed") if ego.get("yaw_rate") is not None else None
        if (speed is None) != (self.ego_speed is None):
            # the frame of reference changes (the ego's motion became known, or unknown):
            # world velocity = relative velocity + the ego's (speed, 0) in its own axes; so a
            # track keeps its velocity through a gap in the ego motion instead of mixing both
            dv = speed if speed is not None else -self.ego_speed
            for t in self.tracks:
                t.x[2] += dv
        self.ego_speed = speed
        R, shift = ego_transform(dt, speed, ego.get("yaw_rate"))
        for t in self.tracks:
            predict(t, dt, R, shift, cfg.accel_sigma)

        dets = []
        for o in objects:
            if o.get("center") is None or o.get("box") is None:
                continue
            xy = np.array(o["center"][:2])
            dets.append(dict(o, _box=box_array(o["box"]), _xy=xy,
                             _R=measurement_cov(xy, origin, cfg.range_sigma, o.get("confidence", 1.0))))
        high = [j for j, d in enumerate(dets) if d["score"] >= cfg.high_score]
        low = [j for j, d in enumerate(dets) if d["score"] < cfg.high_score]
        # ByteTrack order: tracks seen last frame take the confident detections, then lost
        # tracks (whose last box is stale) the confident rest, then seen tracks the weak ones
        active = [i for i, t in enumerate(self.tracks) if t.misses == 0]
        lost = [i for i, t in enumerate(self.tracks) if t.misses > 0]
        pairs = match(self.tracks, active, dets, high, cfg)
        used_d = {p[1] for p in pairs}
        pairs += match(self.tracks, lost, dets, [j for j in high if j not in used_d], cfg)
        used_t = {p[0] for p in pairs}
        pairs += match(self.tracks, [i for i in active if i not in used_t], dets, low, cfg)
        matched_t = {p[0] for p in pairs}
        det_track: dict[int, TrackState] = {}
        for i, j in pairs:
            t, d = self.tracks[i], dets[j]
            update(t, d["_xy"], d["_R"])
            t.box, t.hits, t.misses, t.cls = d["_box"], t.hits + 1, 0, d["cls"]
            det_track[j] = t
        for i, t in enumerate(self.tracks):
            if i not in matched_t:
                t.misses += 1
        self.tracks = [t for t in self.tracks if t.misses <= cfg.max_age]
        for j, d in enumerate(dets):
            if j in det_track:
                continue
            P = np.zeros((4, 4))
            P[:2, :2] = d["_R"]
            P[2, 2] = P[3, 3] = 10.0**2  # velocity unknown at birth
            t = TrackState(self.next_id, d["cls"], np.array([*d["_xy"], 0.0, 0.0]), P, d["_box"])
            self.next_id += 1
            self.tracks.append(t)
            det_track[j] = t

        ego_known = ego.get("speed") is not None and ego.get("yaw_rate") is not None
        out = []
        for j, d in enumerate(dets):
            t = det_track[j]
            o = {k: v for k, v in d.items() if not k.startswith("_")}
            o["track_id"] = t.id
            o["center"] = [round(float(t.x[0]), 4), round(float(t.x[1]), 4), o["center"][2]]
            if t.hits >= cfg.min_hits:
                v = t.x[2:]
                speed = float(np.hypot(*v))
                o["velocity"] = [round(float(v[0]), 4), round(float(v[1]), 4), 0.0]
                o["speed"] = round(speed, 4)
                sigma = float(np.sqrt(max(np.trace(t.P[2:, 2:]) / 2, 0.0)))
                if speed > max(2.0, cfg.moving_sigmas * sigma):  # a heading only from a velocity the filter is sure of
                    o["yaw"] = round(float(np.arctan2(v[1], v[0])), 4)
                if ego_known:
                    # moving needs a speed clearly above the filter's own uncertainty; hysteresis:
                    # a moving track must slow well below the threshold to count as at rest
                    threshold = max(cfg.moving_speed, cfg.moving_sigmas * sigma)
                    t.moving = speed > (0.6 * threshold if t.moving else threshold)
                    t.was_moving |= t.moving
                    o["motion"] = "moving" if t.moving else ("stopped" if t.was_moving else "parked")
            out.append(o)
        return out

    def state(self) -> dict:
        return {"tracks": self.tracks, "next_id": self.next_id, "last_time": self.last_time, "ego_speed": self.ego_speed}

    def load(self, s: dict | None) -> None:
        s = s or {}
        self.tracks = list(s.get("tracks", []))
        self.next_id = s.get("next_id", 1)
        self.last_time = s.get("last_time")
        self.ego_speed = s.get("ego_speed")


def track_label(o: dict) -> str:
    speed = f" {o['speed'] * 3.6:.0f} km/h" if o.get("speed") is not None else ""
    return f"#{o['track_id']} {o['cls']}{speed}"


class Track(Stage):
    """Multi-object tracking: Hungarian association, constant-velocity Kalman on the ground."""

    name = "track"
    Config = TrackConfig
    consumes = ("objects.center", "objects.box", "objects.cls", "objects.score")
    uses = ("objects.confidence", "ego", "shape_yaw")
    refines = ("objects.center",)
    provides = ("objects.track_id", "objects.velocity", "objects.speed", "objects.yaw", "objects.motion")
    stateful = True
    state_types = (TrackState,)

    def __init__(self, config: TrackConfig | None = None) -> None:
        super().__init__(config)
        self.tracker = Tracker(self.config)

    @property
    def needs_image(self) -> bool:
        return False  # only debug drawings look at it

    def process(self, ctx: Context) -> dict:
        origin = ctx.calib.camera.t[:2]
        tracked = self.tracker.step(ctx.get("objects", []), ctx.frame.timestamp,
                                    ctx.get("ego") or ctx.frame.ego, origin)
        # a fast track's heading is its velocity's; else the shape of its stereo points, where known
        shape_yaw = ctx.product("shape_yaw") or {}
        for o in tracked:
            if o.get("yaw") is None:
                o["yaw"] = shape_yaw.get(o["key"])
        if ctx.frame.load_image is not None:
            ctx.debug("ids", lambda: draw_boxes(ctx.frame.image, tracked, track_label))
        ctx.debug("bev", lambda: bev_view(tracked, label=lambda o: f"#{o['track_id']}"))
        fields = ("track_id", "center", "velocity", "speed", "yaw", "motion")
        return {"objects": rows([o["key"] for o in tracked], **{f: [o.get(f) for o in tracked] for f in fields})}

    def state_dict(self) -> dict:
        return self.tracker.state()

    def load_state(self, state: dict | None) -> None:
        self.tracker.load(state)
