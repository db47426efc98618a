"""Events stage: what the scene means for the driver, said once and held without flicker.

Each rule (:func:`causes`) reads the scene's fields and names the things that trigger an
event this frame, with the distance to them (ego x, m) where there is one:

- ``stop_sign_ahead``: a stop sign ahead within ``stop_distance``;
- ``speed_bump_ahead``: a speed-bump or hump sign within ``bump_distance``;
- ``red_light_ahead``: a red light facing the ego within ``light_distance``;
- ``crosswalk_ahead``: a crosswalk painted across the ego's path (within
  ``path_half_width`` of its end) within ``crosswalk_distance``;
- ``speed_limit``: the limit in force, from the last speed-limit sign passed within
  ``limit_distance`` until an end-of-limit sign or another limit (no distance);
- ``over_speed_limit``: the ego faster than that limit by more than ``speed_tolerance``;
- ``pedestrian_in_path``: a person in the ego path (the ego lane, else the driven arc,
  ``path_half_width`` either side) within ``path_length``, now or where its velocity
  takes it in ``path_horizon`` s;
- ``lead_vehicle_braking``: the lead's brake lamps lit;
- ``forward_collision_warning``: time to collision with the lead under ``fcw_ttc`` in
  ``fcw_confirm`` frames in a row (a track's first velocity can be a glitch), and, where
  the lead's image growth is known, its time to contact too (a jump in the lifted range,
  from a box edge found elsewhere, moves none of its corners).

Hysteresis (:class:`EventLatch`): an event starts when its cause meets the trigger and
ends only when the cause is ``release`` beyond it (distance rules: 15 % farther; the
over-speed rule: back under the limit + half the tolerance) or, where a detection
(sign, light, person) is not seen at all, after ``hold`` frames (the lead's events and the
speed limit end with their cause); a held event's distance is carried on by the ego's travel, and it ends
at once where an event of its kind appears at about that distance (its cause seen again
under a new track id). So an event neither flickers with one missed detection nor
chatters at its threshold, nor doubles when a track breaks.

Output: ``{"events": [...]}`` (:class:`twin.schema.Event`: kind, message, distance,
track_id), sorted by kind then distance.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from twin.path import in_path
from twin.stage import Context, Stage, StageConfig, option


KMH = 1 / 3.6
MPH = 0.44704


@dataclass
class EventsConfig(StageConfig):
    stop_distance: float = option(40.0, gt=0)  # m: stop sign ahead within this
    bump_distance: float = option(50.0, gt=0)  # m: speed-bump sign ahead within this
    light_distance: float = option(60.0, gt=0)  # m: red light ahead within this
    crosswalk_distance: float = option(25.0, gt=0)  # m: crosswalk across the path within this
    limit_distance: float = option(60.0, gt=0)  # m: a speed-limit sign this close sets the limit in force
    speed_tolerance: float = option(1.5, 0)  # m/s over the limit before over_speed_limit
    path_half_width: float = option(1.5, gt=0)  # m either side of the driven arc where no ego lane is seen
    path_length: float = option(30.0, gt=0)  # m: people in the path within this
    path_horizon: float = option(1.0, 0)  # s: ... now or this far ahead along their velocity
    fcw_ttc: float = option(2.5, gt=0)  # s: time to collision that warns ...
    fcw_confirm: int = option(2, 1)  # ... in this many frames in a row (one velocity glitch is no warning)
    release: float = option(0.15, 0, 1)  # an event ends this share beyond its trigger ...
    hold: int = option(3, 0)  # ... or after this many frames without its cause
    lateral: float = option(15.0, gt=0)  # m: signs and lights farther to the side are not ahead


def _ahead(pos: list | None, c: EventsConfig) -> float | None:
    """Distance along x of a thing ahead of the ego, within ``lateral`` to its side."""
    if not pos or pos[0] <= 0 or abs(pos[1]) > c.lateral:
        return None
    return float(pos[0])


def limit_speed(value: float, unit: str) -> float:
    """A printed limit in m/s (km/h unless the plate says mph)."""
    return value * (MPH if unit == "mph" else KMH)


def causes(scene: dict, limit: dict | None, c: EventsConfig, scale: float = 1.0) -> list[dict]:
    """This frame's triggers: ``{"kind", "key", "distance", "message", "track_id"}`` each;
    ``scale`` stretches every trigger distance (the latch passes 1 + release to keep an
    event that is already on)."""
    out = []
    for s in scene.get("signs") or []:
        d = _ahead(s.get("position"), c)
        if d is None:
            continue
        if s.get("kind") == "stop" and d <= c.stop_distance * scale:
            out.append({"kind": "stop_sign_ahead", "distance": d, "track_id": s.get("track_id"),
                        "message": f"stop sign in {d:.0f} m"})
        elif s.get("kind") == "speed_bump" and d <= c.bump_distance * scale:
            out.append({"kind": "speed_bump_ahead", "distance": d, "track_id": s.get("track_id"),
                        "message": f"speed bump in {d:.0f} m"})
    for tl in scene.get("traffic_lights") or []:
        d = _ahead(tl.get("position"), c)
        if d is not None and tl.get("state") == "red" and tl.get("facing") != "back" and d <= c.light_distance * scale:
            out.append({"kind": "red_light_ahead", "distance": d, "track_id": tl.get("track_id"),
                        "message": f"red light in {d:.0f} m"})
    for m in scene.get("markings") or []:
        x, y = m["position"][:2]
        if m.get("kind") == "crosswalk" and 0 < x <= c.crosswalk_distance * scale and \
                abs(y) <= m["width"] / 2 + c.path_half_width:
            out.append({"kind": "crosswalk_ahead", "distance": float(x), "track_id": m.get("track_id"),
                        "message": f"crosswalk in {x:.0f} m"})
    ego = scene.get("ego") or {}
    if limit is not None:
        unit = limit["unit"] if limit["unit"] != "unknown" else "km/h"
        out.append({"kind": "speed_limit", "distance": None, "track_id": limit.get("track_id"),
                    "message": f"speed limit {limit['value']:.0f} {unit}"})
        speed = ego.get("speed")
        over = limit_speed(limit["value"], limit["unit"]) + c.speed_tolerance * (0.5 if scale > 1 else 1.0)
        if speed is not None and speed > over:
            shown = speed / (MPH if limit["unit"] == "mph" else KMH)
            out.append({"kind": "over_speed_limit", "distance": None, "track_id": limit.get("track_id"),
                        "message": f"{shown:.0f} {unit} in a {limit['value']:.0f} zone"})
    people = [o for o in scene.get("objects") or [] if o.get("cls") == "person" and o.get("center")]
    if people:
        now = np.array([o["center"][:2] for o in people], np.float64)
        vel = np.array([(o.get("velocity") or [0.0, 0.0])[:2] for o in people], np.float64)
        soon = now + vel * c.path_horizon
        lanes = scene.get("lanes") or []
        hit = in_path(now, lanes, ego, c.path_half_width) | in_path(soon, lanes, ego, c.path_half_width)
        near = (now[:, 0] > 0) & (now[:, 0] <= c.path_length * scale)
        for o, x, h in zip(people, now[:, 0], hit & near):
            if h:
                out.append({"kind": "pedestrian_in_path", "distance": float(x), "track_id": o.get("track_id"),
                            "message": f"pedestrian in the path, {x:.0f} m"})
    lead = scene.get("lead")
    if lead:
        objs = scene.get("objects") or []
        car = objs[lead["object"]] if lead["object"] < len(objs) else {}
        if car.get("brake") == "on":
            out.append({"kind": "lead_vehicle_braking", "distance": lead["distance"], "track_id": lead.get("track_id"),
                        "message": f"{lead['cls']} ahead braking, {lead['distance']:.0f} m"})
        ttc, growth = lead.get("ttc"), lead.get("expansion")
        # where the image's growth is known it must agree: a range that jumps is no approach
        if ttc is not None and ttc <= c.fcw_ttc * scale and (growth is None or growth * c.fcw_ttc * scale >= 1.0):
            out.append({"kind": "forward_collision_warning", "distance": lead["distance"],
                        "track_id": lead.get("track_id"), "message": f"collision in {ttc:.1f} s"})
    for e in out:
        e["key"] = f"{e['kind']}:{e['track_id']}"
    return out


def limit_in_force(signs: list[dict], limit: dict | None, c: EventsConfig) -> dict | None:
    """The speed limit after this frame's signs: the nearest speed-limit sign ahead within
    ``limit_distance`` sets it, an end-of-limit sign there clears it."""
    near = [(d, s) for s in signs if (d := _ahead(s.get("position"), c)) is not None and d <= c.limit_distance]
    for _, s in sorted(near, key=lambda ds: ds[0]):
        if s.get("kind") == "speed_limit" and s.get("value"):
            return {"value": float(s["value"]), "unit": s.get("unit") or "unknown", "track_id": s.get("track_id")}
        if s.get("kind") == "end_of_limit":
            return None
    return limit


def present(scene: dict) -> set[str]:
    """Event keys whose cause is in view this frame in any state (a light gone green, a
    person out of the path): an event whose cause is seen but no longer triggers ends
    at once instead of being held."""
    keys = {f"red_light_ahead:{tl.get('track_id')}" for tl in scene.get("traffic_lights") or []}
    keys |= {f"pedestrian_in_path:{o.get('track_id')}" for o in scene.get("objects") or [] if o.get("cls") == "person"}
    kind = {"stop": "stop_sign_ahead", "speed_bump": "speed_bump_ahead"}
    keys |= {f"{kind[s['kind']]}:{s.get('track_id')}" for s in scene.get("signs") or [] if s.get("kind") in kind}
    keys |= {f"crosswalk_ahead:{m.get('track_id')}" for m in scene.get("markings") or [] if m.get("kind") == "crosswalk"}
    return keys


def same_cause(held: dict, now: Held) -> bool:
    """Whether an event on this frame is a held one's cause under a new id (a sign whose
    track broke): the same kind at about the distance the held one was carried to."""
    a, b = held["distance"], now.event["distance"]
    return now.event["kind"] == held["kind"] and a is not None and b is not None and abs(a - b) <= max(2.0, 0.1 * a)


#: events held through frames where their cause is not seen (detections that can drop out
#: for a frame); the lead's events and the speed limit end with their cause
HELD = frozenset({"stop_sign_ahead", "speed_bump_ahead", "red_light_ahead", "pedestrian_in_path", "crosswalk_ahead"})


@dataclass
class Held:
    event: dict
    missing: int = 0
    streak: int = 1  # frames in a row its cause has been seen


@dataclass
class EventLatch:
    """Events on and held (by cause key), and the speed limit in force; plain data."""

    on: dict[str, Held] = field(default_factory=dict)
    limit: dict | None = None

    def step(self, scene: dict, dt: float, c: EventsConfig) -> list[dict]:
        self.limit = limit_in_force(scene.get("signs") or [], self.limit, c)
        fresh = {e["key"]: e for e in causes(scene, self.limit, c)}
        kept = {e["key"]: e for e in causes(scene, self.limit, c, 1.0 + c.release)}
        seen = present(scene)
        speed = (scene.get("ego") or {}).get("speed") or 0.0
        nxt: dict[str, Held] = {}
        for key, e in fresh.items():
            nxt[key] = Held(e, streak=self.on[key].streak + 1 if key in self.on else 1)
        for key, held in self.on.items():
            if key in nxt:
                continue
            if key in kept and held.streak >= self._needed(held.event["kind"], c):
                nxt[key] = Held(kept[key], streak=held.streak + 1)
            elif key not in seen and held.missing < c.hold and held.event["kind"] in HELD:
                e = dict(held.event)
                if e["distance"] is not None:
                    e["distance"] = max(e["distance"] - speed * dt, 0.0)
                if not any(same_cause(e, f) for f in nxt.values()):
                    nxt[key] = Held(e, held.missing + 1, held.streak)
        self.on = nxt
        events = [{k: v for k, v in h.event.items() if k != "key"} for h in nxt.values()
                  if h.streak >= self._needed(h.event["kind"], c)]
        for e in events:
            if e["distance"] is not None:
                e["distance"] = round(e["distance"], 2)
        return sorted(events, key=lambda e: (e["kind"], e["distance"] if e["distance"] is not None else -1.0))

    @staticmethod
    def _needed(kind: str, c: EventsConfig) -> int:
        return c.fcw_confirm if kind == "forward_collision_warning" else 1


class Events(Stage):
    """Driver events from signs, lights, crosswalks, people, the lead and the ego speed, with hysteresis."""

    name = "events"
    Config = EventsConfig
    uses = ("signs.position", "signs.kind", "signs.value", "signs.unit", "signs.track_id", "traffic_lights.position",
            "traffic_lights.state", "traffic_lights.facing", "objects.center", "objects.velocity", "objects.brake",
            "lanes", "lead", "ego", "markings")
    provides = ("events",)
    stateful = True
    state_types = (EventLatch, Held)

    def __init__(self, config: EventsConfig | None = None) -> None:
        super().__init__(config)
        self.latch = EventLatch()
        self._last_t: float | None = None

    @property
    def needs_image(self) -> bool:
        return False

    def process(self, ctx: Context) -> dict:
        t = ctx.frame.timestamp
        dt = 0.0 if self._last_t is None else max(t - self._last_t, 0.0)
        self._last_t = t
        scene = dict(ctx.scene)
        scene["ego"] = ctx.get("ego") or ctx.frame.ego or {}
        return {"events": self.latch.step(scene, dt, self.config)}

    def state_dict(self) -> dict:
        return {"latch": self.latch, "last_t": self._last_t}

    def load_state(self, state: dict | None) -> None:
        self.latch = state["latch"] if state else EventLatch()
        self._last_t = state["last_t"] if state else None
