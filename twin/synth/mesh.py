"""Low-poly models of the synthetic actors and their projection into a camera.

A :class:`Mesh` is an ordered list of convex planar polygons in the model frame (x forward,
y left, z up, origin on the ground at the centre of the footprint). Faces carry an
outward normal and are back-face culled; *decals* (lamps, windows, plates) lie on a parent
face and are drawn right after it when it faces the camera. Within a model the parts are
listed so that drawing them in order is correct for views from behind and the side (the
only views the ego gets): wheels, lower body, cabin / cargo box, decals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .. import schema
from ..vocab import COCO_KEYPOINTS

Z_NEAR = 0.3  # m, polygons are clipped to camera z >= Z_NEAR
LIGHT_DIR = np.array([-0.5, 0.4, 0.8]) / np.linalg.norm([-0.5, 0.4, 0.8])

# tag: (off BGR, lit BGR, glow BGR)
LAMPS = {
    "brake": ((30, 30, 100), (60, 60, 255), (0, 0, 190)),
    "ind_left": ((45, 90, 130), (10, 165, 255), (0, 100, 210)),
    "ind_right": ((45, 90, 130), (10, 165, 255), (0, 100, 210)),
    "tl_red": ((25, 25, 60), (80, 80, 255), (0, 0, 220)),
    "tl_yellow": ((25, 55, 65), (50, 215, 255), (0, 150, 230)),
    "tl_green": ((45, 60, 25), (175, 255, 100), (110, 210, 30)),
}
WINDOW = (62, 52, 44)
TYRE = (26, 26, 28)
DARK = (40, 40, 42)


def shade(color, normal) -> tuple[float, float, float]:
    f = 0.5 + 0.5 * max(0.0, float(np.dot(normal, LIGHT_DIR)))
    return tuple(float(c) * f for c in color)


def _newell(v: np.ndarray) -> np.ndarray:
    n = np.zeros(3)
    for a, b in zip(v, np.roll(v, -1, axis=0)):
        n += np.array([(a[1] - b[1]) * (a[2] + b[2]), (a[2] - b[2]) * (a[0] + b[0]),
                       (a[0] - b[0]) * (a[1] + b[1])])
    ln = np.linalg.norm(n)
    return n / ln if ln > 0 else n


@dataclass(frozen=True)
class Mesh:
    verts: np.ndarray  # (M, 3) all polygon vertices, model frame
    start: np.ndarray  # (P,) first vertex of each polygon
    count: np.ndarray  # (P,)
    normals: np.ndarray  # (P, 3)
    centroids: np.ndarray  # (P, 3)
    parent: np.ndarray  # (P,) face index of a decal, -1 for faces
    colors: tuple  # (P,) BGR ints
    tags: tuple  # (P,) lamp tag or ""
    textures: tuple  # (P,) texture key or ""
    groups: tuple  # (P,) box group name
    group_polys: dict  # group -> indices of its faces (decals lie on them)
    group_verts: dict  # group -> indices of the vertices of those faces
    group_bounds: dict  # group -> (lo, hi) model-frame box

    def polygon(self, i: int) -> np.ndarray:
        return self.verts[self.start[i]:self.start[i] + self.count[i]]

    def bounds(self, group: str = "body") -> tuple[np.ndarray, np.ndarray]:
        return self.group_bounds[group]


class MeshBuilder:
    def __init__(self) -> None:
        self.polys: list[dict] = []

    def face(self, verts, color, inside=None, group="body", shaded=True, tag="", texture="") -> int:
        v = np.asarray(verts, dtype=np.float64)
        n = _newell(v)
        if inside is not None and np.dot(n, v.mean(axis=0) - np.asarray(inside)) < 0:
            n = -n  # vertex order is kept (textured quads rely on it); only the normal flips
        col = shade(color, n) if shaded else tuple(float(c) for c in color)
        self.polys.append(dict(v=v, n=n, parent=-1, color=col, tag=tag, texture=texture, group=group))
        return len(self.polys) - 1

    def decal(self, parent: int, verts, color, tag="", texture="", shaded=False, lift=0.004) -> int:
        p = self.polys[parent]
        v = np.asarray(verts, dtype=np.float64) + lift * p["n"]
        col = shade(color, p["n"]) if shaded else tuple(float(c) for c in color)
        if tag:
            col = tuple(float(c) for c in LAMPS[tag][0])
        self.polys.append(dict(v=v, n=p["n"], parent=parent, color=col, tag=tag, texture=texture,
                               group=p["group"]))
        return len(self.polys) - 1

    def hull(self, bottom, top, color, group="body", shaded=True) -> dict[str, int]:
        """A convex solid between two quads ``bottom`` / ``top`` given as
        (rear-right, rear-left, front-left, front-right); returns face indices by name."""
        b, t = np.asarray(bottom, float), np.asarray(top, float)
        c = np.vstack((b, t)).mean(axis=0)
        names = ("rear", "left", "front", "right")
        out = {}
        for i, name in enumerate(names):
            j = (i + 1) % 4
            out[name] = self.face([b[i], b[j], t[j], t[i]], color, c, group, shaded)
        out["top"] = self.face(t, color, c, group, shaded)
        out["bottom"] = self.face(b, color, c, group, shaded)
        return out

    def box(self, x0, x1, y0, y1, z0, z1, color, group="body", shaded=True) -> dict[str, int]:
        quad = lambda z: [(x0, y0, z), (x0, y1, z), (x1, y1, z), (x1, y0, z)]  # noqa: E731
        return self.hull(quad(z0), quad(z1), color, group, shaded)

    def rect_x(self, parent, x, y0, y1, z0, z1, color, **kw) -> int:
        """Decal rectangle on a face of constant x."""
        return self.decal(parent, [(x, y0, z0), (x, y1, z0), (x, y1, z1), (x, y0, z1)], color, **kw)

    def rect_y(self, parent, y, x0, x1, z0, z1, color, **kw) -> int:
        return self.decal(parent, [(x0, y, z0), (x1, y, z0), (x1, y, z1), (x0, y, z1)], color, **kw)

    def disc_y(self, parent, y, x, z, r, color, n=10, **kw) -> int:
        a = np.arange(n) * 2 * np.pi / n
        return self.decal(parent, np.column_stack((x + r * np.cos(a), np.full(n, y), z + r * np.sin(a))),
                          color, **kw)

    def disc_x(self, parent, x, y, z, r, color, n=10, **kw) -> int:
        a = np.arange(n) * 2 * np.pi / n
        return self.decal(parent, np.column_stack((np.full(n, x), y + r * np.cos(a), z + r * np.sin(a))),
                          color, **kw)

    def inset(self, parent, factor, color, toward_bottom=0.0, **kw) -> int:
        """Decal: the parent polygon shrunk about its centroid (windows)."""
        v = self.polys[parent]["v"]
        c = v.mean(axis=0) - np.array([0.0, 0.0, toward_bottom])
        return self.decal(parent, c + (v - c) * factor, color, **kw)

    def build(self) -> Mesh:
        counts = np.array([len(p["v"]) for p in self.polys])
        start = np.concatenate(([0], np.cumsum(counts)[:-1]))
        verts = np.concatenate([p["v"] for p in self.polys])
        parent = np.array([p["parent"] for p in self.polys])
        gp, gv, gb = {}, {}, {}
        for g in sorted({p["group"] for p in self.polys}):
            polys = np.array([i for i, p in enumerate(self.polys) if p["group"] == g and p["parent"] < 0], int)
            if not len(polys):
                continue
            vi = np.concatenate([np.arange(start[i], start[i] + counts[i]) for i in polys])
            gp[g], gv[g] = polys, vi
            gb[g] = (verts[vi].min(axis=0), verts[vi].max(axis=0))
        return Mesh(
            verts=verts, start=start, count=counts,
            normals=np.array([p["n"] for p in self.polys]),
            centroids=np.array([p["v"].mean(axis=0) for p in self.polys]), parent=parent,
            colors=tuple(tuple(int(round(c)) for c in p["color"]) for p in self.polys),
            tags=tuple(p["tag"] for p in self.polys),
            textures=tuple(p["texture"] for p in self.polys), groups=tuple(p["group"] for p in self.polys),
            group_polys=gp, group_verts=gv, group_bounds=gb)


# ----------------------------------------------------------------------------- vehicles

# length, width, height, clearance, body top, cabin bottom x (rear, front), cabin top x, roof inset,
# wheel radius, axle distance from (rear, front) end
CARS = {
    "sedan": (4.60, 1.80, 1.45, 0.28, 0.86, (-1.25, 0.95), (-0.80, 0.40), 0.13, 0.31, (0.85, 0.95)),
    "hatchback": (4.05, 1.75, 1.50, 0.28, 0.88, (-1.88, 0.75), (-1.70, 0.12), 0.13, 0.30, (0.70, 0.80)),
    "suv": (4.75, 1.90, 1.75, 0.34, 1.02, (-2.22, 1.05), (-2.08, 0.45), 0.10, 0.36, (0.90, 1.00)),
    "van": (5.10, 1.98, 2.15, 0.32, 1.05, (-2.50, 1.40), (-2.50, 0.75), 0.06, 0.34, (0.90, 1.00)),
}
TRUCK = (7.8, 2.45, 3.4)
BUS = (12.0, 2.55, 3.15)


def vehicle_dims(subclass: str) -> tuple[float, float, float]:
    if subclass in CARS:
        return CARS[subclass][:3]
    return {"box_truck": TRUCK, "city_bus": BUS}[subclass]


def _wheels(m: MeshBuilder, L, W, r, axles, track_in=0.03, tyre_w=0.24):
    for x in axles:
        for side in (1, -1):
            yo = side * (W / 2 - track_in)
            yi = side * (W / 2 - track_in - tyre_w)
            m.box(x - r * 0.9, x + r * 0.9, min(yo, yi), max(yo, yi), 0.0, 2 * r, TYRE, shaded=False)


def _side_wheels(m: MeshBuilder, faces, W, r, axles):
    for x in axles:
        m.disc_y(faces["left"], W / 2, x, r, r, TYRE)
        m.disc_y(faces["left"], W / 2, x, r, r * 0.5, (105, 105, 108), n=8)
        m.disc_y(faces["right"], -W / 2, x, r, r, TYRE)
        m.disc_y(faces["right"], -W / 2, x, r, r * 0.5, (105, 105, 108), n=8)


def _rear_lamps(m: MeshBuilder, face, x, W, z_lamp, z_ind, y_in, y_out=0.06):
    for side, ind in ((1, "ind_left"), (-1, "ind_right")):
        ya, yb = side * (W / 2 - y_out), side * (W / 2 - y_in)
        m.rect_x(face, x, min(ya, yb), max(ya, yb), *z_lamp, (0, 0, 0), tag="brake")
        m.rect_x(face, x, min(ya, yb), max(ya, yb), *z_ind, (0, 0, 0), tag=ind)


def _car(sub: str, color) -> Mesh:
    L, W, H, clr, top, (cb0, cb1), (ct0, ct1), inset, r, (ar, af) = CARS[sub]
    m = MeshBuilder()
    axles = (-L / 2 + ar, L / 2 - af)
    _wheels(m, L, W, r, axles)
    body = m.box(-L / 2, L / 2, -W / 2, W / 2, clr, top, color)
    x0, x1 = -L / 2, L / 2
    dark = tuple(c * 0.55 for c in color)
    # rear: bumper, plate, lamps (tail/brake above the indicator)
    m.rect_x(body["rear"], x0, -W / 2, W / 2, clr, clr + 0.13, dark, shaded=True)
    m.rect_x(body["rear"], x0, -0.26, 0.26, clr + 0.15, clr + 0.27, (205, 210, 212))
    _rear_lamps(m, body["rear"], x0, W, (top - 0.22, top - 0.06), (top - 0.33, top - 0.23), 0.36)
    # front: bumper, grille, headlights
    m.rect_x(body["front"], x1, -W / 2, W / 2, clr, clr + 0.13, dark, shaded=True)
    m.rect_x(body["front"], x1, -0.42, 0.42, top - 0.28, top - 0.1, (30, 30, 32))
    for side in (1, -1):
        ya, yb = side * (W / 2 - 0.07), side * (W / 2 - 0.36)
        m.rect_x(body["front"], x1, min(ya, yb), max(ya, yb), top - 0.2, top - 0.07, (205, 220, 225))
    _side_wheels(m, body, W, r, axles)
    for side in ("left", "right"):  # door line
        y = W / 2 if side == "left" else -W / 2
        xd = (cb0 + cb1) / 2
        m.rect_y(body[side], y, xd - 0.01, xd + 0.01, clr + 0.15, top - 0.03, dark)
    # cabin (greenhouse): narrower, sloped windscreens
    wb, wt = W / 2 - 0.04, W / 2 - inset
    bottom = [(cb0, -wb, top), (cb0, wb, top), (cb1, wb, top), (cb1, -wb, top)]
    roof = [(ct0, -wt, H), (ct0, wt, H), (ct1, wt, H), (ct1, -wt, H)]
    cab = m.hull(bottom, roof, color)
    for name in ("rear", "front", "left", "right"):
        m.inset(cab[name], 0.84, WINDOW, toward_bottom=0.0, shaded=True)
    v = m.polys[cab["rear"]]["v"]  # third brake lamp at the top of the rear window
    top_mid = (v[2] + v[3]) / 2
    bot_mid = (v[0] + v[1]) / 2
    c = bot_mid + 0.86 * (top_mid - bot_mid)
    m.decal(cab["rear"], [c + (0, -0.14, -0.025), c + (0, 0.14, -0.025), c + (0, 0.14, 0.025), c + (0, -0.14, 0.025)],
            (0, 0, 0), tag="brake", lift=0.01)
    return m.build()


def _truck(color) -> Mesh:
    L, W, H = TRUCK
    m = MeshBuilder()
    r = 0.48
    axles = (-2.3, 2.55)
    _wheels(m, L, W, r, axles, track_in=0.05, tyre_w=0.5)
    m.box(-L / 2, L / 2, -0.9, 0.9, 0.5, 0.95, DARK)  # chassis
    cab_col = (color[0] * 0.6 + 40, color[1] * 0.6 + 40, color[2] * 0.6 + 60)
    cab = m.box(2.25, L / 2, -1.2, 1.2, 0.55, 2.95, cab_col)
    m.rect_x(cab["front"], L / 2, -1.05, 1.05, 1.7, 2.75, WINDOW)
    m.rect_x(cab["front"], L / 2, -1.0, 1.0, 0.6, 0.95, (30, 30, 32))
    for side in (1, -1):
        m.rect_y(cab["left" if side > 0 else "right"], side * 1.2, 2.9, 3.75, 1.7, 2.6, WINDOW)
        ya, yb = side * 1.08, side * 0.78
        m.rect_x(cab["front"], L / 2, min(ya, yb), max(ya, yb), 0.75, 0.92, (205, 220, 225))
    cargo = m.box(-L / 2, 2.15, -W / 2, W / 2, 0.95, H, color)
    x0 = -L / 2
    m.rect_x(cargo["rear"], x0, -0.015, 0.015, 1.0, H - 0.05, DARK)  # door split
    for side in (1, -1):
        ya, yb = side * (W / 2 - 0.04), side * (W / 2 - 0.08)
        m.rect_x(cargo["rear"], x0, min(ya, yb), max(ya, yb), 1.0, H - 0.05, DARK)  # door frame
    m.rect_x(cargo["rear"], x0, -0.26, 0.26, 1.0, 1.12, (205, 210, 212))
    _rear_lamps(m, cargo["rear"], x0, W, (1.02, 1.24), (1.27, 1.42), 0.36, y_out=0.1)
    _side_wheels(m, {"left": m.box(-L / 2, 2.15, 0.9, W / 2 - 0.03, 0.5, 0.95, DARK)["left"],
                     "right": m.box(-L / 2, 2.15, -W / 2 + 0.03, -0.9, 0.5, 0.95, DARK)["right"]},
                 W - 0.06, r, axles)
    m.box(-L / 2, -L / 2 + 0.08, -1.1, 1.1, 0.42, 0.56, (60, 60, 62))  # underride bar
    return m.build()


def _bus(color) -> Mesh:
    L, W, H = BUS
    m = MeshBuilder()
    r = 0.5
    axles = (-3.2, 3.9)
    _wheels(m, L, W, r, axles, track_in=0.05, tyre_w=0.4)
    body = m.box(-L / 2, L / 2, -W / 2, W / 2, 0.32, H, color)
    x0, x1 = -L / 2, L / 2
    m.rect_x(body["rear"], x0, -W / 2, W / 2, 0.32, 0.55, DARK)
    m.rect_x(body["rear"], x0, -1.05, 1.05, 2.05, 2.95, WINDOW)
    m.rect_x(body["rear"], x0, -0.26, 0.26, 0.6, 0.72, (205, 210, 212))
    _rear_lamps(m, body["rear"], x0, W, (0.75, 1.15), (1.18, 1.36), 0.27)
    m.rect_x(body["front"], x1, -1.15, 1.15, 1.0, 2.85, WINDOW)
    m.rect_x(body["front"], x1, -1.0, 1.0, 2.9, 3.06, (20, 40, 60))
    m.rect_x(body["front"], x1, -W / 2, W / 2, 0.32, 0.55, DARK)
    for side, name in ((1, "left"), (-1, "right")):
        y = side * W / 2
        m.rect_y(body[name], y, -5.8, 5.5, 1.15, 2.8, (30, 30, 32))  # window band frame
        for i in range(6):
            xa = -5.7 + i * 1.72
            m.rect_y(body[name], y, xa, xa + 1.6, 1.22, 2.72, WINDOW, shaded=True)
        if side < 0:
            m.rect_y(body[name], y, 4.4, 5.45, 0.4, 2.78, WINDOW, shaded=True)  # door
    _side_wheels(m, body, W, r, axles)
    return m.build()


@lru_cache(maxsize=64)
def vehicle_mesh(subclass: str, color: tuple) -> Mesh:
    if subclass in CARS:
        return _car(subclass, color)
    if subclass == "box_truck":
        return _truck(color)
    if subclass == "city_bus":
        return _bus(color)
    raise ValueError(subclass)


# ----------------------------------------------------------------------------- street furniture

HOUSING = (0.32, 0.42, 1.1)  # depth, width, height
LIGHT_HEIGHT = 4.6  # housing centre above the road


@lru_cache(maxsize=4)
def traffic_light_mesh(reach: float) -> Mesh:
    """Mast-arm light: pole at the model origin, housing ``reach`` m to its left (over the
    road), lamps facing -x (towards the traffic)."""
    m = MeshBuilder()
    grey = (95, 98, 100)
    m.box(-0.09, 0.09, -0.09, 0.09, 0.0, 5.85, grey, group="pole")
    m.box(-0.06, 0.06, 0.0, reach + 0.35, 5.55, 5.7, grey, group="pole")
    dx, w, h = HOUSING
    zc = LIGHT_HEIGHT
    m.box(-0.03, 0.03, reach - 0.03, reach + 0.03, zc + h / 2, 5.55, grey, group="pole")
    housing = m.box(-dx / 2, dx / 2, reach - w / 2, reach + w / 2, zc - h / 2, zc + h / 2, (28, 36, 30),
                    group="housing")
    for dz, tag in ((0.34, "tl_red"), (0.0, "tl_yellow"), (-0.34, "tl_green")):
        m.disc_x(housing["rear"], -dx / 2, reach, zc + dz, 0.125, (0, 0, 0), n=12, tag=tag)
    for dz in (0.34, 0.0, -0.34):  # visors
        m.box(-dx / 2 - 0.16, -dx / 2, reach - 0.15, reach + 0.15, zc + dz + 0.13, zc + dz + 0.155,
              (24, 30, 26), group="visor")
    return m.build()


CONE = (0.7, 0.17, 0.035)  # m: height, base and tip radius of a traffic cone's body
CONE_BAND = (0.32, 0.46)  # m: the white retro-reflective band


@lru_cache(maxsize=1)
def cone_mesh() -> Mesh:
    """A traffic cone at the model origin: a square black base and an eight-sided orange
    body with a white band."""
    m = MeshBuilder()
    m.box(-0.19, 0.19, -0.19, 0.19, 0.0, 0.03, (30, 30, 30), group="body")
    h, r0, r1 = CONE
    a = np.arange(9) * 2 * np.pi / 8

    def radius(z: float) -> float:
        return r0 + (r1 - r0) * (z - 0.03) / (h - 0.03)

    orange, white = (20, 95, 240), (235, 235, 235)  # BGR
    for z0, z1, colour in ((0.03, CONE_BAND[0], orange), (CONE_BAND[0], CONE_BAND[1], white), (CONE_BAND[1], h, orange)):
        q0, q1 = radius(z0), radius(z1)
        for k in range(8):
            quad = [(q0 * np.cos(a[k]), q0 * np.sin(a[k]), z0), (q0 * np.cos(a[k + 1]), q0 * np.sin(a[k + 1]), z0),
                    (q1 * np.cos(a[k + 1]), q1 * np.sin(a[k + 1]), z1), (q1 * np.cos(a[k]), q1 * np.sin(a[k]), z1)]
            m.face(quad, colour, inside=(0.0, 0.0, (z0 + z1) / 2), group="body")
    m.face([(r1 * np.cos(t), r1 * np.sin(t), h) for t in a[:8]], orange, inside=(0.0, 0.0, 0.0), group="body")
    return m.build()


SIGN_BOTTOM = 2.0  # m, lower edge of the plates
#: width, height (m) of the plates: the stop octagon, the km/h ring, the US limit plate, the
#: EU bump triangle (0.9 m side) and the US bump diamond
PLATES = {("stop", "unknown"): (0.9, 0.9), ("speed_limit", "km/h"): (0.6, 0.6), ("speed_limit", "mph"): (0.6, 0.75),
          ("speed_bump", "km/h"): (0.9, 0.78), ("speed_bump", "mph"): (0.9, 0.9)}


def texture_key(kind: str, value: int | None, unit: str) -> str:
    return f"{kind}:{value if value is not None else ''}:{unit}"


@lru_cache(maxsize=32)
def sign_mesh(kind: str, value: int | None, unit: str) -> Mesh:
    """Post at the model origin, plate facing -x."""
    w, h = PLATES[(kind, unit)]
    m = MeshBuilder()
    m.box(-0.03, 0.03, -0.03, 0.03, 0.0, SIGN_BOTTOM + h - 0.05, (140, 142, 145), group="pole")
    x = -0.05
    z0, z1 = SIGN_BOTTOM, SIGN_BOTTOM + h
    # textured quad, corners as the viewer sees them: top-left, top-right, bottom-right, bottom-left
    m.face([(x, w / 2, z1), (x, -w / 2, z1), (x, -w / 2, z0), (x, w / 2, z0)], (255, 255, 255),
           inside=(0.0, 0.0, (z0 + z1) / 2), group="plate", shaded=False,
           texture=texture_key(kind, value, unit))
    return m.build()


# ----------------------------------------------------------------------------- projection


def camera_transform(camera, inst) -> tuple[np.ndarray, np.ndarray]:
    """``A, b`` with ``p_cam = p_model @ A.T + b`` for an instance."""
    Rc = camera.R.T
    return Rc @ inst.R, Rc @ (inst.position - camera.t)


def clip_near(P: np.ndarray, zn: float = Z_NEAR) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon to ``z >= zn``."""
    out = []
    n = len(P)
    for i in range(n):
        a, b = P[i], P[(i + 1) % n]
        ina, inb = a[2] >= zn, b[2] >= zn
        if ina:
            out.append(a)
        if ina != inb:
            t = (zn - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


def project(K: np.ndarray, P: np.ndarray) -> np.ndarray:
    z = np.maximum(P[:, 2], 1e-6)
    return np.column_stack((K[0, 0] * P[:, 0] / z + K[0, 2], K[1, 1] * P[:, 1] / z + K[1, 2]))


def mesh_box(mesh: Mesh, inst, camera, group: str) -> tuple[float, float, float, float] | None:
    """Unclipped pixel box of the projected polygons of ``group`` (near-plane clipped)."""
    A, b = camera_transform(camera, inst)
    K = camera.intrinsics.K
    V = mesh.verts[mesh.group_verts[group]] @ A.T + b
    if (V[:, 2] >= Z_NEAR).all():
        uv = project(K, V)
        return (float(uv[:, 0].min()), float(uv[:, 1].min()), float(uv[:, 0].max()), float(uv[:, 1].max()))
    V = mesh.verts @ A.T + b
    pts = []
    for i in mesh.group_polys[group]:
        P = V[mesh.start[i]:mesh.start[i] + mesh.count[i]]
        if (P[:, 2] < Z_NEAR).any():
            P = clip_near(P)
            if len(P) == 0:
                continue
        pts.append(P)
    if not pts:
        return None
    uv = project(K, np.concatenate(pts))
    return (float(uv[:, 0].min()), float(uv[:, 1].min()), float(uv[:, 0].max()), float(uv[:, 1].max()))


# ----------------------------------------------------------------------------- pedestrians

STRIDE = 1.4  # m per full gait cycle
# (joint a, joint b, width as a fraction of the height, colour index: 0 shirt, 1 trousers, 2 skin, 3 shoes)
LIMBS = {
    "left": (("left_hip", "left_knee", 0.075, 1), ("left_knee", "left_ankle", 0.062, 1),
             ("left_ankle", "left_toe", 0.05, 3),
             ("left_shoulder", "left_elbow", 0.05, 0), ("left_elbow", "left_wrist", 0.04, 2)),
    "right": (("right_hip", "right_knee", 0.075, 1), ("right_knee", "right_ankle", 0.062, 1),
              ("right_ankle", "right_toe", 0.05, 3),
              ("right_shoulder", "right_elbow", 0.05, 0), ("right_elbow", "right_wrist", 0.04, 2)),
}


def pedestrian_joints(height: float, phase: float, walking: bool) -> dict[str, np.ndarray]:
    """Model-frame joints (x forward, y left, z up) of a figure ``height`` tall at gait
    ``phase`` (rad); arms swing against the legs."""
    H = height
    swing = 0.42 * math.sin(phase) if walking else 0.0
    j: dict[str, np.ndarray] = {}
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        a = swing * sgn
        bend = (0.55 * max(0.0, -math.sin(phase * 1.0 + (0 if sgn > 0 else math.pi))) + 0.05) if walking else 0.03
        hip = np.array([0.0, sgn * 0.055 * H, 0.53 * H])
        knee = hip + 0.245 * H * np.array([math.sin(a), 0.0, -math.cos(a)])
        ankle = knee + 0.245 * H * np.array([math.sin(a - bend), 0.0, -math.cos(a - bend)])
        shoulder = np.array([0.0, sgn * 0.115 * H, 0.815 * H])
        aa = -0.8 * a
        elbow = shoulder + 0.17 * H * np.array([math.sin(aa), 0.012 * sgn, -math.cos(aa)])
        wrist = elbow + 0.15 * H * np.array([math.sin(aa + 0.3), 0.0, -math.cos(aa + 0.3)])
        j[f"{side}_hip"], j[f"{side}_knee"], j[f"{side}_ankle"] = hip, knee, ankle
        j[f"{side}_toe"] = ankle + np.array([0.13, 0.0, -0.02])
        j[f"{side}_shoulder"], j[f"{side}_elbow"], j[f"{side}_wrist"] = shoulder, elbow, wrist
    head = np.array([0.01, 0.0, 0.935 * H])
    r = 0.062 * H
    j["head"] = head
    j["neck"] = np.array([0.0, 0.0, 0.86 * H])
    j["nose"] = head + np.array([r * 0.95, 0.0, -0.1 * r])
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        j[f"{side}_eye"] = head + np.array([r * 0.8, sgn * 0.35 * r, 0.2 * r])
        j[f"{side}_ear"] = head + np.array([0.0, sgn * r, 0.0])
    return j


def head_radius(height: float) -> float:
    return 0.062 * height


def figure_bounds(inst) -> tuple[np.ndarray, np.ndarray]:
    """Model-frame 3D box of a standing figure (size stays constant while walking)."""
    H = inst.info["height"]
    return np.array([-0.22, -0.28, 0.0]), np.array([0.22, 0.28, H])


def figure_points(inst) -> np.ndarray:
    """Model-frame points whose projection bounds the figure (joints, head and limb outline)."""
    j = inst.joints
    H = inst.info["height"]
    r = head_radius(H)
    pts = [p for name, p in j.items() if name not in ("head",)]
    c = j["head"]
    for d in ((0, r, 0), (0, -r, 0), (0, 0, r), (0, 0, -r), (r, 0, 0), (-r, 0, 0)):
        pts.append(c + np.array(d))
    w = 0.04 * H
    for name in ("left_shoulder", "right_shoulder", "left_hip", "right_hip", "left_ankle", "right_ankle",
                 "left_toe", "right_toe", "left_wrist", "right_wrist"):
        p = j[name]
        for d in ((0, w, 0), (0, -w, 0), (w, 0, 0), (-w, 0, 0), (0, 0, -0.03)):
            pts.append(p + np.array(d))
    return np.array(pts)


def figure_box(inst, camera) -> tuple[float, float, float, float] | None:
    A, b = camera_transform(camera, inst)
    P = figure_points(inst) @ A.T + b
    if (P[:, 2] < Z_NEAR).any():
        return None
    uv = project(camera.intrinsics.K, P)
    return (float(uv[:, 0].min()), float(uv[:, 1].min()), float(uv[:, 0].max()), float(uv[:, 1].max()))


def keypoints(inst, camera) -> list[schema.Keypoint]:
    k = camera.intrinsics
    A, b = camera_transform(camera, inst)
    names = list(COCO_KEYPOINTS)
    P = np.array([inst.joints[n] for n in names])
    ego = inst.to_ego(P)
    cam = P @ A.T + b
    uv = project(k.K, cam)
    out = []
    for n, e, c, q in zip(names, ego, cam, uv):
        inside = c[2] > Z_NEAR and -0.5 <= q[0] <= k.width - 0.5 and -0.5 <= q[1] <= k.height - 0.5
        out.append(schema.Keypoint(name=n, uv=[round(float(q[0]), 3), round(float(q[1]), 3)],
                                   score=1.0 if inside else 0.0,
                                   xyz=[round(float(v), 4) for v in e]))
    return out
