"""The rasteriser: numpy for the ground and sky, OpenCV polygons for the actors.

Actors are drawn in painter's order, far to near (by the nearest point of their footprint),
after every ground shadow. Within an actor its polygons are drawn in model order with
back-face culling (see :mod:`twin.synth.mesh`). Polygons are clipped to the near plane,
drawn anti-aliased at 1/16 px precision (``shift=4``) so that projections are sub-pixel
exact, and lit lamps get a small additive glow.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from . import mesh as M
from .ground import GroundShader, Sky
from .textures import plate_texture

SHIFT = 4
ONE = 1 << SHIFT
LIMIT = 1 << 20  # px, clamp for projected coordinates (before the fixed-point shift)


def _fixed(uv: np.ndarray) -> np.ndarray:
    return np.round(np.clip(uv, -LIMIT, LIMIT) * ONE).astype(np.int32)


def _color(c) -> tuple[int, int, int]:
    return (int(round(c[0])), int(round(c[1])), int(round(c[2])))


class Canvas:
    """The image being drawn and, optionally, a label image of which actor covers each pixel."""

    def __init__(self, img: np.ndarray, labels: np.ndarray | None = None):
        self.img, self.labels, self.label = img, labels, 0

    def poly(self, pts: np.ndarray, color) -> None:
        cv2.fillConvexPoly(self.img, pts, color, cv2.LINE_AA, SHIFT)
        if self.labels is not None:
            cv2.fillConvexPoly(self.labels, pts, self.label, cv2.LINE_8, SHIFT)

    def line(self, p, q, color, thickness: int) -> None:
        cv2.line(self.img, p, q, color, thickness, cv2.LINE_AA, SHIFT)
        if self.labels is not None:
            cv2.line(self.labels, p, q, self.label, thickness, cv2.LINE_8, SHIFT)

    def circle(self, c, radius: int, color) -> None:
        cv2.circle(self.img, c, radius, color, -1, cv2.LINE_AA, SHIFT)
        if self.labels is not None:
            cv2.circle(self.labels, c, radius, self.label, -1, cv2.LINE_8, SHIFT)


class Renderer:
    """Renders :class:`~twin.synth.world.SceneState` s as seen by one camera."""

    def __init__(self, camera, scenario):
        self.camera = camera
        self.K = camera.intrinsics.K
        self.width, self.height = camera.intrinsics.width, camera.intrinsics.height
        self.ground = GroundShader(camera, scenario.road, scenario.seed,
                                   scenario.paint_near if scenario.markings else None)
        self.sky = Sky(camera, scenario.seed, self.ground.rays)
        self.ground.rays = None

    def render(self, state, labels: bool = False):
        """The image; with ``labels`` also ``{track_id: visible pixel count}`` of the actors."""
        img = self.sky.image.copy()
        self.sky.draw(img, state.ego_heading)
        self.ground.draw(img, state.ego_s)
        canvas = Canvas(img, np.zeros(img.shape[:2], np.uint16) if labels else None)
        order = sorted(range(len(state.instances)), key=lambda i: -self._depth_key(state.instances[i]))
        for i in order:
            self._shadow(img, state.instances[i])
        for i in order:
            inst = state.instances[i]
            canvas.label = i + 1
            if inst.kind == "person":
                self._person(canvas, inst)
            else:
                self._mesh(canvas, inst)
        if not labels:
            return img
        counts = np.bincount(canvas.labels.ravel(), minlength=len(state.instances) + 1)
        return img, {inst.track_id: int(counts[i + 1]) for i, inst in enumerate(state.instances)}

    # -- helpers -----------------------------------------------------------------

    def _depth_key(self, inst) -> float:
        if inst.mesh is not None and inst.kind == "vehicle":
            lo, hi = inst.mesh.bounds("body")
            corners = np.array([[lo[0], lo[1], 0], [lo[0], hi[1], 0], [hi[0], lo[1], 0], [hi[0], hi[1], 0]])
            p = inst.to_ego(corners)
            return float(np.hypot(p[:, 0], p[:, 1]).min())
        if inst.kind == "light":
            lo, hi = inst.mesh.bounds("housing")
            p = inst.to_ego((lo + hi) / 2)[0]
            return float(math.hypot(p[0], p[1]))
        return float(math.hypot(inst.position[0], inst.position[1]))

    def _project_poly(self, P: np.ndarray) -> np.ndarray | None:
        if (P[:, 2] < M.Z_NEAR).any():
            P = M.clip_near(P)
            if len(P) < 3:
                return None
        return M.project(self.K, P)

    def _visible(self, uv: np.ndarray, pad: float = 2.0) -> bool:
        return not (uv[:, 0].max() < -pad or uv[:, 0].min() > self.width + pad or
                    uv[:, 1].max() < -pad or uv[:, 1].min() > self.height + pad)

    def _roi(self, uv: np.ndarray, pad: float):
        x0 = max(int(math.floor(uv[:, 0].min() - pad)), 0)
        y0 = max(int(math.floor(uv[:, 1].min() - pad)), 0)
        x1 = min(int(math.ceil(uv[:, 0].max() + pad)) + 1, self.width)
        y1 = min(int(math.ceil(uv[:, 1].max() + pad)) + 1, self.height)
        if x1 <= x0 or y1 <= y0:
            return None
        return x0, y0, x1, y1

    def _glow(self, img, uv, color, size_px):
        sigma = max(1.0, 0.5 * size_px)
        roi = self._roi(uv, 3 * sigma)
        if roi is None:
            return
        x0, y0, x1, y1 = roi
        layer = np.zeros((y1 - y0, x1 - x0, 3), np.uint8)
        cv2.fillConvexPoly(layer, _fixed(uv - (x0, y0)), color, cv2.LINE_AA, SHIFT)
        layer = cv2.GaussianBlur(layer, (0, 0), sigma)
        img[y0:y1, x0:x1] = cv2.add(img[y0:y1, x0:x1], layer)

    def _darken(self, img, uv, factor):
        roi = self._roi(uv, 1)
        if roi is None:
            return
        x0, y0, x1, y1 = roi
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.fillConvexPoly(mask, _fixed(uv - (x0, y0)), 255, cv2.LINE_AA, SHIFT)
        m = mask.astype(np.float32)[..., None] * ((1.0 - factor) / 255.0)
        sub = img[y0:y1, x0:x1].astype(np.float32)
        img[y0:y1, x0:x1] = (sub * (1.0 - m) + 0.5).astype(np.uint8)

    # -- shadows -----------------------------------------------------------------

    def _shadow(self, img, inst):
        if inst.kind == "vehicle":
            lo, hi = inst.mesh.bounds("body")
            x0, x1, y0, y1, factor = lo[0] - 0.15, hi[0] + 0.1, lo[1] - 0.06, hi[1] + 0.06, 0.42
        elif inst.kind == "person":
            x0, x1, y0, y1, factor = -0.3, 0.3, -0.25, 0.25, 0.6
        else:
            x0, x1, y0, y1, factor = -0.12, 0.12, -0.12, 0.12, 0.6
        quad = np.array([[x0, y0, 0.005], [x0, y1, 0.005], [x1, y1, 0.005], [x1, y0, 0.005]])
        A, b = M.camera_transform(self.camera, inst)
        uv = self._project_poly(quad @ A.T + b)
        if uv is not None and self._visible(uv):
            self._darken(img, uv, factor)

    # -- meshes ------------------------------------------------------------------

    def _mesh(self, canvas: Canvas, inst):
        img = canvas.img
        mesh = inst.mesh
        A, b = M.camera_transform(self.camera, inst)
        V = mesh.verts @ A.T + b
        z = V[:, 2]
        if z.max() < M.Z_NEAR:
            return
        front = np.einsum("ij,ij->i", mesh.normals @ A.T, mesh.centroids @ A.T + b) < 0
        vis = np.where(mesh.parent < 0, front, front[np.maximum(mesh.parent, 0)])
        start = mesh.start
        all_in = np.logical_and.reduceat(z >= M.Z_NEAR, start)
        uv = M.project(self.K, V)
        u, v = uv[:, 0], uv[:, 1]
        on_screen = ((np.maximum.reduceat(u, start) >= -2) & (np.minimum.reduceat(u, start) <= self.width + 2)
                     & (np.maximum.reduceat(v, start) >= -2) & (np.minimum.reduceat(v, start) <= self.height + 2))
        todo = np.flatnonzero(vis & (on_screen | ~all_in))
        if not len(todo):
            return
        F = _fixed(uv)
        count, tags, textures, colors = mesh.count, mesh.tags, mesh.textures, mesh.colors
        for i in todo:
            a = start[i]
            if all_in[i]:
                pts, P = F[a:a + count[i]], None
            else:
                P = self._project_poly(V[a:a + count[i]])
                if P is None or not self._visible(P):
                    continue
                pts = _fixed(P)
            if textures[i]:
                self._textured(img, uv[a:a + count[i]] if P is None else P, textures[i])
                if canvas.labels is not None:
                    cv2.fillConvexPoly(canvas.labels, pts, canvas.label, cv2.LINE_8, SHIFT)
                continue
            tag = tags[i]
            if tag and tag in inst.lamps:
                _, lit, glow = M.LAMPS[tag]
                canvas.poly(pts, lit)
                q = uv[a:a + count[i]] if P is None else P
                size = min(np.ptp(q[:, 0]), np.ptp(q[:, 1]))
                self._glow(img, q, glow, max(size, 1.0))
            else:
                canvas.poly(pts, colors[i])

    def _textured(self, img, uv, key):
        """Warp a sign plate onto the projected quad ``uv`` (TL, TR, BR, BL)."""
        if len(uv) != 4:
            return
        width = max(np.linalg.norm(uv[1] - uv[0]), np.linalg.norm(uv[2] - uv[3]))
        tex, alpha = plate_texture(key).level(width)
        roi = self._roi(uv, 1)
        if roi is None:
            return
        x0, y0, x1, y1 = roi
        h, w = alpha.shape
        src = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]], np.float32)
        dst = (uv - (x0, y0)).astype(np.float32)
        Hm = cv2.getPerspectiveTransform(src, dst)
        size = (x1 - x0, y1 - y0)
        col = cv2.warpPerspective(tex, Hm, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        a = cv2.warpPerspective(alpha, Hm, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)[..., None]
        sub = img[y0:y1, x0:x1].astype(np.float32)
        img[y0:y1, x0:x1] = (sub * (1 - a) + col.astype(np.float32) * a + 0.5).astype(np.uint8)

    # -- pedestrians ---------------------------------------------------------------

    def _person(self, canvas: Canvas, inst):
        A, b = M.camera_transform(self.camera, inst)
        j = inst.joints
        names = list(j)
        P = np.array([j[n] for n in names]) @ A.T + b
        if (P[:, 2] < M.Z_NEAR).any():
            return
        uv = M.project(self.K, P)
        if not self._visible(uv, pad=30):
            return
        at = {n: (uv[i], P[i, 2]) for i, n in enumerate(names)}
        H = inst.info["height"]
        f = self.K[0, 0]
        shirt, trousers, skin, hair = inst.colors
        shoes = (35, 35, 40)
        palette = (shirt, trousers, skin, shoes)

        def limb(a, bb, width, col):
            (pa, za), (pb, zb) = at[a], at[bb]
            t = max(1, int(round(f * width / (0.5 * (za + zb)))))
            canvas.line(tuple(_fixed(pa)), tuple(_fixed(pb)), _color(col), t)

        # the side farther from the camera first
        zl = at["left_hip"][1] + at["left_shoulder"][1]
        zr = at["right_hip"][1] + at["right_shoulder"][1]
        far, near = ("left", "right") if zl > zr else ("right", "left")
        for a, bb, w, c in M.LIMBS[far]:
            limb(a, bb, w * H, palette[c])
        # torso: convex hull of a box from hips to shoulders
        hw, hd = 0.1 * H, 0.055 * H
        z0, z1 = 0.5 * H, 0.835 * H
        box = np.array([[x, y, z] for x in (-hd, hd) for y in (-hw, hw) for z in (z0, z1)])
        tb = box @ A.T + b
        tuv = M.project(self.K, tb)
        hull = cv2.convexHull(_fixed(tuv).reshape(-1, 1, 2))
        canvas.poly(hull, _color(shirt))
        pelvis = np.array([[x, y, z] for x in (-hd, hd) for y in (-hw * 0.9, hw * 0.9) for z in (z0, 0.56 * H)])
        puv = M.project(self.K, pelvis @ A.T + b)
        canvas.poly(cv2.convexHull(_fixed(puv).reshape(-1, 1, 2)), _color(trousers))
        limb("neck", "head", 0.045 * H, skin)
        for a, bb, w, c in M.LIMBS[near]:
            limb(a, bb, w * H, palette[c])
        # head: hair, then the face turned the way the figure faces
        (ph, zh) = at["head"]
        r = M.head_radius(H)
        rad = max(1, int(round(ONE * f * r / zh)))
        canvas.circle(tuple(_fixed(ph)), rad, _color(hair))
        face_c = j["head"] + np.array([0.35 * r, 0.0, -0.18 * r])
        fc = face_c @ A.T + b
        if M.Z_NEAR < fc[2] <= zh + 0.02:  # seen from behind only the hair shows
            pf = M.project(self.K, fc[None])[0]
            canvas.circle(tuple(_fixed(pf)), max(1, int(round(rad * 0.78))), _color(skin))
