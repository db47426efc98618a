"""Pure functions of the lane stage: road region, lane-marking mask, ground-plane lane
fitting, colour and style, vanishing point, tracking. :mod:`twin.stages.lanes` wires them
into a stage.

Convention (see :mod:`twin.geometry`): ego frame x forward, y left, z up, metres; a lane
line is ``y = c0 + c1·x + c2·x²`` on the ground (z = 0). Pixel coordinates are the camera
image's (u right, v down, pixel centres at integers); the mask is computed at a *working
scale* ``s`` (0.5 = half resolution) whose pixel ``(u_s, v_s)`` is the full-resolution
pixel ``((u_s + 0.5)/s - 0.5, (v_s + 0.5)/s - 0.5)``.

Method (classical backend):

1. **Road region** from the calibrated ground plane: every working-scale pixel below the
   horizon is intersected with z = 0; the region keeps ``x_min <= x <= x_max`` and
   ``|y| <= y_half``. The same pass stores each pixel's ground point, the expected paint
   width in pixels and the horizontal offset of the ridge filter, so the per-frame work is
   table look-ups.
2. **Mask**: a dark-light-dark ridge filter on the HLS lightness (a lane pixel is brighter
   than the road on both sides, at an offset that follows the perspective: the paint's
   width in pixels, widened where lane lines run slanted in the image) OR a ridge on HLS
   yellowness (hue 15-35 of OpenCV's 0-180 and saturation), HLS being the colour space the
   Einstein Vision report found robust to lighting where HSV was not; pixels not
   continued two rows above or below along the lane direction (towards the forward
   vanishing point) are dropped as clutter, except raised pavement markers (Botts' dots:
   white ridges that are also brighter than the rows above and below, i.e. short blobs);
   nothing inside an object's box counts (the car, not the road, is seen there).
3. **Lanes**: mask pixels map to the ground by look-up and are counted in occupancy cells
   (1 m along x, 5 cm across; a far cell weighs the ground length of its image row), so
   a metre of paint weighs about the same near and far. The lines of one road are near
   parallel, so a coarse-to-fine search picks the shared heading and curvature
   ``(c1, c2)`` that make the lateral histogram of the straightened cells most peaked
   (with a mild prior for straight roads); its peaks are lane candidates. Each is refitted
   on its own pixels (weights 1/x, robust, pulled towards the shared curvature), tested
   for a second line beside it (double line), and scored by its support (share of its
   visible range with paint). The **lane grid** picks the lines: the ego pair is the best
   supported pair of a plausible lane width near the ego's centre, neighbours are kept
   one lane width out even on thin evidence, other lines only on strong evidence.
4. **Attributes**: colour by HLS over the lane's pixels (yellow needs hue, saturation and
   chroma), style from the paint/gap pattern on the image rows the lane crosses (solid,
   dashed, or double from step 3), the nearest lines left/right of the ego are
   ``ego_left``/``ego_right``.

5. **Across frames** (:func:`track_lanes`): tracks carried by the ego motion, born after
   four measurements, kept eight frames without one; the reported lanes never cross or
   crowd each other, at most two a side, and end before a placed vehicle
   (:func:`end_at_vehicles`).

Limitations: the ground is a plane, so lanes climbing a hill beyond the horizon of that
plane cannot be represented; the horizontal ridge filter loses lines that run nearly
horizontal in the image (the far part of sharp curves, R < ~500 m).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import cv2
import numpy as np

from twin.geometry import Camera, Intrinsics

# ---------------------------------------------------------------------------------------
# road region


@dataclass(frozen=True)
class RoadRegion:
    """Per-pixel tables of the working-scale image rows ``v0:`` (see module docstring)."""

    scale: float
    shape: tuple[int, int]  # working-scale image (H, W)
    v0: int  # first working-scale row of the tables
    roi: np.ndarray  # bool (H - v0, W): pixel inside the ground region
    gx: np.ndarray  # float32 ground x of each pixel (NaN above the horizon)
    gy: np.ndarray  # float32 ground y
    offset: np.ndarray  # int32 horizontal offset of the ridge filter, px (working scale)
    weight: np.ndarray  # float32 lateral size of a pixel on the ground, m
    dx_row: np.ndarray  # float32 ground length of a pixel along x, m
    slope: np.ndarray  # float32 du/dv of a line parallel to ego x through the pixel
    footprint: "Footprint"  # nearest visible ground x per lateral position


@functools.lru_cache(maxsize=8)
def _grid(x_min: float, x_max: float, n: int) -> np.ndarray:
    """``np.linspace(x_min, x_max, n)``, made once (read-only: it is shared)."""
    xs = np.linspace(x_min, x_max, n)
    xs.flags.writeable = False
    return xs


@dataclass(frozen=True)
class Footprint:
    """Nearest ground x the region sees at each lateral position (bins of ``step`` m from
    ``y0``; inf where none), to tell where a lane enters the view."""

    y0: float
    step: float
    near_x: np.ndarray

    def x_start(self, coeffs: np.ndarray, x_min: float, x_max: float, n: int = 120) -> float:
        """Nearest x at which the lane y(x) is in view (x_max if never)."""
        xs = _grid(x_min, x_max, n)
        ys = coeffs[0] + coeffs[1] * xs + coeffs[2] * xs * xs
        i = np.floor((ys - self.y0) / self.step).astype(np.int64)
        ok = (i >= 0) & (i < len(self.near_x))
        seen = np.zeros(n, bool)
        seen[ok] = xs[ok] >= self.near_x[i[ok]]
        return float(xs[np.argmax(seen)]) if seen.any() else float(x_max)


def working_size(intr: Intrinsics, scale: float) -> tuple[int, int]:
    return max(1, round(intr.height * scale)), max(1, round(intr.width * scale))


def road_region(camera: Camera, scale: float, x_min: float, x_max: float, y_half: float,
                paint_width: float, max_offset: int = 60) -> RoadRegion:
    """Tables of the ground region seen by ``camera`` at working scale ``scale``."""
    intr = camera.intrinsics
    H, W = working_size(intr, scale)
    sx, sy = W / intr.width, H / intr.height
    # horizon (worst case over the row: roll/yaw tilt it) bounds the first row
    vs = np.arange(H, dtype=np.float64)
    us = np.arange(W, dtype=np.float64)
    uu, vv = np.meshgrid((us + 0.5) / sx - 0.5, (vs + 0.5) / sy - 0.5)
    pts, ok = camera.pixel_to_ground(np.column_stack((uu.ravel(), vv.ravel())))
    ok = ok.reshape(H, W)
    gx = pts[:, 0].reshape(H, W)
    gy = pts[:, 1].reshape(H, W)
    roi = ok & (gx >= x_min) & (gx <= x_max) & (np.abs(gy) <= y_half)
    rows = np.flatnonzero(roi.any(axis=1))
    v0 = int(rows[0]) if len(rows) else H
    sl = slice(v0, H)
    # depth along the optical axis of each ground point -> pixels per metre laterally
    cam_pts = camera.ego_to_cam(np.column_stack((np.nan_to_num(gx[sl]).ravel(),
                                                 np.nan_to_num(gy[sl]).ravel(),
                                                 np.zeros(gx[sl].size))))
    depth = np.maximum(cam_pts[:, 2].reshape(gx[sl].shape), 1e-3)
    ppm = intr.fx * sx / depth  # working-scale px per metre across the view
    # image direction of the ego x axis at each pixel: lines parallel to the lane run
    # towards the forward vanishing point; their horizontal crossing is 1/cos(angle) wider
    step = np.column_stack((np.nan_to_num(gx[sl]).ravel() + 1.0, np.nan_to_num(gy[sl]).ravel(),
                            np.zeros(gx[sl].size)))
    uv2, front = camera.project_ego(step)
    uv1 = np.column_stack((uu[sl].ravel(), vv[sl].ravel()))
    d = uv2 - uv1
    cos = np.abs(d[:, 1]) / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
    slope = np.where(front & (np.abs(d[:, 1]) > 1e-9), d[:, 0] / np.where(np.abs(d[:, 1]) > 1e-9, d[:, 1], 1.0), 0.0)
    slope = np.clip(slope, -8.0, 8.0).reshape(ppm.shape).astype(np.float32)
    cos = np.where(front, np.maximum(cos, 0.15), 1.0).reshape(ppm.shape)
    width_px = paint_width * ppm / cos
    offset = np.clip(np.round(width_px), 1, max_offset).astype(np.int32)
    # ground footprint of a pixel: lateral size and length along x (one row)
    weight = (1.0 / ppm).astype(np.float32)
    gxs = np.nan_to_num(gx[sl], nan=1e6)
    dxv = np.abs(np.diff(gxs, axis=0))
    dx = np.vstack((dxv, dxv[-1:])) if len(dxv) else np.ones_like(gxs)
    dx = np.clip(dx, 0.0, 5.0).astype(np.float32)
    step = 0.1
    nbin = int(np.ceil(2 * y_half / step)) + 1
    near_x = np.full(nbin, np.inf)
    ri = roi[sl]
    bi = np.floor((gy[sl][ri] + y_half) / step).astype(np.int64)
    np.minimum.at(near_x, np.clip(bi, 0, nbin - 1), gx[sl][ri])
    footprint = Footprint(-y_half, step, near_x)
    return RoadRegion(scale=scale, shape=(H, W), v0=v0, roi=roi[sl].copy(), footprint=footprint,
                      gx=gx[sl].astype(np.float32), gy=gy[sl].astype(np.float32),
                      offset=offset, weight=weight, dx_row=dx, slope=slope)


# ---------------------------------------------------------------------------------------
# classical mask


@dataclass(frozen=True)
class MaskParams:
    white_contrast: float = 10.0  # lightness levels (0-255) above both sides
    white_ratio: float = 0.10  # ... and this share of the brighter side
    noise_factor: float = 0.0  # ridge above this multiple of its local mean (0 = off)
    noise_window: tuple[int, int] = (61, 9)  # px (w, h) of that mean at working scale
    white_max_saturation: float = 0.0  # 0 = no limit; else HLS S (0-255) above which white is refused
    yellow_hue: tuple[float, float] = (15.0, 35.0)  # OpenCV hue 0-180
    yellow_min_saturation: float = 70.0
    yellow_contrast: float = 25.0  # saturation levels above both sides
    yellow_min_lightness: float = 60.0
    yellow_min_chroma: float = 35.0  # max - min of RGB (0-255): HLS saturation alone is unstable near white
    dot_contrast: float = 10.0  # lightness above the rows around it for a raised marker (0 = not looked for)


def _side_maps(region: RoadRegion) -> tuple:
    """cv2.remap tables sampling each pixel's left and right ridge neighbours."""
    h, w = region.offset.shape
    cols = np.arange(w, dtype=np.float32)[None, :]
    rows = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w))
    out = []
    for sign in (-1.0, 1.0):
        mx = np.clip(cols + sign * region.offset, 0, w - 1).astype(np.float32)
        out.append(cv2.convertMaps(mx, np.ascontiguousarray(rows), cv2.CV_16SC2, nninterpolation=True))
    return tuple(out)


