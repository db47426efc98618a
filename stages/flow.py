"""Flow stage: dense optical flow, ego flow by DBSCAN, a background model and box scoring.

Following the Einstein Vision report (flow + DBSCAN; the report used RAFT, which has no
weights that can be had offline here), then beyond it:

1. **Dense flow** between the previous and the current frame: OpenCV DIS (default, fast)
   or Farneback.
2. **Ego flow** (the report's method): flow vectors sampled on a grid outside the object
   boxes are weighted towards the image centre and by magnitude, vectors shorter than
   ``ε`` dropped, the rest clustered with DBSCAN (scikit-learn, on the flow vector and,
   scaled down, the pixel position so regions of coherent motion group together); the
   dominant cluster (largest total weight) is the background and its weighted mean flow
   ``E = (u_e, v_e)`` is the ego flow.
3. **Background model**: a fundamental matrix fitted (MAGSAC) to the dominant cluster's
   correspondences; the Sampson distance of every flow vector to it. Where the metric
   ego motion is known, the **ground-plane homography** it induces predicts the flow of
   road pixels exactly, which marks road pixels (left out of box scores), and the static
   world prediction at a known depth gives the **residual flow** of a box.
4. **Box scoring** of the flow inside each object box is the motion stage's
   (:mod:`stages.box_flow`).

Convention: ``flow[v, u] = (du, dv)`` in full-resolution pixels is the motion from the
previous to the current frame of the point seen at pixel ``(u, v)`` of the **current**
frame (it was at ``(u − du, v − dv)``). Ego motion between the frames is ``EgoMotion``:
the rotation and translation taking current camera-frame points to previous camera-frame
points (``X_prev = R·X_cur + t``, OpenCV camera axes, metres).

The stage writes no scene field (the schema has no field for flow); its
:class:`twin.flowfield.FlowResult` is the product ``flow`` and is drawn as the debug images
``flow`` (colour map) and ``clusters`` (DBSCAN labels).
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass

import cv2
import numpy as np

from twin.errors import InputError
from twin.flowfield import EgoFlow, FlowResult, grey, grid_points, sample_flow, upsample
from twin.stage import Context, Stage, StageConfig, option

METHODS = ("dis", "farneback")
DIS_PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
               "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}


@dataclass
class FlowConfig(StageConfig):
    method: str = "dis"  # dis | farneback
    scale: float = option(0.5, gt=0, hi=1)  # flow resolution relative to the image
    dis_preset: str = "fast"  # ultrafast | fast | medium
    stride: int = option(0, 0)  # px between sampled flow vectors (full resolution); 0: about max_points over the image
    max_points: int = option(600, 1)  # sampled flow vectors when stride is 0 (DBSCAN's cost grows fast with them)
    min_flow: float = option(0.3, 0)  # ε, px: shorter vectors are not clustered
    eps: float = option(0.6, gt=0)  # DBSCAN radius in flow px
    min_samples: int = option(6, 1)  # DBSCAN: total weight a core point needs in its neighbourhood
    position_scale: float = option(1.0 / 60.0, 0)  # flow px per image px in the clustering features
    centre_sigma: float = option(0.5, gt=0)  # centre weighting: Gaussian sigma as a fraction of width / height
    sampson_threshold: float = option(1.0, gt=0)  # px²: MAGSAC threshold of the fundamental-matrix fit


# ----------------------------------------------------------------------------- flow


class FlowEngine:
    """Dense flow by one method, with its solver objects kept between frames."""

    def __init__(self, method: str = "dis", scale: float = 0.5, dis_preset: str = "fast") -> None:
        if method not in METHODS:
            raise InputError(f"unknown flow method '{method}' (one of {', '.join(METHODS)})")
        if dis_preset not in DIS_PRESETS:
            raise InputError(f"unknown DIS preset '{dis_preset}' (one of {', '.join(DIS_PRESETS)})")
        if not 0 < scale <= 1:
            raise InputError(f"flow scale must be in (0, 1], got {scale}")
        self.method, self.scale = method, scale
        self._dis = cv2.DISOpticalFlow_create(DIS_PRESETS[dis_preset]) if method == "dis" else None

    def compute(self, prev: np.ndarray, cur: np.ndarray) -> np.ndarray:
        """Flow ``(h, w, 2)`` float32 at the working scale, in full-resolution pixels."""
        s = self.scale
        a, b = grey(cur), grey(prev)
        if s != 1.0:
            size = (max(round(a.shape[1] * s), 8), max(round(a.shape[0] * s), 8))
            a = cv2.resize(a, size, interpolation=cv2.INTER_AREA)
            b = cv2.resize(b, size, interpolation=cv2.INTER_AREA)
        if self.method == "dis":
            f = self._dis.calc(a, b, None)  # a(x) ~ b(x + f)
        else:
            f = cv2.calcOpticalFlowFarneback(a, b, None, 0.5, 4, 15, 3, 5, 1.2, 0)
        f *= -1.0 / s
        return f


def compute_flow(prev: np.ndarray, cur: np.ndarray, method: str = "dis", scale: float = 0.5,
                 dis_preset: str = "fast") -> np.ndarray:
    """Full-resolution flow (see the module convention) of two BGR or grey frames."""
    f = FlowEngine(method, scale, dis_preset).compute(prev, cur)
    h, w = cur.shape[:2]
    return upsample(f, w, h)


# ----------------------------------------------------------------------------- ego flow (DBSCAN)


def flow_weights(uv: np.ndarray, vec: np.ndarray, width: int, height: int, centre_sigma: float) -> np.ndarray:
    """Weights towards the image centre (Gaussian, ``centre_sigma`` of the width/height)
    times a magnitude weight ``|f| / (|f| + median |f|)`` in (0, 1)."""
    du = (uv[:, 0] - (width - 1) / 2) / (centre_sigma * width)
    dv = (uv[:, 1] - (height - 1) / 2) / (centre_sigma * height)
    w_pos = np.exp(-0.5 * (du * du + dv * dv))
    mag = np.hypot(vec[:, 0], vec[:, 1])
    med = float(np.median(mag)) if len(mag) else 0.0
    w_mag = mag / (mag + max(med, 1e-3))
    return w_pos * w_mag


def ego_flow_dbscan(uv: np.ndarray, vec: np.ndarray, width: int, height: int, min_flow: float = 0.3,
                    eps: float = 0.6, min_samples: int = 6, position_scale: float = 1.0 / 60.0,
                    centre_sigma: float = 0.5) -> EgoFlow:
    """Cluster valid flow vectors (``|f| > min_flow``) with DBSCAN on ``(du, dv,
    s·u, s·v)``; weights (:func:`flow_weights`, normalised to mean 1) count towards the
    core-point density. The dominant cluster has the largest total weight; ``E`` is its
    weighted mean flow."""
    from sklearn.cluster import DBSCAN

    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    vec = np.asarray(vec, np.float64).reshape(-1, 2)
    n = len(uv)
    labels = np.full(n, -2, np.int64)
    w = flow_weights(uv, vec, width, height, centre_sigma) if n else np.zeros(0)
    valid = np.hypot(vec[:, 0], vec[:, 1]) > min_flow
    if valid.sum() < 3:
        return EgoFlow(np.zeros(2), labels, -1, w)
    wv = w[valid]
    wn = wv / max(float(wv.mean()), 1e-12)
    feats = np.column_stack((vec[valid], uv[valid] * position_scale))
    lab = DBSCAN(eps=eps, min_samples=min_samples).fit(feats, sample_weight=wn).labels_
    labels[valid] = lab
    clusters = [c for c in np.unique(lab) if c >= 0]
    if not clusters:
        return EgoFlow(np.zeros(2), labels, -1, w)
    totals = [float(wn[lab == c].sum()) for c in clusters]
    dom = int(clusters[int(np.argmax(totals))])
    m = lab == dom
    mean = (vec[valid][m] * wv[m, None]).sum(axis=0) / max(float(wv[m].sum()), 1e-12)
    return EgoFlow(mean, labels, dom, w)


# ----------------------------------------------------------------------------- epipolar background


def fit_fundamental(x_prev: np.ndarray, x_cur: np.ndarray, threshold: float = 1.0,
                    min_parallax: float = 0.5) -> tuple[np.ndarray | None, np.ndarray]:
    """Fundamental matrix (MAGSAC) of background correspondences and its inlier mask;
    None when the points are too few or barely move (no parallax: F is undefined)."""
    x_prev = np.asarray(x_prev, np.float64).reshape(-1, 2)
    x_cur = np.asarray(x_cur, np.float64).reshape(-1, 2)
    n = len(x_prev)
    if n < 12 or float(np.percentile(np.linalg.norm(x_cur - x_prev, axis=1), 75)) < min_parallax:
        return None, np.zeros(n, bool)
    method = getattr(cv2, "USAC_MAGSAC", cv2.FM_RANSAC)
    F, mask = cv2.findFundamentalMat(x_prev, x_cur, method, threshold, 0.999, 2000)
    if F is None or F.shape != (3, 3):
        return None, np.zeros(n, bool)
    return F, mask.ravel().astype(bool)


# ----------------------------------------------------------------------------- drawing


def flow_to_color(flow: np.ndarray, max_flow: float | None = None) -> np.ndarray:
    """BGR colour map: hue = direction, brightness = magnitude (saturating at ``max_flow``
    px, default the 99th percentile)."""
    f = np.asarray(flow, np.float32)
    mag, ang = cv2.cartToPolar(f[..., 0], f[..., 1], angleInDegrees=True)
    top = max_flow if max_flow is not None else max(float(np.percentile(mag, 99)), 1e-3)
    hsv = np.zeros((*f.shape[:2], 3), np.uint8)
    hsv[..., 0] = (ang / 2).astype(np.uint8)
    hsv[..., 1] = 255
    hsv[..., 2] = np.clip(mag / top * 255, 0, 255).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)


def cluster_colors(n: int) -> np.ndarray:
    hues = (np.arange(n) * 47) % 180
    hsv = np.stack([hues, np.full(n, 200), np.full(n, 255)], axis=1).astype(np.uint8)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0]


def draw_clusters(image: np.ndarray, uv: np.ndarray, vec: np.ndarray, ego: EgoFlow) -> np.ndarray:
    """Sampled flow vectors coloured by DBSCAN cluster: the dominant cluster green, other
    clusters in their own colours, noise red, too short grey; the ego flow ``E`` as an
    arrow at the image centre."""
    out = (image * 0.5).astype(np.uint8) if image.ndim == 3 else cv2.cvtColor(image // 2, cv2.COLOR_GRAY2BGR)
    labels = ego.labels
    others = [c for c in np.unique(labels) if c >= 0 and c != ego.dominant]
    cols = {c: tuple(int(x) for x in col) for c, col in zip(others, cluster_colors(max(len(others), 1)))}
    for (u, v), (du, dv), lab in zip(uv.astype(float), vec.astype(float), labels):
        if lab == ego.dominant:
            col = (0, 220, 0)
        elif lab == -1:
            col = (0, 0, 255)
        elif lab == -2:
            col = (140, 140, 140)
        else:
            col = cols[lab]
        p0 = (int(round(u)), int(round(v)))
        p1 = (int(round(u + 2 * du)), int(round(v + 2 * dv)))
        cv2.line(out, p0, p1, col, 1, cv2.LINE_AA)
        cv2.circle(out, p0, 1, col, -1)
    h, w = out.shape[:2]
    c0 = (w // 2, h // 2)
    e = ego.mean
    cv2.arrowedLine(out, c0, (int(round(c0[0] + 5 * e[0])), int(round(c0[1] + 5 * e[1]))), (255, 255, 255), 2,
                    cv2.LINE_AA, tipLength=0.3)
    return out


# ----------------------------------------------------------------------------- the stage


def analyse(flow: np.ndarray, scale: float, width: int, height: int, boxes: np.ndarray | None,
            cfg: FlowConfig) -> FlowResult:
    """Ego flow and background model of a flow field (the stage minus the flow itself)."""
    stride = cfg.stride or max(8, int(math.sqrt(width * height / max(cfg.max_points, 1))))
    uv = grid_points(width, height, stride, boxes)
    vec = sample_flow(flow, uv, scale).astype(np.float64)
    ego = ego_flow_dbscan(uv, vec, width, height, cfg.min_flow, cfg.eps, cfg.min_samples, cfg.position_scale,
                          cfg.centre_sigma)
    # the fundamental matrix from the dominant cluster's correspondences (plus the short
    # vectors DBSCAN did not see: far background), MAGSAC rejecting what is left over
    seed = ego.inliers | (ego.labels == -2)
    F, inl = fit_fundamental((uv - vec)[seed], uv[seed], cfg.sampson_threshold)
    F_inl = np.zeros(len(uv), bool)
    F_inl[np.flatnonzero(seed)[inl]] = True
    return FlowResult(flow, scale, uv, vec, ego, F, F_inl)


class Flow(Stage):
    """Dense optical flow (DIS or Farneback), DBSCAN ego flow and a fundamental-matrix background."""

    name = "flow"
    Config = FlowConfig
    needs_previous = True
    uses = ("objects.box",)  # object boxes are left out of the background
    provides = ("flow",)

    def __init__(self, config: FlowConfig | None = None) -> None:
        super().__init__(config)
        c = self.config
        self.engine = FlowEngine(c.method, c.scale, c.dis_preset)
        # scikit-learn takes about 0.8 s to import: here, not in the first frame's flow time
        importlib.import_module("sklearn.cluster")

    def process(self, ctx: Context) -> dict:
        prev = ctx.previous
        if prev is None or prev.load_image is None or ctx.frame.load_image is None:
            return {}
        import time

        t0 = time.perf_counter()
        cur_img, prev_img = ctx.frame.image, prev.image
        h, w = cur_img.shape[:2]
        f = self.engine.compute(prev_img, cur_img)
        objects = ctx.objects
        res = analyse(f, self.engine.scale, w, h, objects.xyxy[objects.has("box")], self.config)
        res.grey, res.prev_grey = grey(cur_img), grey(prev_img)
        res.ms = (time.perf_counter() - t0) * 1e3
        ctx.provide("flow", res)
        ctx.debug("flow", lambda: flow_to_color(res.full(w, h)))
        ctx.debug("clusters", lambda: draw_clusters(cur_img, res.uv, res.vec, res.ego))
        return {}
