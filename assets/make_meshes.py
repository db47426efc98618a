#!/usr/bin/env python3
"""Procedural low-poly meshes for the `twin` road-scene digital twin.

Run from the repository root::

    python assets/make_meshes.py [--out assets/meshes] [--preview]

Writes one binary glTF (``<class>.glb``) per object class, a ``manifest.json``
(file name, nominal size, sha256, face count, facing, generator path per class)
and, with ``--preview``, ``preview.png`` (all meshes rendered side by side with
a small numpy z-buffer rasteriser; needs Pillow).

Only numpy and trimesh are needed to build and export the meshes. All
primitives (boxes, slabs, lofts/cylinders/spheres, tori, extruded profiles, a
stroke font) are built here with numpy, so the output does not depend on
trimesh's primitive generators; a part is "unioned" by concatenation only (no
boolean engine). The same code gives the same GLB bytes on every run.

Conventions (shared by every mesh)
----------------------------------
* Units are metres; right-handed, **z up**.  The vertex data are stored in
  this z-up frame as they are; they are NOT converted to glTF's y-up
  convention, so a generic glTF viewer shows them lying on their back
  (rotate -90 deg about x to view them upright).  ``trimesh.load`` returns the
  z-up data unchanged.
* Ground contact: min z = 0.  Ground-plane centre: the axis-aligned bounding
  box is centred at x = y = 0.
* Vehicles, riders' vehicles and the pedestrian face **+x** (front of the
  vehicle / toes of the feet point to +x); +y is the object's left side.
* Traffic lights and signs FACE THE EGO: their visible face (lamp discs,
  sign legend) points to **-x**, i.e. toward an observer standing at negative
  x and looking along +x.  Place them with yaw = heading of the lane they
  serve + 180 deg, or equivalently so that -x points at the approaching
  traffic.  Text on the plates reads correctly when viewed from -x.
* Colours are per-vertex RGBA (glTF COLOR_0, uint8).  Vertices are not shared
  between faces, so every face has one flat colour and a flat normal.  Body
  panels are neutral light grey (``BODY``) so a renderer can tint them
  (e.g. multiply by a per-instance colour); glass is dark, tyres black,
  rear lamps red, headlights off-white.  Load with ``process=False`` to keep
  the colours exactly (``trimesh.load(p, force="mesh", process=False)``).
* Each mesh has fewer than ``MAX_FACES`` triangles.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
from pathlib import Path

import numpy as np
import trimesh

MAX_FACES = 3000
GENERATOR = "assets/make_meshes.py"
DEFAULT_OUT = Path(__file__).resolve().parent / "meshes"

# ---------------------------------------------------------------- colours --
BODY = (205, 205, 205)  # neutral, tintable body paint
TRIM = (58, 58, 62)  # bumpers, grille, chassis, engine
GLASS = (34, 44, 58)  # windows
TYRE = (22, 22, 22)
HUB = (150, 150, 155)
LAMP_RED = (210, 22, 22)
HEADLAMP = (245, 242, 220)
AMBER = (255, 165, 0)
PLATE = (235, 235, 235)  # number plates
POLE = (125, 127, 132)
HOUSING = (28, 28, 30)
SIGNAL_RED = (235, 20, 20)
SIGNAL_AMBER = (255, 175, 0)
SIGNAL_GREEN = (20, 200, 80)
SIGN_RED = (200, 16, 30)
SIGN_WHITE = (250, 250, 250)
SIGN_BLACK = (15, 15, 15)
SIGN_BACK = (150, 152, 156)  # bare metal back of the plates
CONE_ORANGE = (255, 105, 0)
SKIN = (224, 182, 150)
SHIRT = (200, 200, 200)
TROUSERS = (62, 68, 88)
SHOE = (30, 26, 24)
HAIR = (60, 40, 28)

# ------------------------------------------------------------- class table --
# nominal size = [length x, width y, height z] of the axis-aligned bounding box
CLASSES = {
    "car": {"size": [4.50, 1.80, 1.50], "facing": "+x"},
    "truck": {"size": [8.00, 2.50, 3.20], "facing": "+x"},
    "bus": {"size": [12.00, 2.55, 3.20], "facing": "+x"},
    "motorcycle": {"size": [2.10, 0.80, 1.40], "facing": "+x"},
    "bicycle": {"size": [1.80, 0.60, 1.10], "facing": "+x"},
    "pedestrian": {"size": [0.50, 0.60, 1.75], "facing": "+x"},
    "traffic_light": {"size": [0.70, 0.52, 4.50], "facing": "-x"},
    "stop_sign": {"size": [0.08, 0.75, 2.20], "facing": "-x"},
    "speed_limit_sign": {"size": [0.08, 0.60, 2.20], "facing": "-x"},
    "cone": {"size": [0.30, 0.30, 0.70], "facing": "+x"},
}

# ---------------------------------------------------------- geometry utils --


def _rgba(color) -> np.ndarray:
    c = list(color)
    if len(c) == 3:
        c.append(255)
    return np.asarray(c, dtype=np.uint8)


def _face_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    tri = v[f]
    return np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])


def _frame(direction) -> np.ndarray:
    """Rotation matrix whose third column is the unit vector `direction`."""
    w = np.asarray(direction, dtype=float)
    w = w / np.linalg.norm(w)
    a = np.array([1.0, 0.0, 0.0]) if abs(w[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = a - a.dot(w) * w
    u /= np.linalg.norm(u)
    v = np.cross(w, u)
    return np.column_stack([u, v, w])


def _triangulate(poly: np.ndarray) -> list[tuple[int, int, int]]:
    """Ear-clipping triangulation of a simple CCW polygon (N x 2)."""

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    idx = list(range(len(poly)))
    tris = []
    guard = 0
    while len(idx) > 3 and guard < 10000:
        guard += 1
        m = len(idx)
        for k in range(m):
            ia, ib, ic = idx[k - 1], idx[k], idx[(k + 1) % m]
            a, b, c = poly[ia], poly[ib], poly[ic]
            if cross(a, b, c) <= 1e-12:
                continue  # reflex or degenerate corner
            inside = False
            for j in idx:
                if j in (ia, ib, ic):
                    continue
                p = poly[j]
                if cross(a, b, p) >= 0 and cross(b, c, p) >= 0 and cross(c, a, p) >= 0:
                    inside = True
                    break
            if not inside:
                tris.append((ia, ib, ic))
                del idx[k]
                break
        else:  # no ear found (numerically degenerate); clip anyway
            tris.append((idx[-1], idx[0], idx[1]))
            del idx[0]
    tris.append(tuple(idx))
    return tris


def arch(cx: float, cz: float, r: float, z_cut: float, n: int = 9) -> list[tuple[float, float]]:
    """Wheel-arch points (x, z), left to right over the top, of a circle
    (cx, cz, r) cut by the horizontal line z = z_cut (for body profiles)."""
    t0 = math.asin(max(-1.0, min(1.0, (z_cut - cz) / r)))
    ts = np.linspace(math.pi - t0, t0, n)
    return [(cx + r * math.cos(t), cz + r * math.sin(t)) for t in ts]


# ------------------------------------------------------------ mesh builder --


class MeshBuilder:
    """Accumulates closed parts with one RGBA colour per face."""

    def __init__(self) -> None:
        self._v: list[np.ndarray] = []
        self._f: list[np.ndarray] = []
        self._c: list[np.ndarray] = []
        self._n = 0

    # -- low level ---------------------------------------------------------
    def add(self, v, f, colors, orient: str = "volume") -> None:
        """Add a closed part. `colors` is one colour or one per face.
        orient: "volume" flips the part if its signed volume is negative,
        "convex" orients every face away from the vertex centroid."""
        v = np.asarray(v, dtype=float)
        f = np.asarray(f, dtype=np.int64).reshape(-1, 3)
        n = _face_normals(v, f)
        keep = np.linalg.norm(n, axis=1) > 1e-12  # drop degenerate triangles
        colors = np.asarray(colors)
        if colors.ndim == 1 or (colors.ndim == 2 and len(colors) == 1 and len(f) != 1):
            colors = np.tile(_rgba(colors.reshape(-1)), (len(f), 1))
        else:
            colors = np.stack([_rgba(c) for c in colors])
        f, n, colors = f[keep], n[keep], colors[keep]
        if orient == "convex":
            out = v[f].mean(axis=1) - v.mean(axis=0)
            flip = np.einsum("ij,ij->i", n, out) < 0
            f[flip] = f[flip][:, ::-1]
        elif orient == "volume":
            tri = v[f]
            vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()
            if vol < 0:
                f = f[:, ::-1]
        self._v.append(v)
        self._f.append(f + self._n)
        self._c.append(colors)
        self._n += len(v)

    # -- convex pieces -----------------------------------------------------
    def hexa(self, pts8, color) -> None:
        """Convex hexahedron; corners 0-3 one quad, 4-7 the opposite quad."""
        quads = [(0, 1, 2, 3), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]
        f = [(a, b, c) for a, b, c, d in quads] + [(a, c, d) for a, b, c, d in quads]
        self.add(pts8, f, color, orient="convex")

    def box(self, lo, hi, color) -> None:
        x0, y0, z0 = lo
        x1, y1, z1 = hi
        pts = [(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0),
               (x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)]
        self.hexa(pts, color)

    def slab(self, quad, offset, color) -> None:
        """Thin plate: planar quad (4 x 3, in order) swept by vector `offset`."""
        q = np.asarray(quad, dtype=float)
        self.hexa(np.vstack([q, q + np.asarray(offset, dtype=float)]), color)

    def slab_x(self, x, y0, y1, z0, z1, dx, color) -> None:
        """Rectangle in the plane x = const, swept along x by dx."""
        self.slab([(x, y0, z0), (x, y1, z0), (x, y1, z1), (x, y0, z1)], (dx, 0, 0), color)

    def slab_y(self, y, x0, x1, z0, z1, dy, color) -> None:
        """Rectangle in the plane y = const, swept along y by dy."""
        self.slab([(x0, y, z0), (x1, y, z0), (x1, y, z1), (x0, y, z1)], (0, dy, 0), color)

    def prism_y(self, pts_xz, y0, y1, color) -> None:
        """Convex polygon in x-z swept from y0 to y1 (any vertex count)."""
        pts = np.asarray(pts_xz, dtype=float)
        n = len(pts)
        v = np.vstack([np.column_stack([pts[:, 0], np.full(n, y0), pts[:, 1]]),
                       np.column_stack([pts[:, 0], np.full(n, y1), pts[:, 1]])])
        f = [(0, i, i + 1) for i in range(1, n - 1)]
        f += [(n, n + i + 1, n + i) for i in range(1, n - 1)]
        for i in range(n):
            j = (i + 1) % n
            f += [(i, j, j + n), (i, j + n, i + n)]
        self.add(v, f, color, orient="convex")

    # -- surfaces of revolution ----------------------------------------------
    def loft(self, rings, color, sections=16, transform=None, closed=False,
             cap_color=None, phase=0.0) -> None:
        """Stack of elliptical rings [(z, rx, ry), ...] about the local z axis.
        Open ends are capped (or collapse to a pole when the radius is 0);
        closed=True joins the last ring to the first (tori)."""
        rings = np.asarray(rings, dtype=float)
        m = len(rings)
        th = phase + 2 * math.pi * np.arange(sections) / sections
        c, s = np.cos(th), np.sin(th)
        v = np.concatenate([np.column_stack([rx * c, ry * s, np.full(sections, z)])
                            for z, rx, ry in rings])
        f = []
        cols = []
        side = _rgba(color)
        cap = _rgba(cap_color if cap_color is not None else color)
        last = m if closed else m - 1
        for i in range(last):
            i2 = (i + 1) % m
            for k in range(sections):
                k2 = (k + 1) % sections
                a, b = i * sections + k, i * sections + k2
                cc, d = i2 * sections + k2, i2 * sections + k
                f += [(a, b, cc), (a, cc, d)]
                cols += [side, side]
        extra = []
        if not closed:
            for end, sign in ((0, -1), (m - 1, 1)):
                z, rx, ry = rings[end]
                if rx <= 0 or ry <= 0:
                    continue
                ci = len(v) + len(extra)
                extra.append((0.0, 0.0, z))
                for k in range(sections):
                    a, b = end * sections + k, end * sections + (k + 1) % sections
                    f.append((ci, b, a) if sign < 0 else (ci, a, b))
                    cols.append(cap)
        if extra:
            v = np.vstack([v, np.asarray(extra)])
        if transform is not None:
            t = np.asarray(transform, dtype=float)
            v = v @ t[:3, :3].T + t[:3, 3]
        self.add(v, f, cols, orient="volume")

    def frustum(self, p0, p1, r0, r1, color, sections=16, cap_color=None, phase=0.0) -> None:
        """Truncated cone (cylinder when r0 == r1) from point p0 to p1."""
        p0 = np.asarray(p0, dtype=float)
        p1 = np.asarray(p1, dtype=float)
        length = np.linalg.norm(p1 - p0)
        t = np.eye(4)
        t[:3, :3] = _frame(p1 - p0)
        t[:3, 3] = p0
        self.loft([(0.0, r0, r0), (length, r1, r1)], color, sections, t,
                  cap_color=cap_color, phase=phase)

    def cylinder(self, p0, p1, r, color, sections=16, cap_color=None, phase=0.0) -> None:
        self.frustum(p0, p1, r, r, color, sections, cap_color, phase)

    def ellipsoid(self, center, radii, color, sections=14, stacks=8) -> None:
        rx, ry, rz = radii
        phis = np.linspace(-math.pi / 2, math.pi / 2, stacks + 1)
        rings = [(rz * math.sin(p), rx * math.cos(p), ry * math.cos(p)) for p in phis]
        rings[0] = (-rz, 0.0, 0.0)
        rings[-1] = (rz, 0.0, 0.0)
        t = np.eye(4)
        t[:3, 3] = center
        self.loft(rings, color, sections, t)

    def capsule(self, p0, p1, r, color, sections=10, stacks=3) -> None:
        """Cylinder with hemispherical ends, axis from p0 to p1."""
        p0 = np.asarray(p0, dtype=float)
        p1 = np.asarray(p1, dtype=float)
        length = np.linalg.norm(p1 - p0)
        rings = []
        for p in np.linspace(-math.pi / 2, 0, stacks + 1):
            rings.append((r * math.sin(p), r * math.cos(p), r * math.cos(p)))
        for p in np.linspace(0, math.pi / 2, stacks + 1):
            rings.append((length + r * math.sin(p), r * math.cos(p), r * math.cos(p)))
        rings[0] = (-r, 0.0, 0.0)
        rings[-1] = (length + r, 0.0, 0.0)
        t = np.eye(4)
        t[:3, :3] = _frame(p1 - p0)
        t[:3, 3] = p0
        self.loft(rings, color, sections, t)

    def torus(self, center, axis, major, minor, color, sections=24, minor_sections=6) -> None:
        phis = np.linspace(-math.pi, math.pi, minor_sections, endpoint=False)
        rings = [(minor * math.sin(p), major + minor * math.cos(p), major + minor * math.cos(p))
                 for p in phis]
        t = np.eye(4)
        t[:3, :3] = _frame(axis)
        t[:3, 3] = center
        self.loft(rings, color, sections, t, closed=True)

    # -- extrusion -----------------------------------------------------------
    def extrude_y(self, profile, y0, y1, color, edge_colors=None, taper=0.0) -> None:
        """Simple polygon in the x-z plane (any orientation, may be concave)
        extruded from y0 to y1 (y0 < y1).  `edge_colors[i]` colours the wall
        of edge i -> i+1 (default `color`); caps use `color`.  `taper` shrinks
        y linearly with height (tumblehome): at the top y is scaled by
        (1 - taper) about the centre line."""
        p = np.asarray(profile, dtype=float)
        area = 0.5 * np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])
        if area < 0:
            p = p[::-1]
            if edge_colors is not None:
                ec = list(edge_colors)
                edge_colors = [ec[(len(p) - 2 - i) % len(p)] for i in range(len(p))]
        n = len(p)
        edge_colors = edge_colors or [color] * n
        v = np.vstack([np.column_stack([p[:, 0], np.full(n, y0), p[:, 1]]),
                       np.column_stack([p[:, 0], np.full(n, y1), p[:, 1]])])
        f, cols, want = [], [], []
        for a, b, c in _triangulate(p):
            f += [(a, b, c), (c + n, b + n, a + n)]  # CCW in x-z => normal -y
            cols += [color, color]
            want += [(0, -1, 0), (0, 1, 0)]
        for i in range(n):
            j = (i + 1) % n
            d = p[j] - p[i]
            out = (d[1], 0.0, -d[0])
            f += [(i, j, j + n), (i, j + n, i + n)]
            cols += [edge_colors[i]] * 2
            want += [out, out]
        f = np.asarray(f)
        flip = np.einsum("ij,ij->i", _face_normals(v, f), np.asarray(want)) < 0
        f[flip] = f[flip][:, ::-1]
        if taper:
            zmin, zmax = p[:, 1].min(), p[:, 1].max()
            yc = 0.5 * (y0 + y1)
            k = 1.0 - taper * (v[:, 2] - zmin) / (zmax - zmin)
            v[:, 1] = yc + (v[:, 1] - yc) * k
        self.add(v, f, cols, orient="none")

    # -- text ------------------------------------------------------------------
    def text_x(self, text, x, y_center, z_center, unit, color, stroke=0.9,
               thickness=0.003, spacing=1.6) -> None:
        """Stroke-font text on the plane x = `x`, readable from -x, swept
        toward -x by `thickness`.  Glyph cell is 4 x 6 `unit`s."""
        width = len(text) * 4 + (len(text) - 1) * spacing
        h = 0.5 * stroke * unit
        for ci, ch in enumerate(text):
            u0 = -0.5 * width + ci * (4 + spacing)
            for (ua, va), (ub, vb) in GLYPHS[ch]:
                a = np.array([u0 + ua, va - 3.0]) * unit
                b = np.array([u0 + ub, vb - 3.0]) * unit
                d = (b - a) / np.linalg.norm(b - a)
                nrm = np.array([-d[1], d[0]])
                a, b = a - d * h, b + d * h
                quad2 = [a - nrm * h, b - nrm * h, b + nrm * h, a + nrm * h]
                # viewer at -x looking +x: screen right = -y, screen up = +z
                quad = [(x, y_center - q[0], z_center + q[1]) for q in quad2]
                self.slab(quad, (-thickness, 0, 0), color)

    # -- result --------------------------------------------------------------
    def build(self, name: str) -> trimesh.Trimesh:
        v = np.concatenate(self._v)
        f = np.concatenate(self._f)
        c = np.concatenate(self._c)
        lo, hi = v.min(axis=0), v.max(axis=0)
        v = v - np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), lo[2]])
        # one vertex per face corner: flat colours and flat normals
        vv = np.round(v[f].reshape(-1, 3), 6) + 0.0  # +0.0 removes -0.0
        ff = np.arange(len(vv), dtype=np.int64).reshape(-1, 3)
        vc = np.repeat(c, 3, axis=0)
        mesh = trimesh.Trimesh(vertices=vv, faces=ff, vertex_colors=vc, process=False)
        mesh.metadata["name"] = name
        return mesh


# ------------------------------------------------------------- stroke font --
def _poly(*pts):
    return [(pts[i], pts[i + 1]) for i in range(len(pts) - 1)]


GLYPHS = {
    "S": _poly((4, 6), (0, 6), (0, 3), (4, 3), (4, 0), (0, 0)),
    "T": [((0, 6), (4, 6)), ((2, 6), (2, 0))],
    "O": _poly((0, 0), (4, 0), (4, 6), (0, 6), (0, 0)),
    "P": _poly((0, 0), (0, 6), (4, 6), (4, 3), (0, 3)),
    "E": _poly((4, 0), (0, 0), (0, 6), (4, 6)) + [((0, 3), (3, 3))],
    "D": _poly((0, 0), (0, 6), (2.8, 6), (4, 4.8), (4, 1.2), (2.8, 0), (0, 0)),
    "L": _poly((0, 6), (0, 0), (4, 0)),
    "I": [((2, 0), (2, 6)), ((1, 0), (3, 0)), ((1, 6), (3, 6))],
    "M": _poly((0, 0), (0, 6), (2, 3), (4, 6), (4, 0)),
    "0": _poly((0, 0), (4, 0), (4, 6), (0, 6), (0, 0)),
    "5": _poly((4, 6), (0, 6), (0, 3.4), (4, 3.4), (4, 0), (0, 0)),
}


# ----------------------------------------------------------------- helpers --
def _wheel(b: MeshBuilder, x, y, z, r, width, sections=18, hub_r=None) -> None:
    """Car-type wheel: black tyre cylinder with a grey hub disc, axis y."""
    # phase pi/2 puts a rim vertex at the very bottom, so the tyre touches z = 0
    b.cylinder((x, y - width / 2, z), (x, y + width / 2, z), r, TYRE, sections,
               phase=math.pi / 2)
    hr = hub_r if hub_r is not None else 0.58 * r
    b.cylinder((x, y - width / 2 - 0.006, z), (x, y + width / 2 + 0.006, z), hr, HUB, 10)


def _both_sides(fn, *args):
    for side in (1.0, -1.0):
        fn(side, *args)


# ---------------------------------------------------------------- vehicles --
def make_car() -> trimesh.Trimesh:
    b = MeshBuilder()
    hw = 0.87  # half width of the body shell (mirrors reach 0.90)
    axle, wr = 1.35, 0.32
    zb = 0.22
    body = [(-2.20, zb)]
    body += arch(-axle, wr, 0.39, zb)
    body += arch(axle, wr, 0.39, zb)
    body += [(2.20, zb), (2.238, 0.32), (2.238, 0.58), (2.19, 0.72), (1.90, 0.81),
             (1.05, 0.90), (-1.55, 0.93), (-1.97, 0.93), (-2.20, 0.88),
             (-2.238, 0.76), (-2.238, 0.32)]  # lamps etc. add 0.012
    b.extrude_y(body, -hw, hw, BODY)

    # greenhouse with slanted windshield and rear window, tumblehome
    gh = [(-1.72, 0.86), (1.10, 0.86), (0.15, 1.46), (0.0, 1.50), (-0.95, 1.50), (-1.08, 1.47)]
    ghw, taper = 0.80, 0.16
    b.extrude_y(gh, -ghw, ghw, GLASS, edge_colors=[BODY, GLASS, BODY, BODY, BODY, GLASS],
                taper=taper)

    def side_pt(side, x, z, out=0.0):
        k = 1.0 - taper * (z - 0.86) / (1.50 - 0.86)
        return (x, side * (ghw * k + out), z)

    def pillars(side):
        off = (0.0, side * 0.012, 0.0)
        for quad in (
            [(1.10, 0.86), (0.15, 1.46), (0.02, 1.46), (0.97, 0.86)],  # A
            [(-0.30, 0.86), (-0.20, 0.86), (-0.20, 1.47), (-0.30, 1.47)],  # B
            [(-1.72, 0.86), (-1.38, 0.86), (-0.98, 1.47), (-1.08, 1.47)],  # C
            [(0.05, 1.43), (-1.0, 1.43), (-1.0, 1.49), (0.05, 1.49)],  # roof rail
        ):
            b.slab([side_pt(side, x, z) for x, z in quad], off, BODY)
        y0, y1 = sorted((side * 0.80, side * 0.90))
        b.box((0.86, y0, 0.90), (0.98, y1, 1.00), BODY)  # wing mirror

    _both_sides(pillars)

    # front: headlights + grille; rear: lamps, number plate; bumpers
    for s in (1, -1):
        y0, y1 = sorted((s * 0.52, s * 0.80))
        b.slab_x(2.238, y0 - 0.02, y1 + 0.02, 0.48, 0.62, 0.006, TRIM)  # lamp surround
        b.slab_x(2.238, y0, y1, 0.50, 0.60, 0.012, HEADLAMP)
        b.slab_x(-2.238, y0, y1, 0.60, 0.73, -0.012, LAMP_RED)  # rear lamps (red)
    b.slab_x(2.238, -0.42, 0.42, 0.38, 0.52, 0.010, TRIM)  # grille
    b.slab_x(-2.238, -0.26, 0.26, 0.42, 0.54, -0.006, PLATE)  # rear number plate
    b.slab_x(2.238, -0.86, 0.86, 0.26, 0.34, 0.008, TRIM)  # front bumper strip
    b.slab_x(-2.238, -0.86, 0.86, 0.26, 0.34, -0.008, TRIM)  # rear bumper strip

    for x in (axle, -axle):
        for s in (1, -1):
            _wheel(b, x, s * 0.72, wr, wr, 0.21)
    return b.build("car")


def make_truck() -> trimesh.Trimesh:
    b = MeshBuilder()
    # cargo box (tintable), chassis, underride guard, rear lamps
    b.box((-3.985, -1.25, 1.05), (1.55, 1.25, 3.2), BODY)
    b.box((-3.9, -0.5, 0.65), (3.75, 0.5, 1.05), TRIM)  # chassis frame
    b.box((-3.98, -1.1, 0.42), (-3.86, 1.1, 0.58), TRIM)  # underride bar
    for s in (1, -1):
        y0, y1 = sorted((s * 0.85, s * 1.15))
        b.slab_x(-3.985, y0, y1, 1.10, 1.32, -0.015, LAMP_RED)
    b.slab_x(-3.985, -0.02, 0.02, 1.10, 3.15, -0.008, TRIM)  # door split
    for y in (-0.9, 0.9):
        b.slab_x(-3.985, y - 0.04, y + 0.04, 1.5, 2.8, -0.008, TRIM)  # door bars

    # cab
    fa, wr = 3.0, 0.5
    zb = 0.6
    cab = [(1.65, zb)] + arch(fa, wr, 0.58, zb) + [
        (3.97, zb), (3.97, 1.60), (3.85, 2.75), (3.70, 2.96), (3.50, 3.0), (1.65, 3.0)]
    ec = [BODY] * len(cab)
    ec[len(cab) - 5] = GLASS  # windshield: (3.97, 1.60) -> (3.85, 2.75)
    b.extrude_y(cab, -1.2, 1.2, BODY, edge_colors=ec)
    # roof deflector
    b.prism_y([(3.35, 3.0), (1.70, 3.0), (1.70, 3.18), (2.20, 3.18)], -1.05, 1.05, BODY)
    for s in (1.0, -1.0):
        off = (0, s * 0.012, 0)
        y = s * 1.2
        b.slab([(2.45, y, 1.95), (3.80, y, 1.95), (3.71, y, 2.80), (2.45, y, 2.80)], off, GLASS)
        y0, y1 = sorted((s * 1.20, s * 1.25))
        b.box((3.72, y0, 2.0), (3.80, y1, 2.35), TRIM)  # mirror
    b.slab_x(3.97, -0.75, 0.75, 0.85, 1.50, 0.02, TRIM)  # grille
    for s in (1, -1):
        y0, y1 = sorted((s * 0.82, s * 1.12))
        b.slab_x(3.97, y0, y1, 0.85, 1.05, 0.02, HEADLAMP)
        y0, y1 = sorted((s * 1.0, s * 1.12))
        b.slab_x(3.97, y0, y1, 1.10, 1.20, 0.02, AMBER)
    b.box((3.84, -1.2, 0.48), (4.0, 1.2, 0.72), TRIM)  # front bumper
    # fuel tank on the right side
    b.cylinder((0.3, -0.82, 0.78), (1.4, -0.82, 0.78), 0.26, HUB, 14)

    for x in (fa, -1.9, -3.2):
        for s in (1, -1):
            _wheel(b, x, s * 1.05, wr, wr, 0.3, sections=20)
    return b.build("truck")


def make_bus() -> trimesh.Trimesh:
    b = MeshBuilder()
    fa, ra, wr = 3.4, -2.5, 0.5
    zb = 0.3
    hw = 1.26  # panels add 0.014 m per side
    prof = [(-5.95, zb)] + arch(ra, wr, 0.58, zb) + arch(fa, wr, 0.58, zb) + [
        (5.95, zb), (5.99, 0.40), (5.99, 2.90), (5.94, 3.10), (5.80, 3.2),
        (-5.80, 3.2), (-5.94, 3.10), (-5.99, 2.90), (-5.99, 0.40)]
    b.extrude_y(prof, -hw, hw, BODY)

    band = (1.45, 2.75)
    for s in (1.0, -1.0):
        y, off, poff = s * hw, (0, s * 0.008, 0), (0, s * 0.014, 0)
        if s > 0:  # left side: one continuous window band
            b.slab_y(y, -5.7, 5.7, *band, off[1], GLASS)
            pill = np.arange(-5.2, 5.7, 1.35)
        else:  # right side (kerb side): front door, middle door
            b.slab_y(y, -5.7, 4.85, *band, off[1], GLASS)
            b.slab_y(y, 4.95, 5.75, 0.40, 2.75, off[1], GLASS)  # front door
            b.slab_y(y, 0.2, 1.45, 0.40, 2.75, off[1], GLASS)  # middle door
            b.slab_y(y, 0.80, 0.84, 0.40, 2.75, poff[1], TRIM)
            b.slab_y(y, 5.33, 5.37, 0.40, 2.75, poff[1], TRIM)
            pill = np.array([-5.2, -3.85, -2.5, -1.15, 2.2, 3.55])
        for x in pill:
            b.slab_y(y, x - 0.06, x + 0.06, band[0] - 0.02, band[1] + 0.02, poff[1], BODY)
        b.slab_y(y, -5.9, 5.9, 0.42, 0.55, off[1], TRIM)  # rubbing strip
    # front: windshield, destination display, lamps, bumper
    b.slab_x(5.99, -1.18, 1.18, 1.05, 2.72, 0.01, GLASS)
    b.slab_x(5.99, -1.0, 1.0, 2.80, 3.04, 0.01, HOUSING)
    b.slab_x(5.996, -0.85, 0.85, 2.85, 2.99, 0.004, AMBER)
    b.slab_x(5.99, -1.24, 1.24, 0.32, 0.52, 0.01, TRIM)
    b.slab_x(-5.99, -1.24, 1.24, 0.32, 0.52, -0.01, TRIM)
    b.slab_x(-5.99, -1.05, 1.05, 1.95, 2.85, -0.01, GLASS)
    for s in (1, -1):
        y0, y1 = sorted((s * 0.78, s * 1.15))
        b.slab_x(5.99, y0, y1, 0.60, 0.80, 0.01, HEADLAMP)
        y0, y1 = sorted((s * 0.95, s * 1.2))
        b.slab_x(-5.99, y0, y1, 0.65, 1.25, -0.01, LAMP_RED)
    b.slab_x(-5.99, -0.26, 0.26, 0.60, 0.72, -0.01, PLATE)

    for x in (fa, ra):
        for s in (1, -1):
            _wheel(b, x, s * 1.05, wr, wr, 0.3, sections=20)
    return b.build("bus")


def _spoked_wheel(b, x, z, r_out, tyre_r, axis_y=0.0, spokes=8, tyre_sections=28,
                  hub_len=0.08, spoke_r=0.003) -> None:
    b.torus((x, axis_y, z), (0, 1, 0), r_out - tyre_r, tyre_r, TYRE, tyre_sections, 6)
    b.cylinder((x, axis_y - hub_len / 2, z), (x, axis_y + hub_len / 2, z), 0.03, HUB, 8)
    rim = r_out - 2 * tyre_r
    for k in range(spokes):
        a = 2 * math.pi * k / spokes
        side = 0.02 if k % 2 else -0.02
        b.cylinder((x, axis_y + side, z),
                   (x + rim * math.cos(a), axis_y, z + rim * math.sin(a)),
                   spoke_r, HUB, 4)


def make_motorcycle() -> trimesh.Trimesh:
    b = MeshBuilder()
    fx, rx, wr = 0.73, -0.73, 0.32
    for x in (fx, rx):
        b.torus((x, 0, wr), (0, 1, 0), wr - 0.065, 0.065, TYRE, 24, 8)
        b.cylinder((x, -0.035, wr), (x, 0.035, wr), wr - 0.07, HUB, 16)  # rim / disc
        b.cylinder((x, -0.09, wr), (x, 0.09, wr), 0.04, TRIM, 8)  # axle
    head = np.array([0.50, 0.0, 0.98])
    for s in (1, -1):  # fork legs
        b.cylinder((fx, s * 0.09, wr), (head[0], s * 0.09, head[2]), 0.025, HUB, 8)
        b.cylinder((-0.18, s * 0.11, 0.45), (rx, s * 0.11, wr), 0.025, TRIM, 8)  # swingarm
    # frame tubes
    b.cylinder(head, (-0.18, 0.0, 0.45), 0.03, TRIM, 8)
    b.cylinder(head, (-0.35, 0.0, 0.78), 0.03, TRIM, 8)
    b.cylinder((-0.18, 0, 0.45), (-0.45, 0, 0.78), 0.025, TRIM, 8)
    # engine block, cylinders
    b.box((-0.16, -0.16, 0.24), (0.34, 0.16, 0.58), TRIM)
    b.prism_y([(0.05, 0.55), (0.32, 0.55), (0.42, 0.80), (0.20, 0.80)], -0.12, 0.12, HUB)
    # fuel tank (tintable), seat, tail with rear lamp
    b.prism_y([(-0.05, 0.74), (0.42, 0.80), (0.48, 0.94), (0.30, 1.00), (0.0, 0.96)],
              -0.15, 0.15, BODY)
    b.prism_y([(-0.62, 0.80), (0.0, 0.76), (0.02, 0.88), (-0.55, 0.90)], -0.14, 0.14, SHOE)
    b.prism_y([(-0.95, 0.84), (-0.55, 0.74), (-0.50, 0.86), (-0.88, 0.93)], -0.11, 0.11, BODY)
    b.slab([(-0.952, -0.06, 0.85), (-0.952, 0.06, 0.85), (-0.946, 0.06, 0.90),
            (-0.946, -0.06, 0.90)], (0.02, 0, 0), LAMP_RED)
    # rear fender + number plate
    b.slab([(-0.72, -0.09, 0.68), (-0.72, 0.09, 0.68), (-0.90, 0.09, 0.60),
            (-0.90, -0.09, 0.60)], (0, 0, 0.02), TRIM)
    b.slab_x(-0.90, -0.1, 0.1, 0.52, 0.64, -0.008, PLATE)
    # front fender
    b.slab([(0.55, -0.07, 0.66), (0.55, 0.07, 0.66), (0.92, 0.07, 0.60),
            (0.92, -0.07, 0.60)], (0, 0, 0.02), BODY)
    # exhaust on the right
    b.cylinder((0.15, -0.16, 0.28), (-0.82, -0.2, 0.52), 0.05, HUB, 10)
    # headlight, windscreen, handlebar, mirrors
    b.cylinder((0.55, 0, 1.0), (0.66, 0, 1.0), 0.09, BODY, 14, cap_color=HEADLAMP)
    b.slab([(0.60, -0.16, 1.08), (0.60, 0.16, 1.08), (0.47, 0.13, 1.40), (0.47, -0.13, 1.40)],
           (-0.008, 0, 0), GLASS)
    b.cylinder((0.43, -0.34, 1.08), (0.43, 0.34, 1.08), 0.014, HUB, 8)
    for s in (1, -1):
        b.cylinder((0.43, s * 0.31, 1.08), (0.43, s * 0.40, 1.08), 0.02, SHOE, 8)  # grips
        b.cylinder((0.43, s * 0.25, 1.08), (0.40, s * 0.30, 1.26), 0.008, HUB, 4)
        b.ellipsoid((0.40, s * 0.31, 1.28), (0.02, 0.055, 0.035), TRIM, 10, 4)
    return b.build("motorcycle")


def make_bicycle() -> trimesh.Trimesh:
    b = MeshBuilder()
    wr = 0.36
    fx, rx = 0.54, -0.54
    for x in (fx, rx):
        _spoked_wheel(b, x, wr, wr, 0.018)
    bb = np.array([-0.08, 0.0, 0.30])  # bottom bracket
    st = np.array([-0.27, 0.0, 0.84])  # seat tube top
    ht = np.array([0.39, 0.0, 0.86])  # head tube top
    hb = np.array([0.43, 0.0, 0.72])  # head tube bottom
    r = 0.018
    for p0, p1 in ((st, ht), (bb, hb), (bb, st), (hb, ht)):
        b.cylinder(p0, p1, r, BODY, 8)
    for s in (1, -1):
        b.cylinder(bb + (0, s * 0.04, 0), (rx, s * 0.05, wr), 0.012, BODY, 6)  # chainstay
        b.cylinder(st + (0, s * 0.02, -0.04), (rx, s * 0.05, wr), 0.011, BODY, 6)  # seatstay
        b.cylinder(hb + (0, s * 0.03, 0), (fx, s * 0.05, wr), 0.013, BODY, 6)  # fork
    # seat post + saddle
    b.cylinder(st, st + (-0.04, 0, 0.10), 0.012, HUB, 6)
    b.prism_y([(-0.43, 0.94), (-0.20, 0.935), (-0.14, 0.955), (-0.40, 0.98)], -0.07, 0.07, SHOE)
    # stem + handlebar (sets the 0.6 m width)
    b.cylinder(ht, (0.37, 0, 1.075), 0.013, HUB, 6)
    b.cylinder((0.37, -0.24, 1.082), (0.37, 0.24, 1.082), 0.012, HUB, 6)
    for s in (1, -1):
        b.cylinder((0.37, s * 0.23, 1.082), (0.37, s * 0.30, 1.082), 0.018, SHOE, 8)
    # chainring, cranks, pedals
    b.cylinder(bb + (0, -0.06, 0), bb + (0, -0.05, 0), 0.10, HUB, 16)
    for s, ang in ((1, math.pi / 2 + 0.6), (-1, -math.pi / 2 + 0.6)):
        end = bb + (0.17 * math.cos(ang), s * 0.08, 0.17 * math.sin(ang))
        b.cylinder(bb + (0, s * 0.07, 0), end, 0.012, TRIM, 6)
        b.box(end + (-0.05, 0 if s > 0 else -0.08, -0.012),
              end + (0.05, 0.08 if s > 0 else 0, 0.012), SHOE)
    b.slab_x(-0.60, -0.03, 0.03, 0.76, 0.80, -0.02, LAMP_RED)  # rear reflector
    b.cylinder((0.44, 0, 0.80), (0.49, 0, 0.80), 0.025, TRIM, 10, cap_color=HEADLAMP)
    return b.build("bicycle")


def make_pedestrian() -> trimesh.Trimesh:
    """Walking adult: right leg (-y) forward, left arm (+y) forward."""
    b = MeshBuilder()
    hip_z, ankle_z = 0.93, 0.10
    for s, fx in ((-1, 0.10), (1, -0.18)):  # (side, ankle x)
        y = s * 0.095
        b.capsule((0.0, y, hip_z), (fx, y, ankle_z), 0.068, TROUSERS, 10, 2)
        b.box((fx - 0.07, y - 0.05, 0.0), (fx + 0.15, y + 0.05, 0.085), SHOE)  # toes at +x
    # pelvis + torso (tapered loft with elliptical sections)
    t = np.eye(4)
    t[:3, 3] = (0.0, 0.0, 0.0)
    b.loft([(0.86, 0.0, 0.0), (0.88, 0.10, 0.14), (0.98, 0.12, 0.17), (1.15, 0.115, 0.17),
            (1.35, 0.125, 0.20), (1.45, 0.11, 0.19), (1.50, 0.0, 0.0)], SHIRT, 14, t)
    b.cylinder((0, 0, 1.46), (0, 0, 1.57), 0.048, SKIN, 10)  # neck
    b.ellipsoid((0.005, 0, 1.640), (0.098, 0.088, 0.100), SKIN, 14, 8)  # head
    b.ellipsoid((-0.016, 0, 1.664), (0.100, 0.093, 0.086), HAIR, 14, 6)  # hair
    b.box((0.09, -0.012, 1.62), (0.112, 0.012, 1.655), SKIN)  # nose (faces +x)
    for s, hx in ((1, 0.14), (-1, -0.13)):  # (side, hand x)
        sh = (0.0, s * 0.205, 1.42)
        hand = (hx, s * 0.252, 0.86)
        b.capsule(sh, hand, 0.046, SHIRT, 8, 2)
        b.ellipsoid((hx * 1.05, s * 0.254, 0.83), (0.035, 0.026, 0.045), SKIN, 8, 4)
    return b.build("pedestrian")


# ------------------------------------------------------------ street items --
def make_traffic_light() -> trimesh.Trimesh:
    """Post-mounted signal; lamp discs (red top, amber, green bottom) face -x."""
    b = MeshBuilder()
    pr = 0.08
    b.cylinder((0, 0, 0), (0, 0, 4.46), pr, POLE, 14)
    b.cylinder((0, 0, 4.46), (0, 0, 4.50), pr + 0.015, POLE, 14)  # cap
    b.cylinder((0, 0, 0), (0, 0, 0.12), pr + 0.04, POLE, 14)  # foot flange
    # housing in front (-x) of the pole
    hx0, hx1 = -0.40, -0.10
    z0, z1 = 3.30, 4.40
    b.box((hx0, -0.19, z0), (hx1, 0.19, z1), HOUSING)
    for z in (3.55, 4.15):
        b.box((hx1, -0.05, z - 0.04), (-0.06, 0.05, z + 0.04), POLE)  # brackets
    # backplate (black with a white border) around the housing
    # layers from the back: black plate, white plate, smaller black plate
    b.box((hx1 - 0.008, -0.26, z0 - 0.12), (hx1 - 0.001, 0.26, z1 + 0.08), HOUSING)
    b.box((hx1 - 0.015, -0.26, z0 - 0.12), (hx1 - 0.008, 0.26, z1 + 0.08), SIGN_WHITE)
    b.box((hx1 - 0.022, -0.235, z0 - 0.095), (hx1 - 0.015, 0.235, z1 + 0.055), HOUSING)
    for zc, col in ((4.22, SIGNAL_RED), (3.85, SIGNAL_AMBER), (3.48, SIGNAL_GREEN)):
        b.cylinder((hx0 + 0.005, 0, zc), (hx0 - 0.015, 0, zc), 0.125, col, 18)
        # visor: top + two cheeks, open toward -x
        b.box((hx0 - 0.18, -0.15, zc + 0.135), (hx0, 0.15, zc + 0.15), HOUSING)
        for s in (1, -1):
            y0, y1 = sorted((s * 0.135, s * 0.15))
            b.prism_y([(hx0, zc + 0.15), (hx0 - 0.18, zc + 0.15), (hx0, zc - 0.05)],
                      y0, y1, HOUSING)
    return b.build("traffic_light")


def _octagon(cy, cz, flat):
    r = 0.5 * flat / math.cos(math.pi / 8)
    a = math.pi / 8 + np.arange(8) * math.pi / 4
    return np.column_stack([cy + r * np.cos(a), cz + r * np.sin(a)])


def _plate_x(b: MeshBuilder, pts_yz, x_back, x_front, front_color, other_color) -> None:
    """Convex plate with outline `pts_yz` between x_back and x_front
    (x_front < x_back); the -x face gets `front_color`."""
    pts = np.asarray(pts_yz, dtype=float)
    n = len(pts)
    v = np.vstack([np.column_stack([np.full(n, x_front), pts]),
                   np.column_stack([np.full(n, x_back), pts])])
    f = [(0, i, i + 1) for i in range(1, n - 1)]
    cols = [front_color] * len(f)
    f += [(n, n + i, n + i + 1) for i in range(1, n - 1)]
    cols += [other_color] * (n - 2)
    for i in range(n):
        j = (i + 1) % n
        f += [(i, j, j + n), (i, j + n, i + n)]
        cols += [other_color] * 2
    b.add(v, f, cols, orient="convex")


def make_stop_sign() -> trimesh.Trimesh:
    """Red octagon with white border and legend, face toward -x."""
    b = MeshBuilder()
    pr = 0.03
    top, flat = 2.20, 0.75
    cz = top - flat / 2
    b.cylinder((0, 0, 0), (0, 0, cz + 0.25), pr, POLE, 10)
    xb = -pr
    _plate_x(b, _octagon(0, cz, flat), xb, xb - 0.014, SIGN_WHITE, SIGN_BACK)
    _plate_x(b, _octagon(0, cz, flat * 0.90), xb - 0.014, xb - 0.017, SIGN_RED, SIGN_RED)
    b.text_x("STOP", xb - 0.017, 0.0, cz, 0.0235, SIGN_WHITE, stroke=1.05, thickness=0.003)
    return b.build("stop_sign")


def make_speed_limit_sign() -> trimesh.Trimesh:
    """White rectangle with black border, "SPEED LIMIT 50", face toward -x."""
    b = MeshBuilder()
    pr = 0.03
    top, w, h = 2.20, 0.60, 0.75
    zc = top - h / 2
    b.cylinder((0, 0, 0), (0, 0, top - 0.05), pr, POLE, 10)
    xb = -pr
    rect = [(-w / 2, top - h), (w / 2, top - h), (w / 2, top), (-w / 2, top)]
    _plate_x(b, rect, xb, xb - 0.014, SIGN_BLACK, SIGN_BACK)
    bd = 0.028
    inner = [(-w / 2 + bd, top - h + bd), (w / 2 - bd, top - h + bd),
             (w / 2 - bd, top - bd), (-w / 2 + bd, top - bd)]
    _plate_x(b, inner, xb - 0.014, xb - 0.017, SIGN_WHITE, SIGN_WHITE)
    xf = xb - 0.017
    b.text_x("SPEED", xf, 0.0, zc + 0.255, 0.0155, SIGN_BLACK, stroke=1.0)
    b.text_x("LIMIT", xf, 0.0, zc + 0.125, 0.0155, SIGN_BLACK, stroke=1.0)
    b.text_x("50", xf, 0.0, zc - 0.12, 0.047, SIGN_BLACK, stroke=1.05, spacing=1.4)
    return b.build("speed_limit_sign")


def make_cone() -> trimesh.Trimesh:
    """Traffic cone on a square base; white retro-reflective band."""
    b = MeshBuilder()
    base_h = 0.03
    b.box((-0.15, -0.15, 0.0), (0.15, 0.15, base_h), CONE_ORANGE)
    r0, r1, z0, z1 = 0.125, 0.025, base_h, 0.70

    def rad(z):
        return r0 + (r1 - r0) * (z - z0) / (z1 - z0)

    bands = [(z0, 0.36, CONE_ORANGE), (0.36, 0.50, SIGN_WHITE), (0.50, z1, CONE_ORANGE)]
    for za, zb_, col in bands:
        b.frustum((0, 0, za), (0, 0, zb_), rad(za), rad(zb_), col, 20, phase=math.pi / 20)
    return b.build("cone")


BUILDERS = {
    "car": make_car,
    "truck": make_truck,
    "bus": make_bus,
    "motorcycle": make_motorcycle,
    "bicycle": make_bicycle,
    "pedestrian": make_pedestrian,
    "traffic_light": make_traffic_light,
    "stop_sign": make_stop_sign,
    "speed_limit_sign": make_speed_limit_sign,
    "cone": make_cone,
}


# ------------------------------------------------------------------ export --
def build_all() -> dict[str, trimesh.Trimesh]:
    meshes = {}
    for name, fn in BUILDERS.items():
        mesh = fn()
        nominal = np.asarray(CLASSES[name]["size"])
        ext = mesh.extents
        err = np.abs(ext - nominal) / nominal
        if np.any(err > 0.02):
            raise AssertionError(f"{name}: extents {ext.round(3)} vs nominal {nominal}")
        if len(mesh.faces) >= MAX_FACES:
            raise AssertionError(f"{name}: {len(mesh.faces)} faces >= {MAX_FACES}")
        meshes[name] = mesh
    return meshes


def glb_bytes(mesh: trimesh.Trimesh, name: str) -> bytes:
    scene = trimesh.Scene()
    scene.add_geometry(mesh, geom_name=name, node_name=name)
    return trimesh.exchange.gltf.export_glb(scene, include_normals=True)


def export_all(out_dir: Path, meshes: dict[str, trimesh.Trimesh] | None = None) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    meshes = meshes if meshes is not None else build_all()
    classes = {}
    for name, mesh in meshes.items():
        data = glb_bytes(mesh, name)
        fname = f"{name}.glb"
        (out_dir / fname).write_bytes(data)
        classes[name] = {
            "file": fname,
            "size": [float(s) for s in CLASSES[name]["size"]],
            "sha256": hashlib.sha256(data).hexdigest(),
            "faces": int(len(mesh.faces)),
            "facing": CLASSES[name]["facing"],
            "generator": GENERATOR,
        }
    manifest = {
        "generator": GENERATOR,
        "units": "m",
        "up": "+z",
        "conventions": (
            "size = [length x, width y, height z] of the axis-aligned bounding box; "
            "min z = 0; bounding box centred at x = y = 0; vertex data are z-up "
            "(not converted to glTF y-up); vehicles and pedestrian face +x; traffic "
            "lights and signs show their visible face toward -x (toward the ego); "
            "per-vertex RGBA colours, flat per face; BODY grey is tintable"
        ),
        "classes": classes,
    }
    (out_dir / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return manifest


# ----------------------------------------------------------------- preview --
def _view_basis(azimuth_deg: float, elevation_deg: float):
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    d = np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])
    f = -d
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    return d, r, u


def _shade(mesh: trimesh.Trimesh, d: np.ndarray):
    tri = mesh.vertices[mesh.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    col = mesh.visual.vertex_colors[mesh.faces[:, 0], :3].astype(float) / 255.0
    light = np.array([0.35, -0.55, 0.76])
    light /= np.linalg.norm(light)
    k = 0.38 + 0.45 * np.clip(n @ light, 0, 1) + 0.25 * np.clip(n @ d, 0, 1)
    return tri, n, np.clip(col * k[:, None], 0, 1)


def _rasterize(img, zbuf, pts2, depth, cols) -> None:
    """Z-buffer fill of triangles (pixel coords pts2 [N,3,2], depth [N,3])."""
    h, w = zbuf.shape
    for p, z, c in zip(pts2, depth, cols):
        x0 = max(int(math.floor(p[:, 0].min())), 0)
        x1 = min(int(math.ceil(p[:, 0].max())), w - 1)
        y0 = max(int(math.floor(p[:, 1].min())), 0)
        y1 = min(int(math.ceil(p[:, 1].max())), h - 1)
        if x1 < x0 or y1 < y0:
            continue
        gx, gy = np.meshgrid(np.arange(x0, x1 + 1) + 0.5, np.arange(y0, y1 + 1) + 0.5)
        (ax, ay), (bx, by), (cx, cy) = p
        area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        if abs(area) < 1e-9:
            continue
        w0 = ((bx - gx) * (cy - gy) - (by - gy) * (cx - gx)) / area
        w1 = ((cx - gx) * (ay - gy) - (cy - gy) * (ax - gx)) / area
        w2 = 1.0 - w0 - w1
        inside = (w0 >= -1e-6) & (w1 >= -1e-6) & (w2 >= -1e-6)
        if not inside.any():
            continue
        zz = w0 * z[0] + w1 * z[1] + w2 * z[2]
        sub = zbuf[y0:y1 + 1, x0:x1 + 1]
        upd = inside & (zz > sub)
        sub[upd] = zz[upd]
        img[y0:y1 + 1, x0:x1 + 1][upd] = c


def render(meshes_offsets, azimuth, elevation, width, height, scale=None, margin=0.08,
           ss=2, bg=(1.0, 1.0, 1.0)):
    """Orthographic flat-shaded render of [(mesh, offset_xyz), ...].
    Returns an RGB float image (height x width x 3)."""
    d, r, u = _view_basis(azimuth, elevation)
    items = []
    for mesh, off in meshes_offsets:
        tri, n, col = _shade(mesh, d)
        keep = n @ d > 1e-6  # back-face culling
        tri = tri[keep] + np.asarray(off)
        items.append((tri, col[keep]))
    allp = np.concatenate([t.reshape(-1, 3) for t, _ in items])
    sx, sy = allp @ r, allp @ u
    W, H = width * ss, height * ss
    if scale is None:
        scale = min(W * (1 - 2 * margin) / max(np.ptp(sx), 1e-6),
                    H * (1 - 2 * margin) / max(np.ptp(sy), 1e-6))
    else:
        scale *= ss
    cx, cy = 0.5 * (sx.min() + sx.max()), 0.5 * (sy.min() + sy.max())
    img = np.empty((H, W, 3))
    img[:] = bg
    zbuf = np.full((H, W), -np.inf)
    for tri, col in items:
        px = (tri @ r - cx) * scale + W / 2
        py = H / 2 - (tri @ u - cy) * scale
        _rasterize(img, zbuf, np.stack([px, py], axis=-1), tri @ d, col)
    img = img.reshape(height, ss, width, ss, 3).mean(axis=(1, 3))
    return img


def write_preview(meshes: dict[str, trimesh.Trimesh], path: Path) -> None:
    try:
        from PIL import Image, ImageDraw, ImageFont
    except ImportError:  # pragma: no cover
        sys.exit("--preview needs Pillow (pip install pillow)")
    try:
        font = ImageFont.load_default(size=15)
    except TypeError:  # Pillow < 10.1
        font = ImageFont.load_default()
    cell, label_h, cols = 230, 22, 5
    names = list(meshes)
    rows = math.ceil(len(names) / cols)
    views = [(-35.0, 22.0), (-145.0, 22.0)]  # front-right 3/4, rear-right 3/4
    tile_w = cell * len(views)
    lineup_h = 300
    canvas = Image.new("RGB", (tile_w * cols, rows * (cell + label_h) + lineup_h + label_h),
                       (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    for i, name in enumerate(names):
        mesh = meshes[name]
        ox, oy = (i % cols) * tile_w, (i // cols) * (cell + label_h)
        for j, (az, el) in enumerate(views):
            img = render([(mesh, (0, 0, 0))], az, el, cell, cell)
            canvas.paste(Image.fromarray((img * 255).round().astype(np.uint8)),
                         (ox + j * cell, oy + label_h))
        e = mesh.extents
        draw.text((ox + 6, oy + 3), f"{name}  {e[0]:.2f}x{e[1]:.2f}x{e[2]:.2f} m  "
                  f"{len(mesh.faces)} f", fill=(0, 0, 0), font=font)
        draw.rectangle([ox, oy, ox + tile_w - 1, oy + cell + label_h - 1], outline=(200, 200, 200))
    # to-scale line-up along x, seen from the right-rear (-y, slightly -x)
    y0 = rows * (cell + label_h)
    draw.text((6, y0 + 3), "to scale; seen from -y (right side), slightly from -x; "
              "vehicles face +x (to the right), signs face -x", fill=(0, 0, 0), font=font)
    gap, x, placed = 1.5, 0.0, []
    for name in names:
        m = meshes[name]
        placed.append((m, (x + m.extents[0] / 2, 0.0, 0.0)))
        x += m.extents[0] + gap
    img = render(placed, -100.0, 8.0, tile_w * cols, lineup_h, margin=0.04)
    canvas.paste(Image.fromarray((img * 255).round().astype(np.uint8)), (0, y0 + label_h))
    canvas.save(path)


# -------------------------------------------------------------------- main --
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder")
    ap.add_argument("--preview", action="store_true", help="also write preview.png")
    args = ap.parse_args(argv)
    meshes = build_all()
    manifest = export_all(args.out, meshes)
    for name, entry in manifest["classes"].items():
        e = meshes[name].extents
        print(f"{name:17s} {entry['faces']:5d} faces  {e[0]:6.3f} x {e[1]:5.3f} x {e[2]:5.3f} m"
              f"  {entry['sha256'][:12]}")
    if args.preview:
        write_preview(meshes, args.out / "preview.png")
        print(f"wrote {args.out / 'preview.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