def classical_mask(image: np.ndarray, region: RoadRegion, p: MaskParams,
                   cache: dict | None = None, hidden: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Lane-pixel mask (uint8 0/255, working scale, full frame), the HLS image of the
    region rows (``(H - v0, W, 3)`` uint8) of a BGR ``image``, and the mask pixels
    ``(rows, cols)`` in those table rows. ``hidden`` (bool, the table rows' shape) marks
    pixels covered by objects, which are never paint."""
    H, W = region.shape
    v0 = region.v0
    mask = np.zeros((H, W), np.uint8)
    if v0 >= H:
        e = np.zeros(0, np.int64)
        return mask, np.zeros((0, W, 3), np.uint8), (e, e)
    h_full = image.shape[0]
    # resize only the rows the region needs (a few rows of margin for the interpolation)
    r0 = max(0, int(np.floor(v0 * h_full / H)) - 2)
    small = cv2.resize(image[r0:], (W, H - int(round(r0 * H / h_full))), interpolation=cv2.INTER_AREA)
    small = small[small.shape[0] - (H - v0):]
    hls = cv2.cvtColor(small, cv2.COLOR_BGR2HLS)
    cache = {} if cache is None else cache
    if "maps" not in cache:
        cache["maps"] = _side_maps(region)
    (l1, l2), (r1, r2) = cache["maps"]
    blur = cv2.blur(hls, (3, 3))  # hue blurred too but unused
    left = cv2.remap(blur, l1, l2, cv2.INTER_NEAREST)
    right = cv2.remap(blur, r1, r2, cv2.INTER_NEAREST)
    # ridge height above the higher side (saturating uint8 arithmetic)
    _, dl, ds = cv2.split(cv2.min(cv2.subtract(blur, left), cv2.subtract(blur, right)))
    _, side, _ = cv2.split(cv2.max(left, right))
    thr = np.maximum(cv2.convertScaleAbs(side, alpha=p.white_ratio), np.uint8(min(255, p.white_contrast)))
    if p.noise_factor > 0:  # textured or glaring surfaces: a multiple of the local mean response
        thr = np.maximum(thr, cv2.convertScaleAbs(cv2.blur(dl, p.noise_window), alpha=p.noise_factor))
    white = dl > thr
    if p.white_max_saturation > 0:
        white &= hls[..., 2] <= p.white_max_saturation
    # yellow: only pixels saturated enough are looked at
    yellow = np.zeros_like(white)
    cand = np.flatnonzero((hls[..., 2] >= p.yellow_min_saturation).ravel())
    if len(cand):
        sub = hls.reshape(-1, 3)[cand]
        ok = yellow_pixels(sub, p) & (ds.ravel()[cand] > p.yellow_contrast)
        yellow.ravel()[cand[ok]] = True
    m = continuity_filter((white | yellow) & region.roi, region.slope)
    if p.dot_contrast > 0:  # raised pavement markers: short, so the continuity test would drop them
        m |= white & region.roi & _vertical_ridge(blur[..., 1], p.dot_contrast)
    if hidden is not None:
        m &= ~hidden
    mask[v0:] = m.view(np.uint8) * 255
    return mask, hls, pixels_of(m)


def _vertical_ridge(light: np.ndarray, contrast: float, step: int = 2) -> np.ndarray:
    """Pixels brighter by ``contrast`` than the pixels ``step`` rows above and below: a
    blob short along the image column (a raised pavement marker, a Botts' dot), which a
    painted line running towards the horizon never is."""
    L = light.astype(np.int16)
    up = np.empty_like(L)
    down = np.empty_like(L)
    up[step:], up[:step] = L[:-step], L[:1]
    down[:-step], down[-step:] = L[step:], L[-1:]
    return (L - np.maximum(up, down)) > contrast


def pixels_of(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.nonzero`` of a 2D mask, row by row, ten times faster (it runs on the flat array)."""
    return np.divmod(np.flatnonzero(m), m.shape[1])


def continuity_filter(m: np.ndarray, slope: np.ndarray, step: int = 2, return_pixels: bool = False):
    """Keep mask pixels continued ``step`` rows above or below along the lane direction
    (towards the forward vanishing point, one column of slack): paint is elongated along
    the road, clutter from vehicles and texture mostly is not."""
    h, w = m.shape
    rr, cc = pixels_of(m)
    if len(rr) == 0:
        return (m, (rr, cc)) if return_pixels else m
    md = m.copy()
    md[:, 1:] |= m[:, :-1]
    md[:, :-1] |= m[:, 1:]
    s = slope[rr, cc]
    ok = np.zeros(len(rr), bool)
    for sign in (-1, 1):
        r2 = rr + sign * step
        c2 = np.round(cc + sign * step * s).astype(np.int64)
        valid = (r2 >= 0) & (r2 < h) & (c2 >= 0) & (c2 < w)
        ok[valid] |= md[r2[valid], c2[valid]]
    out = np.zeros_like(m)
    rr, cc = rr[ok], cc[ok]
    out[rr, cc] = True
    if return_pixels:
        return out, (rr, cc)
    return out


def yellow_pixels(hls: np.ndarray, p: MaskParams) -> np.ndarray:
    """Boolean map of HLS pixels (any shape ``(..., 3)``) that look like yellow paint: hue
    in range, saturated, not dark, and with real chroma (HLS saturation of a bright,
    slightly warm white is high too)."""
    h = hls[..., 0]
    L = hls[..., 1].astype(np.int32)
    S = hls[..., 2].astype(np.int32)
    chroma = S * (255 - np.abs(2 * L - 255)) // 255
    return (h >= p.yellow_hue[0]) & (h <= p.yellow_hue[1]) & (S >= p.yellow_min_saturation) \
        & (L >= p.yellow_min_lightness) & (chroma >= p.yellow_min_chroma)


# ---------------------------------------------------------------------------------------
# lane fitting on the ground


@dataclass
class LaneFit:
    """One lane line fitted on the ground (ego frame)."""

    coeffs: np.ndarray  # (c0, c1, c2): y = c0 + c1 x + c2 x^2
    x_start: float  # nearest x with paint, m
    x_end: float  # farthest x with paint, m
    support: float  # share of the visible x-range with paint (0..1)
    residual: float  # weighted RMS lateral residual, m
    paint: float  # paint area, m^2
    index: np.ndarray = field(repr=False)  # indices of its points in the input arrays
    style: str = "unknown"
    color: str = "unknown"
    side: str = "unknown"
    double: bool = False
    confidence: float = 0.0
    id: int | None = None

    def y(self, x: np.ndarray | float) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        return self.coeffs[0] + self.coeffs[1] * x + self.coeffs[2] * x * x


@dataclass(frozen=True)
class FitParams:
    x_min: float = 3.0
    x_max: float = 60.0
    y_half: float = 10.0
    x_search: float = 40.0  # points beyond only extend lanes found nearer
    bin: float = 0.05  # lateral histogram bin, m
    cell: float = 1.0  # length of an occupancy cell along x, m
    max_heading: float = 0.15  # |c1| searched
    max_curvature: float = 2.5e-3  # |c2| searched (radius >= 200 m)
    min_separation: float = 1.2  # distinct lane lines at least this far apart, m
    band: float = 0.35  # half width of a lane's point band, m
    min_length: float = 3.0  # metres of x with paint for a line
    min_support: float = 0.12  # share of the visible range (to x_search) with paint, lines off the lane grid
    slot_support: float = 0.04  # ... lines where the lane grid expects one
    lane_width: float = 3.6  # assumed when only one ego line is seen, m
    lane_width_range: tuple[float, float] = (2.5, 4.8)
    centre_weight: float = 0.2  # per metre the ego pair's centre is off the ego
    slot_tolerance: float = 0.2  # share of the lane width a neighbour line may be off its slot
    peak_ratio: float = 0.03  # a peak below this share of the strongest is noise
    shape_prior: float = 1.0  # pull of a lane's own heading/curvature to the shared one
    heading_sigma: float = 0.15  # prior of the shared shape search (score x exp(-(c/sigma)^2/2))
    curvature_sigma: float = 3e-3
    double_gap: tuple[float, float] = (0.18, 0.6)  # centre spacing of the two lines of a double line, m


def _cells(x: np.ndarray, y: np.ndarray, p: FitParams,
           row_len: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centres and weights of the occupied (cell x bin) cells. Counting cells, not pixels,
    makes a metre of paint weigh the same near (many pixels) and far (few pixels); far
    away one image row spans several cells, so a cell weighs the ground length of its
    rows (``row_len`` per point, m) in cells, 1 to 6."""
    nb = int(np.ceil(2 * p.y_half / p.bin)) + 1
    xi = np.floor((x - p.x_min) / p.cell).astype(np.int64)
    yi = np.floor((y + p.y_half) / p.bin).astype(np.int64)
    ok = (xi >= 0) & (yi >= 0) & (yi < nb)
    key = xi[ok] * nb + yi[ok]
    u, inv = np.unique(key, return_inverse=True)
    if row_len is None:
        w = np.ones(len(u))
    else:
        w = np.zeros(len(u))
        np.maximum.at(w, inv, np.clip(row_len[ok] / p.cell, 1.0, 6.0))
    return (u // nb + 0.5) * p.cell + p.x_min, (u % nb + 0.5) * p.bin - p.y_half, w


def _n_cells(x: np.ndarray, cell: float) -> int:
    """How many ``cell``-long stretches of x the points occupy."""
    if not len(x):
        return 0
    k = np.floor(x / cell).astype(np.int64)
    return int(np.count_nonzero(np.bincount(k - k.min())))


def _solve3(m: np.ndarray, v: np.ndarray) -> np.ndarray | None:
    """``m⁻¹ v`` for a 3x3 ``m`` by Cramer's rule (np.linalg.solve costs ten times more
    on so small a system, solved once per lane and iteration); None where ``m`` is singular."""
    (a, b, c), (d, e, f), (g, h, i) = m.tolist()
    x, y, z = v.tolist()
    ei_fh, di_fg, dh_eg = e * i - f * h, d * i - f * g, d * h - e * g
    det = a * ei_fh - b * di_fg + c * dh_eg
    if not np.isfinite(det) or det == 0.0:
        return None
    yi_fz, dz_yg, ez_yh = y * i - f * z, d * z - y * g, e * z - y * h
    return np.array([x * ei_fh - b * yi_fz - c * ez_yh,
                     a * yi_fz - x * di_fg + c * dz_yg,
                     a * ez_yh - b * dz_yg + x * dh_eg]) / det


def _search_shape(cx: np.ndarray, cy: np.ndarray, cw: np.ndarray, p: FitParams) -> tuple[float, float]:
    """Shared (c1, c2) that make the lateral histogram of the straightened cells
    y - c1 x - c2 x^2 most peaked (coarse to fine grid search)."""
    nb = int(np.ceil(2 * p.y_half / p.bin)) + 1
    best = (0.0, 0.0)
    span1, span2 = p.max_heading, p.max_curvature
    n1, n2 = 9, 7
    xx = cx * cx
    # bins in units of p.bin: each shape's histogram gets a bin of its own below and above
    # the road (what the shift moves off it), dropped after counting
    u, ux, uxx = (cy + p.y_half) / p.bin, cx / p.bin, xx / p.bin
    n_shapes = n1 * n2
    weights = np.tile(cw, n_shapes)
    base = (np.arange(n_shapes) * (nb + 2) + 1)[:, None]
    for _ in range(3):
        c1s = best[0] + np.linspace(-span1, span1, n1)
        c2s = best[1] + np.linspace(-span2, span2, n2)
        C1, C2 = np.meshgrid(c1s, c2s, indexing="ij")
        C1, C2 = C1.ravel(), C2.ravel()
        b = np.floor(u[None, :] - C1[:, None] * ux[None, :] - C2[:, None] * uxx[None, :])
        np.clip(b, -1, nb, out=b)
        hist = np.bincount((b.astype(np.int64) + base).ravel(), weights=weights,
                           minlength=n_shapes * (nb + 2)).reshape(n_shapes, nb + 2)[:, 1:-1]
        hist = hist[:, :-2] + 2 * hist[:, 1:-1] + hist[:, 2:]  # [1 2 1] smoothing
        # a mild prior for straight roads: clutter alone must not bend the lanes
        prior = np.exp(-0.5 * ((C1 / p.heading_sigma) ** 2 + (C2 / p.curvature_sigma) ** 2))
        score = (hist * hist).sum(axis=1) * prior
        k = int(np.argmax(score))
        best = (float(C1[k]), float(C2[k]))
        span1, span2 = span1 * 2.5 / (n1 - 1), span2 * 2.5 / (n2 - 1)
    return best


def _peaks(hist: np.ndarray, min_sep_bins: int, min_value: float) -> list[int]:
    """Indices of local maxima above ``min_value``, strongest first, ``min_sep_bins`` apart."""
    if len(hist) < 3:
        return []
    local = np.flatnonzero((hist[1:-1] >= hist[:-2]) & (hist[1:-1] > hist[2:]) & (hist[1:-1] >= min_value)) + 1
    order = local[np.argsort(-hist[local], kind="stable")]
    taken: list[int] = []
    for i in order:
        if all(abs(i - j) >= min_sep_bins for j in taken):
            taken.append(int(i))
    return taken


def fit_lanes(x: np.ndarray, y: np.ndarray, p: FitParams, footprint: Footprint | None = None,
              row_len: np.ndarray | None = None) -> list[LaneFit]:
    """Lane lines from ground points ``(x, y)`` (one per mask pixel), left to right;
    ``footprint`` (the road region's) tells where each lane enters the view, for its
    support (without it the view starts at ``x_min`` everywhere); ``row_len`` is the ground
    length of each point's image row (see :func:`_cells`)."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    return select_lanes(lane_candidates(x, y, p, footprint, row_len=row_len), p)


def lane_candidates(x: np.ndarray, y: np.ndarray, p: FitParams, footprint: Footprint | None = None,
                    max_candidates: int = 12, row_len: np.ndarray | None = None) -> list[LaneFit]:
    """The strongest peaks of the straightened lateral histogram, each refitted on its own."""
    if len(x) < 10:
        return []
    near = x <= p.x_search
    cx, cy, cw = _cells(x[near], y[near], p, None if row_len is None else row_len[near])
    if len(cx) < 3:
        return []
    c1, c2 = _search_shape(cx, cy, cw, p)
    nb = int(np.ceil(2 * p.y_half / p.bin))
    b = np.clip(((cy - c1 * cx - c2 * cx * cx + p.y_half) / p.bin).astype(np.int64), 0, nb - 1)
    hist = np.convolve(np.bincount(b, weights=cw, minlength=nb),
                       np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0, mode="same")
    peaks = _peaks(hist, max(1, int(round(p.min_separation / p.bin))),
                   max(hist.max() * p.peak_ratio, 0.5))[:max_candidates]
    ys = y - c1 * x - c2 * x * x
    order = np.argsort(ys, kind="stable")
    ys_sorted = ys[order]
    fw_all = 1.0 / np.maximum(x, 1.0)  # per-pixel fit weight: near pixels are precise
    lam = p.shape_prior * np.array([0.0, 0.02, 2.0])
    sc = np.array([1.0, 10.0, 100.0])  # coefficients in units of x/10
    fits: list[LaneFit] = []
    used = np.zeros(len(x), bool)
    for pk in peaks:
        c0 = (pk + 0.5) * p.bin - p.y_half
        lo, hi = np.searchsorted(ys_sorted, [c0 - p.band, c0 + p.band])
        sel = order[lo:hi]
        sel = sel[~used[sel]]
        if len(sel) < 5 or _n_cells(x[sel], p.cell) * p.cell < p.min_length:
            continue  # too short to be a lane line: skip the fit
        prior = np.array([c0, c1, c2]) * sc
        xx, yy = x[sel], y[sel]
        xs = xx / 10.0
        A = np.vstack((np.ones_like(xs), xs, xs * xs))  # (3, n)
        powers = np.vstack((A, A[2] * xs, A[2] * A[2]))  # x^0..x^4: the normal equations' moments
        fw = fw_all[sel] / fw_all[sel].sum()
        c = prior.copy()
        keep = np.ones(len(sel), bool)
        band = p.band
        for it in range(3):
            r = yy - c @ A
            if it:
                rms = np.sqrt(np.dot(fw * keep, r * r) / max(np.dot(fw, keep), 1e-12))
                band = max(0.12, min(p.band, 3.0 * rms))
            keep = np.abs(r) < band
            if keep.sum() < 5:
                break
            w = fw * keep * np.minimum(1.0, 0.06 / np.maximum(np.abs(r), 1e-6))  # Huber weights
            m = powers @ w
            normal = np.array([[m[0], m[1], m[2]], [m[1], m[2], m[3]], [m[2], m[3], m[4]]]) + np.diag(lam)
            solved = _solve3(normal, A @ (w * yy) + lam * prior)
            if solved is None:
                break
            c = solved
        r = yy - c @ A
        rms = np.sqrt(np.dot(fw * keep, r * r) / max(np.dot(fw, keep), 1e-12))
        keep = np.abs(r) < max(0.12, min(p.band, 3.0 * rms))
        idx = sel[keep]
        if len(idx) < 5:
            continue
        coeffs = c / sc
        # a second line alongside (double line): both go into the lane, centred between them
        lo, hi = np.searchsorted(ys_sorted, [c0 - 0.8, c0 + 0.8])
        wide = order[lo:hi]
        wide = wide[~used[wide]]
        rw = y[wide] - (coeffs[0] + coeffs[1] * x[wide] + coeffs[2] * x[wide] ** 2)
        shift = _second_line(rw, x[wide], x[idx], p)
        double = shift is not None
        if double:
            idx = wide[np.abs(rw - shift) < p.double_gap[1] / 2 + 0.1]
            coeffs = coeffs + np.array([shift, 0.0, 0.0])
            xx = x[idx]
            keep = np.ones(len(idx), bool)
            r = y[idx] - (coeffs[0] + coeffs[1] * xx + coeffs[2] * xx * xx)
            fw = fw_all[idx] / fw_all[idx].sum()
        used[idx] = True
        px = xx[keep]
        x_vis = p.x_min if footprint is None else max(p.x_min, footprint.x_start(coeffs, p.x_min, p.x_max))
        length = float(_n_cells(px, p.cell)) * p.cell
        near_len = float(_n_cells(px[px <= p.x_search], p.cell)) * p.cell
        support = float(min(1.0, near_len / max(p.cell, p.x_search - x_vis)))
        resid = float(np.sqrt(np.dot(fw[keep], r[keep] ** 2) / max(fw[keep].sum(), 1e-12)))
        fits.append(LaneFit(coeffs=coeffs, x_start=float(px.min()), x_end=float(px.max()), support=support,
                            residual=resid, paint=length, index=idx, double=double))
    return fits


def select_lanes(cands: list[LaneFit], p: FitParams, x_ref: float = 5.0) -> list[LaneFit]:
    """Lane lines among the candidates, using the lane grid: the ego pair is the best
    supported pair of a plausible lane width with no strong line between them; beyond it a
    line is kept where the grid expects one (ego line +- k widths) even on thin evidence,
    elsewhere only on strong evidence."""
    ok = [c for c in cands if c.paint >= p.min_length]
    if not ok:
        return []
    y0 = {id(c): float(c.y(x_ref)) for c in ok}
    strong = [c for c in ok if c.support >= p.min_support]
    left = [c for c in strong if y0[id(c)] > 0]
    right = [c for c in strong if y0[id(c)] <= 0]
    lo, hi = p.lane_width_range
    best, best_score = None, -1.0
    for l in left:
        for r in right:
            w = y0[id(l)] - y0[id(r)]
            if not lo <= w <= hi:
                continue
            between = [c for c in strong if y0[id(r)] < y0[id(c)] < y0[id(l)]]
            # the ego drives near its lane's centre: off-centre pairs pay for it
            centre = abs(y0[id(l)] + y0[id(r)]) / 2
            score = l.support + r.support - 0.5 * sum(c.support for c in between) - p.centre_weight * centre
            if score > best_score:
                best, best_score = (l, r), score
    chosen: list[LaneFit] = []
    if best is not None:
        l, r = best
        width = y0[id(l)] - y0[id(r)]
        chosen = [l, r]
    else:  # one side only (or no plausible pair): the nearest strong line of each side
        width = p.lane_width
        if left:
            chosen.append(min(left, key=lambda c: y0[id(c)]))
        if right:
            chosen.append(max(right, key=lambda c: -abs(y0[id(c)])))
        if not chosen:
            return []
    # neighbour lines, outwards from the chosen ones, one lane width at a time
    for sign in (1.0, -1.0):
        side = [c for c in chosen if np.sign(y0[id(c)] or -1.0) == sign]
        if not side:
            continue
        edge = y0[id(side[0])]
        for _ in range(3):
            target = edge + sign * width
            tol = p.slot_tolerance * width
            taken = {id(c) for c in chosen}
            in_slot = [c for c in ok if id(c) not in taken and abs(y0[id(c)] - target) <= tol
                       and c.support >= p.slot_support]
            if not in_slot:  # a strong line may still bound a narrower or wider lane
                in_slot = [c for c in strong if id(c) not in taken
                           and 0.7 * width <= sign * (y0[id(c)] - edge) <= 1.4 * width]
            if not in_slot:
                break
            pick = max(in_slot, key=lambda c: c.support - abs(y0[id(c)] - target) / width)
            chosen.append(pick)
            edge = y0[id(pick)]
    chosen.sort(key=lambda c: -y0[id(c)])
    return chosen


# ---------------------------------------------------------------------------------------
# style, colour, sides, confidence


def lane_style(painted: np.ndarray, x_of_row: np.ndarray) -> tuple[str, float]:
    """``solid``, ``dashed`` or ``unknown`` from the paint/gap pattern along a lane.

    ``painted`` tells for each image row the lane crosses (ordered near to far) whether a
    lane pixel lies on it, ``x_of_row`` the ground distance of that crossing. Rows are the
    natural sampling: far away one row spans metres, so metre bins would show false gaps.
    Solid: paint on most rows and no gap longer than 2.5 m; dashed: gaps of 3 m or more
    between at least two paint runs (or one run and a long gap). Also returns the fill.
    """
    n = len(painted)
    if n < 8 or float(x_of_row[-1] - x_of_row[0]) < 6.0:
        return "unknown", 0.0
    occ = np.asarray(painted, bool)
    fill = float(occ.mean())
    # gaps: maximal runs of unpainted rows, measured from the last paint before to the
    # first paint after (or the range ends)
    edges = np.diff(np.concatenate(([1], occ.astype(np.int8), [1])))
    g0, g1 = np.flatnonzero(edges == -1), np.flatnonzero(edges == 1)
    xa = x_of_row[np.maximum(g0 - 1, 0)]
    xb = x_of_row[np.minimum(g1, n - 1)]
    gaps = xb - xa
    runs = int((np.diff(np.concatenate(([0], occ.astype(np.int8)))) == 1).sum())
    long_gap = float(gaps.max()) if len(gaps) else 0.0
    if fill >= 0.7 and long_gap < 2.5:
        return "solid", fill
    if long_gap >= 3.0 and fill <= 0.75 and (runs >= 2 or long_gap >= 6.0):
        return "dashed", fill
    return "unknown", fill


def lane_color(hls_pixels: np.ndarray, mp: MaskParams, min_share: float = 0.3) -> str:
    """``yellow`` when at least ``min_share`` of the lane's pixels are yellow in HLS, else
    ``white`` when they are bright and unsaturated; ``unknown`` without pixels."""
    if len(hls_pixels) < 5:
        return "unknown"
    yel = yellow_pixels(hls_pixels, mp)
    if yel.mean() >= min_share:
        return "yellow"
    return "white"


def _second_line(resid: np.ndarray, x: np.ndarray, x_main: np.ndarray, p: FitParams) -> float | None:
    """Double line test on the residual profile of the points around a fitted lane: the
    two strongest peaks are ``double_gap`` apart, of similar height (ratio >= 0.5), with a
    clear dip between, each at least 9 m long, and over the shorter one's x-range (far away
    the two merge in the mask) each covers at least 70 % of the x-cells either covers (a
    seam or a shadow edge beside a dashed line is not a second line). Returns the
    shift from the fit to the midpoint of the two lines, or None."""
    if len(resid) < 30 or _n_cells(x_main, p.cell) * p.cell < 3 * p.min_length:
        return None
    bin_ = 0.04
    lo = -0.8
    n = int(round(1.6 / bin_))
    i = np.clip(((resid - lo) / bin_).astype(np.int64), 0, n - 1)
    h = np.convolve(np.bincount(i, weights=1.0 / np.maximum(x, 1.0), minlength=n), [0.25, 0.5, 0.25], mode="same")
    pk = _peaks(h, 2, h.max() * 0.5)
    if len(pk) < 2:
        return None
    a, b = sorted(pk[:2])
    gap = (b - a) * bin_
    if not (p.double_gap[0] <= gap <= p.double_gap[1]) or h[a:b + 1].min() >= 0.4 * min(h[a], h[b]):
        return None
    ya, yb = lo + (a + 0.5) * bin_, lo + (b + 0.5) * bin_
    cells = np.floor(x / p.cell)
    on_a, on_b = np.abs(resid - ya) < 0.1, np.abs(resid - yb) < 0.1
    # far away the two lines merge in the mask: compare them where both are resolved,
    # i.e. over the x-range of the shorter one
    ca, cb = np.unique(cells[on_a]), np.unique(cells[on_b])
    if len(ca) == 0 or len(cb) == 0:
        return None
    short = ca if np.ptp(ca) <= np.ptp(cb) else cb
    if len(short) == 0 or (short.max() - short.min() + 1) * p.cell < 3 * p.min_length:
        return None
    lo_c, hi_c = short.min(), short.max()
    ra, rb = ca[(ca >= lo_c) & (ca <= hi_c)], cb[(cb >= lo_c) & (cb <= hi_c)]
    union = len(np.union1d(ra, rb))
    if min(len(ra), len(rb)) < 0.7 * union:
        return None
    return float((ya + yb) / 2)


def assign_sides(fits: list[LaneFit], x_ref: float = 5.0) -> None:
    """Mark the nearest line left (y > 0) and right (y < 0) of the ego as ego_left/right."""
    left = [f for f in fits if f.y(x_ref) > 0]
    right = [f for f in fits if f.y(x_ref) <= 0]
    for f in fits:
        f.side = "other"
    if left:
        min(left, key=lambda f: f.y(x_ref)).side = "ego_left"
    if right:
        max(right, key=lambda f: f.y(x_ref)).side = "ego_right"


def keep_nearest(fits: list[LaneFit], per_side: int, x_ref: float = 5.0) -> list[LaneFit]:
    """At most ``per_side`` lines on each side of the ego (0 = all)."""
    if per_side <= 0:
        return fits
    left = sorted((f for f in fits if f.y(x_ref) > 0), key=lambda f: f.y(x_ref))[:per_side]
    right = sorted((f for f in fits if f.y(x_ref) <= 0), key=lambda f: -f.y(x_ref))[:per_side]
    keep = {id(f) for f in left + right}
    return [f for f in fits if id(f) in keep]


# ---------------------------------------------------------------------------------------
# vanishing point / camera from the image


def lsq_intersection(p0: np.ndarray, d: np.ndarray, w: np.ndarray) -> np.ndarray | None:
    """Weighted least-squares intersection of 2D lines through ``p0`` along ``d``."""
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    n = np.column_stack((-d[:, 1], d[:, 0]))
    A = (n * w[:, None]).T @ n
    b = (n * w[:, None]).T @ (n * p0).sum(1)
    if np.linalg.cond(A) > 1e8:
        return None
    return np.linalg.solve(A, b)


def vanishing_point(image: np.ndarray, intrinsics: Intrinsics | None = None,
                    seed: int = 0) -> np.ndarray | None:
    """Forward vanishing point ``(u, v)`` (undistorted pixels when ``intrinsics`` has
    distortion) of a road image from its slanted line segments: Canny + probabilistic
    Hough on the lower part of the image, RANSAC over segment pairs, then a
    length-weighted least-squares intersection of the inliers."""
    g = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    h, w = g.shape
    s = 640.0 / w
    gs = cv2.resize(g, (640, max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    e = cv2.Canny(cv2.GaussianBlur(gs, (5, 5), 0), 40, 120)
    e[: int(gs.shape[0] * 0.3)] = 0
    segs = cv2.HoughLinesP(e, 1, np.pi / 180, 30, minLineLength=25, maxLineGap=5)
    if segs is None:
        return None
    sg = (segs.reshape(-1, 4).astype(np.float64) + 0.5) / s - 0.5
    a, b = sg[:, :2], sg[:, 2:]
    if intrinsics is not None and intrinsics.distorted:
        K, D = intrinsics.K, np.asarray(intrinsics.dist)
        a = cv2.undistortPoints(a.reshape(-1, 1, 2), K, D, P=K).reshape(-1, 2)
        b = cv2.undistortPoints(b.reshape(-1, 1, 2), K, D, P=K).reshape(-1, 2)
    d = b - a
    L = np.hypot(d[:, 0], d[:, 1])
    ang = np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 180
    keep = (((ang > 15) & (ang < 80)) | ((ang > 100) & (ang < 165))) & (L > 0)
    a, d, L = a[keep], d[keep], L[keep]
    if len(a) < 2:
        return None
    n = np.column_stack((-d[:, 1], d[:, 0])) / L[:, None]
    c = (n * a).sum(1)
    rng = np.random.default_rng(seed)
    best, best_score = None, -1.0
    for _ in range(200):
        i, j = rng.choice(len(a), 2, replace=False)
        A = np.array([n[i], n[j]])
        if abs(np.linalg.det(A)) < 0.05:
            continue
        pt = np.linalg.solve(A, [c[i], c[j]])
        if not (-w < pt[0] < 2 * w and -h < pt[1] < h):
            continue
        score = float((L * (np.abs(n @ pt - c) < 3.0 * w / 1280)).sum())
        if score > best_score:
            best, best_score = pt, score
    if best is None:
        return None
    inl = np.abs(n @ best - c) < 6.0 * w / 1280
    # both directions must be present (left- and right-leaning segments)
    side = np.sign(n[inl, 0] * n[inl, 1])
    if len(np.unique(side)) < 2:
        return None
    return lsq_intersection(a[inl], d[inl], L[inl])


def camera_from_vanishing_point(intrinsics: Intrinsics, vp: np.ndarray, height: float,
                                roll: float = 0.0) -> Camera:
    """The camera whose forward (ego x) vanishing point is ``vp`` (undistorted pixels):
    ``v = cy - fy·tan(pitch)``, ``u = cx + fx·tan(yaw)/cos(pitch)``."""
    k = intrinsics
    pitch = float(np.arctan((k.cy - vp[1]) / k.fy))
    yaw = float(np.arctan((vp[0] - k.cx) * np.cos(pitch) / k.fx))
    return Camera.mounted(k, height, pitch=pitch, roll=roll, yaw=yaw)


def lane_image_points(coeffs: np.ndarray, camera: Camera, x_from: float, x_to: float,
                      n: int = 200, geometric: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Image pixels ``(N, 2)`` (distorted like the camera's images) of a ground lane between
    x_from and x_to; the mask marks those in front of the camera."""
    xs = np.geomspace(x_from, x_to, n) if geometric else np.linspace(x_from, x_to, n)
    ys = coeffs[0] + coeffs[1] * xs + coeffs[2] * xs * xs
    return camera.project_ego(np.column_stack((xs, ys, np.zeros_like(xs))))


def vanishing_point_from_lanes(fits: list[LaneFit], uv: np.ndarray, gx: np.ndarray,
                               intrinsics: Intrinsics, x_max: float = 35.0,
                               min_pixels: int = 30) -> np.ndarray | None:
    """Forward vanishing point (undistorted pixels) from the image lines of the lanes'
    own mask pixels: a total-least-squares line through each lane's pixels nearer than
    ``x_max`` (``uv`` full-resolution pixels and ``gx`` ground x of every mask pixel,
    indexed by each fit's ``index``), intersected with weights by pixel count and extent."""
    p0s, ds, ws = [], [], []
    for f in fits:
        idx = f.index[gx[f.index] <= x_max]
        if len(idx) < min_pixels:
            continue
        pts = uv[idx]
        if intrinsics.distorted:
            K, D = intrinsics.K, np.asarray(intrinsics.dist)
            pts = cv2.undistortPoints(pts.reshape(-1, 1, 2), K, D, P=K).reshape(-1, 2)
        c = pts.mean(axis=0)
        _, sv, vt = np.linalg.svd(pts - c, full_matrices=False)
        d = vt[0]
        if sv[0] < 1e-6 or abs(d[1]) < 0.2:  # nearly horizontal: no use for the VP
            continue
        extent = float(np.ptp((pts - c) @ d))
        p0s.append(c)
        ds.append(d)
        ws.append(np.sqrt(len(idx)) * extent)
    if len(p0s) < 2:
        return None
    d = np.array(ds)
    lean = np.sign(d[:, 0] * d[:, 1])
    if len(np.unique(lean)) < 2:
        return None
    return lsq_intersection(np.array(p0s), d, np.array(ws))


# ---------------------------------------------------------------------------------------
# tracking


@dataclass
class TrackParams:
    gate: float = 1.0  # m, lateral distance at x_ref to continue a track (under half a lane)
    x_ref: float = 10.0
    alpha: float = 0.6  # weight of the new measurement in the smoothed coefficients
    keep: int = 8  # frames a reported track survives without a measurement (dashes, occlusions)
    remember: int = 25  # ... and is remembered unreported after that, so a line seen again takes its id back
    min_hits: int = 4  # measurements before a track is reported (fewer at the start of a sequence)
    keep_unborn: int = 1  # frames in a row an unreported track may miss (a dashed line is not seen every frame)
    min_gap: float = 1.0  # m: reported lanes nearer than this over their shared range are one too many
    per_side: int = 2  # reported lanes each side of the ego (0 = all)


def move_points(x: np.ndarray, y: np.ndarray, dx: float, dyaw: float) -> tuple[np.ndarray, np.ndarray]:
    """Ground points of the last ego frame in this one, after the ego drove ``dx`` m along
    an arc turning ``dyaw`` rad (left positive)."""
    tx, ty = dx * np.cos(dyaw / 2), dx * np.sin(dyaw / 2)  # chord of the arc
    cs, sn = np.cos(dyaw), np.sin(dyaw)
    px, py = x - tx, y - ty
    return cs * px + sn * py, -sn * px + cs * py


PAINT_CELL = (0.25, 0.05, 0.01)  # m: x, y and row-length steps of the paint a track keeps


def pack_paint(x: np.ndarray, y: np.ndarray, row_len: np.ndarray) -> np.ndarray:
    """Ground paint points as int32 ``(3, N)`` cell indices (:data:`PAINT_CELL`), one per
    occupied cell (its longest row kept): compact enough to checkpoint every frame, and
    as fine as the fit's own cells."""
    q = np.round(np.vstack((x, y, row_len)) / np.array(PAINT_CELL)[:, None]).astype(np.int64)
    if not q.shape[1]:
        return q.astype(np.int32)
    order = np.lexsort((-q[2], q[1], q[0]))
    q = q[:, order]
    first = np.concatenate(([True], (np.diff(q[0]) != 0) | (np.diff(q[1]) != 0)))
    return q[:, first].astype(np.int32)


def unpack_paint(cells: np.ndarray) -> np.ndarray:
    """``(3, N)`` float64 x, y, row length of :func:`pack_paint` cells."""
    return np.asarray(cells, np.float64).reshape(3, -1) * np.array(PAINT_CELL)[:, None]


def move_lane(coeffs, x_start: float, x_end: float, dx: float, dyaw: float) -> tuple[np.ndarray, float, float]:
    """A ground lane ``y = c0 + c1 x + c2 x²`` (over ``x_start..x_end``) after the ego
    moved (:func:`move_points`)."""
    c = np.asarray(coeffs, np.float64)
    xs = np.linspace(x_start, max(x_end, x_start + 1.0), 24)
    x2, y2 = move_points(xs, c[0] + c[1] * xs + c[2] * xs * xs, dx, dyaw)
    return np.polyfit(x2, y2, 2)[::-1], float(x2[0]), float(x2[-1])


def _y_at(c, x: float) -> float:
    return float(c[0] + c[1] * x + c[2] * x * x)


def track_lanes(tracks: list[dict], fits: list[LaneFit], next_id: int, tp: TrackParams,
                motion: tuple[float, float] | None = None, fresh: int = 0) -> tuple[list[dict], int, list[dict]]:
    """One frame of the lane tracks' life. ``motion`` ``(dx, dyaw)`` carries the tracks into
    this frame's ego frame; they are associated with this frame's fits (greedy, nearest
    lateral offset at ``x_ref``) and smoothed. A track is born (gets an id, is reported)
    after ``min_hits`` measurements, or fewer in the first frames of a sequence (``fresh``
    frames came before this one), so a still image still has lanes; an unborn track dies
    after ``keep_unborn`` misses in a row; a born one is reported for ``keep`` misses and
    remembered, unreported, for ``remember``, so that a line lost behind a car or between
    worn dashes keeps its id when it is seen again. Reported lanes that come nearer than
    ``min_gap`` to another (or cross it) give way to the better supported one, which does
    not end the other track (it is reported again, with its id, when it wins); at most
    ``per_side`` each side of the ego, the nearest of them ``ego_left``/``ego_right``.
    Returns the tracks, the next free id and the tracks to report (plain dicts)."""
    if motion is not None and (motion[0] or motion[1]):
        tracks = [dict(t, **dict(zip(("coeffs", "x_start", "x_end"),
                                     _moved(t, *motion)))) for t in tracks]
    pairs = sorted((abs(_y_at(t["coeffs"], tp.x_ref) - _y_at(f.coeffs, tp.x_ref)), ti, fi)
                   for ti, t in enumerate(tracks) for fi, f in enumerate(fits)
                   if abs(_y_at(t["coeffs"], tp.x_ref) - _y_at(f.coeffs, tp.x_ref)) < tp.gate)
    t_used, f_used = set(), set()
    new_tracks: list[dict] = []
    for _, ti, fi in pairs:
        if ti in t_used or fi in f_used:
            continue
        t_used.add(ti)
        f_used.add(fi)
        t, f = tracks[ti], fits[fi]
        c = tp.alpha * np.asarray(f.coeffs) + (1 - tp.alpha) * np.asarray(t["coeffs"])
        new_tracks.append(track_from(f, t["id"], c, t["hits"] + 1, 0))
    new_tracks += [track_from(f, None, np.asarray(f.coeffs), 1, 0) for fi, f in enumerate(fits) if fi not in f_used]
    for ti, t in enumerate(tracks):
        lasts = max(tp.keep, tp.remember) if t["id"] is not None else tp.keep_unborn
        if ti not in t_used and t["misses"] + 1 <= lasts:
            new_tracks.append(dict(t, misses=t["misses"] + 1, confidence=t["confidence"] * 0.6))
    need = min(tp.min_hits, fresh + 1)
    for t in sorted(new_tracks, key=lambda t: -t["hits"]):
        if t["id"] is None and t["hits"] >= need:
            t["id"], next_id = next_id, next_id + 1
    born = _tidy([t for t in new_tracks if t["id"] is not None and t["misses"] <= tp.keep], tp)
    new_tracks.sort(key=lambda t: -_y_at(t["coeffs"], tp.x_ref))
    return new_tracks, next_id, sorted(born, key=lambda t: -_y_at(t["coeffs"], tp.x_ref))


def _moved(t: dict, dx: float, dyaw: float) -> tuple[list[float], float, float]:
    c, x0, x1 = move_lane(t["coeffs"], t["x_start"], t["x_end"], dx, dyaw)
    return [float(v) for v in c], x0, x1


def _tidy(tracks: list[dict], tp: TrackParams) -> list[dict]:
    """The born tracks that are reported: near pairs and crossings resolved for the better
    supported track (measured this frame, more hits, more confidence), at most
    ``per_side`` a side, ego sides marked."""
    def rank(t):
        return (t["misses"] == 0, t["hits"], t["confidence"])

    out = sorted(tracks, key=lambda t: -_y_at(t["coeffs"], tp.x_ref))
    changed = True
    while changed:
        changed = False
        for a, b in zip(out, out[1:]):
            lo, hi = max(a["x_start"], b["x_start"]), min(a["x_end"], b["x_end"])
            xs = np.linspace(lo, hi, 20) if hi > lo else np.array([tp.x_ref])
            gap = (np.asarray(a["coeffs"]) @ np.vstack((np.ones_like(xs), xs, xs * xs))
                   - np.asarray(b["coeffs"]) @ np.vstack((np.ones_like(xs), xs, xs * xs)))
            if gap.min() < tp.min_gap:  # a is left of b at x_ref: nearer than min_gap or crossing
                out.remove(min(a, b, key=rank))
                changed = True
                break
    left = [t for t in out if _y_at(t["coeffs"], tp.x_ref) > 0]
    right = [t for t in out if _y_at(t["coeffs"], tp.x_ref) <= 0]
    if tp.per_side > 0:
        left, right = left[-tp.per_side:], right[:tp.per_side]
    for t in left + right:
        t["side"] = "other"
    if left:
        left[-1]["side"] = "ego_left"
    if right:
        right[0]["side"] = "ego_right"
    return left + right


def end_at_vehicles(lanes: list[dict], vehicles: np.ndarray, min_length: float = 3.0) -> list[dict]:
    """Lanes (track dicts) ended before the first vehicle footprint they would run into:
    a lane line does not run under a car (the paint beyond it is hidden, and what was read
    there was the car). ``vehicles`` ``(N, 5)``: centre x, y, length, width, yaw (ego
    frame); the middle half of each footprint counts, so a car placed a little off its
    lane does not cut the lane beside it. A lane left shorter than ``min_length`` is not
    reported."""
    if not len(vehicles) or not lanes:
        return lanes
    out = []
    cs, sn = np.cos(vehicles[:, 4]), np.sin(vehicles[:, 4])
    for t in lanes:
        xs = np.arange(t["x_start"], t["x_end"] + 0.1, 0.2)
        ys = np.asarray(t["coeffs"]) @ np.vstack((np.ones_like(xs), xs, xs * xs))
        dx, dy = xs[:, None] - vehicles[None, :, 0], ys[:, None] - vehicles[None, :, 1]
        along, across = dx * cs + dy * sn, -dx * sn + dy * cs
        inside = ((np.abs(along) <= vehicles[:, 2] / 4) & (np.abs(across) <= vehicles[:, 3] / 4)).any(axis=1)
        if not inside.any():
            out.append(t)
            continue
        x_end = float(xs[np.argmax(inside)]) - 0.2
        if x_end - t["x_start"] >= min_length:
            out.append(dict(t, x_end=x_end))
    return out


def track_from(f: LaneFit, tid: int | None, coeffs: np.ndarray, hits: int, misses: int) -> dict:
    return {"id": None if tid is None else int(tid), "coeffs": [float(c) for c in coeffs], "x_start": float(f.x_start),
            "x_end": float(f.x_end), "color": f.color, "style": f.style, "side": f.side,
            "confidence": float(f.confidence), "hits": int(hits), "misses": int(misses)}
