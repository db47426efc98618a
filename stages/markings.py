"""Road-surface markings: stop lines, crosswalks and lane arrows, found in a bird's-eye view.

The image is warped onto the road plane (the measured one where the ego stage publishes
it), so paint has its metric size wherever it lies: a stop line is a bar across the road,
0.3-0.6 m deep and metres wide; a crosswalk is bars 0.5 m wide along the road with gaps of
the same (continental) or two such lines across the road 2-3 m apart (US); an arrow is a blob a few metres long and under two wide, whose shape is matched
against the arrows of :mod:`twin.marking_shapes`. Paint is what stands out brighter than the
road around it; the image inside vehicles' and people's boxes is not road and is left out.

Only paint on the road the lane lines found bound counts (a kerb, a verge or a parking
lot is not the road), and in a video only what is found in two frames, the track moved by
the ego's motion between them (paint stays where it is; clutter rarely does).

Convention: the view's rows run from ``far`` (top) to ``near`` m ahead, its columns from
``half_width`` m left to as far right, ``resolution`` m a cell; results in the ego frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from twin import marking_shapes as marks
from twin.errors import InputError
from twin.geometry import Camera
from twin.objects import greedy_pairs
from twin.stage import Context, Stage, StageConfig, option


@dataclass
class MarkingsConfig(StageConfig):
    near: float = option(4.0, gt=0)  # m ahead where the view starts
    far: float = option(30.0, gt=0)  # m ahead where it ends: farther, a stop line is under a pixel deep
    half_width: float = option(10.0, gt=0)  # m to each side
    resolution: float = option(0.05, gt=0)  # m per cell
    contrast: float = option(25.0, gt=0)  # grey levels paint lies above the road around it
    background: float = option(1.5, gt=0)  # m, side of the window the road's brightness is taken over
    bar_min: float = option(2.0, gt=0)  # m, the shortest run across the road that is a stop line ...
    bar_part: float = option(0.5, gt=0)  # ... or its parts this long, with hidden road between them
    bar_depth_min: float = option(0.15, gt=0)  # m, how deep a stop line may look ...
    bar_depth_max: float = option(1.2, gt=0)  # ... (the far ones smear along the road)
    stripes_min: int = option(3, 2)  # bars in a row that make a crosswalk ...
    stripe_regularity: float = option(0.2, gt=0)  # ... the spread of their pitch, of its mean, at most
    crosswalk_depth: float = option(1.0, gt=0)  # m along the road a crosswalk's bars must reach ...
    crosswalk_fill: float = option(0.5, 0, 1)  # ... showing in at least this share of its rows
    # m between the middles of a US crosswalk's two lines across the road (6-10 ft crosswalks;
    # a stop line 4 ft before one is nearer its first line than this)
    crosswalk_lines_min: float = option(1.8, gt=0)
    crosswalk_lines_max: float = option(4.0, gt=0)
    arrow_fit: float = option(0.5, 0, 1)  # the least overlap (IoU) of a blob with an arrow's shape ...
    arrow_shift: float = option(0.5, 0)  # ... slid this far along the road (m) from centred on it
    arrow_clearance: float = option(0.6, 0)  # m: an arrow's shaft lies this far from every lane line (in a lane's middle)
    # a marking is reported once found in ``confirm`` frames (paint stays where it is; what
    # is found once is mostly clutter), and carried, where the ego motion says where it went,
    # through ``keep`` frames it is missed in
    confirm: int = option(2, 1)
    keep: int = option(2, 0)
    max_speed: float = option(40.0, gt=0)  # m/s: without the ego's speed, how far a marking may come between frames


@dataclass
class MarkingTrack:
    id: int
    kind: str
    x: float  # anchor in the ego frame of the last frame, m
    y: float
    length: float
    width: float
    score: float
    votes: dict = field(default_factory=dict)  # arrow direction -> summed fit
    hits: int = 1
    misses: int = 0
    style: str = "none"  # a crosswalk's

    def row(self, carried_fade: float = 0.8) -> dict:
        arrow = max(self.votes, key=self.votes.get) if self.votes else "none"
        return {"track_id": self.id, "kind": self.kind, "arrow": arrow, "style": self.style, "x": self.x, "y": self.y,
                "length": self.length, "width": self.width, "score": round(self.score * carried_fade**self.misses, 3)}


@dataclass
class MarkingTracker:
    """Markings followed from frame to frame: paint stands still on the road, so each
    track moves by the ego's motion (where it is known) and pairs with the nearest finding
    of its kind; plain data."""

    tracks: list[MarkingTrack] = field(default_factory=list)
    next_id: int = 1
    t: float | None = None  # time of the last frame, s

    def update(self, found: list[dict], t: float, ego: dict | None, c: MarkingsConfig,
               seen=lambda x, y: True) -> list[dict]:
        """This frame's findings -> the markings to report (confirmed tracks, found, or
        carried where ``seen(x, y)`` holds for its anchor or far end: the camera sees that spot)."""
        dt = 0.0 if self.t is None else max(t - self.t, 0.0)
        self.t = t
        speed = (ego or {}).get("speed")
        known = speed is not None
        if known:  # a point at rest, seen from where the ego is now
            turn = ((ego or {}).get("yaw_rate") or 0.0) * dt
            cs, sn = math.cos(turn), math.sin(turn)
            for tr in self.tracks:
                x, y = tr.x - speed * dt, tr.y
                tr.x, tr.y = cs * x + sn * y, -sn * x + cs * y
        closeness = np.full((len(self.tracks), len(found)), -np.inf)  # minus the distance where the gates pass
        for i, tr in enumerate(self.tracks):
            for j, f in enumerate(found):
                if f["kind"] != tr.kind or f["style"] != tr.style:
                    continue
                dx, dy = f["x"] - tr.x, abs(f["y"] - tr.y)
                along = abs(dx) <= 1.0 + 0.05 * tr.x if known else -c.max_speed * dt - 1.0 <= dx <= 1.0
                if along and dy <= (0.7 if tr.kind == "arrow" else max(tr.width / 2, 0.7)):
                    closeness[i, j] = -(dy + (abs(dx) if known else 0.1 * abs(dx)))
        used_t, used_f = set(), set()
        for i, j in greedy_pairs(closeness, -np.inf):
            used_t.add(i)
            used_f.add(j)
            tr, f = self.tracks[i], found[j]
            tr.x, tr.y, tr.length, tr.width, tr.score = f["x"], f["y"], f["length"], f["width"], f["score"]
            if f["arrow"] != "none":
                tr.votes[f["arrow"]] = tr.votes.get(f["arrow"], 0.0) + f["score"]
            tr.hits, tr.misses = tr.hits + 1, 0
        for i, tr in enumerate(self.tracks):
            if i not in used_t:
                tr.misses += 1
        # a missed one lives on only where the ego motion says where it went, and still ahead
        self.tracks = [tr for i, tr in enumerate(self.tracks)
                       if i in used_t or (known and tr.misses <= c.keep and tr.x >= c.near
                                              and (seen(tr.x, tr.y) or seen(tr.x + tr.length / 2, tr.y)))]
        for j, f in enumerate(found):
            if j not in used_f:
                votes = {f["arrow"]: f["score"]} if f["arrow"] != "none" else {}
                self.tracks.append(MarkingTrack(self.next_id, f["kind"], f["x"], f["y"], f["length"], f["width"],
                                                f["score"], votes, style=f["style"]))
                self.next_id += 1
        self._tidy()
        return [tr.row() for tr in self.tracks if tr.hits >= c.confirm]

    def _tidy(self, gap: float = 0.5) -> None:
        """One track per marking across the road: parts of a stop line or crosswalk that
        were found apart (a vehicle on it) and now line up are one, the older id kept; and
        a bar lying on a line of a US crosswalk found as a pair is that line, no stop line."""
        def across(a: MarkingTrack, b: MarkingTrack) -> bool:  # side by side, or a car's width apart
            return abs(a.y - b.y) <= (a.width + b.width) / 2 + 2.5

        keep: list[MarkingTrack] = []
        for tr in sorted(self.tracks, key=lambda t: t.id):
            same = next((k for k in keep if tr.kind != "arrow" and k.kind == tr.kind and k.style == tr.style
                         and abs(k.x - tr.x) <= gap and across(k, tr)), None)
            if same is None:
                keep.append(tr)
                continue
            lo, hi = min(same.y - same.width / 2, tr.y - tr.width / 2), max(same.y + same.width / 2, tr.y + tr.width / 2)
            same.y, same.width = (lo + hi) / 2, hi - lo
            same.hits, same.misses, same.score = max(same.hits, tr.hits), min(same.misses, tr.misses), max(same.score, tr.score)
        walks = [t for t in keep if t.kind == "crosswalk" and t.style == "lines"]
        self.tracks = [t for t in keep if not (t.kind == "stop_line" and any(
            min(abs(t.x - w.x - d) for d in (-marks.LINE_PITCH / 2, marks.LINE_PITCH / 2)) <= gap and across(t, w)
            for w in walks))]


class Markings(Stage):
    """Road-surface markings (stop lines, crosswalks, lane arrows) from a bird's-eye view of the road."""

    name = "markings"
    Config = MarkingsConfig
    uses = ("ground", "objects.box", "lanes", "ego")
    provides = ("markings",)
    stateful = True
    state_types = (MarkingTrack, MarkingTracker)

    def __init__(self, config: MarkingsConfig | None = None) -> None:
        super().__init__(config)
        c = self.config
        if c.near >= c.far:
            raise InputError(f"markings: the view must start nearer than it ends (near {c.near:g} m, far {c.far:g} m)")
        for name in ("bar_depth", "crosswalk_lines"):
            lo, hi = getattr(c, f"{name}_min"), getattr(c, f"{name}_max")
            if lo > hi:
                raise InputError(f"markings: {name}_min {lo:g} is above {name}_max {hi:g}")
        self.templates = {a: marks.raster(marks.arrow_shape(a), c.resolution) for a in marks.ARROWS}
        self._maps: tuple[bytes, tuple] | None = None  # a distorted camera's view tables, while it holds still
        self.tracker = MarkingTracker()

    def process(self, ctx: Context) -> dict:
        c = self.config
        ground = ctx.product("ground")
        cam = ground.camera if ground is not None else ctx.calib.camera
        gray = cv2.cvtColor(ctx.frame.image, cv2.COLOR_BGR2GRAY) if ctx.frame.image.ndim == 3 else ctx.frame.image
        boxes = ctx.objects.xyxy if len(ctx.objects) else np.zeros((0, 4))
        view, valid = bird_view(gray, cam, boxes, c, self._view_maps(cam))
        paint = paint_mask(view, valid, c)
        found = find_markings(paint, c, self.templates, view, valid)
        lanes = ctx.get("lanes") or []
        heading = road_heading(lanes)
        found = [m for m in found if on_road(lanes, m["x"], m["y"])
                 and (m["kind"] != "arrow" or off_lines(lanes, m["x"], m["y"], c.arrow_clearance))]
        if ctx.frame.still:  # nothing to follow it from: what is found is what is reported
            shown = [m | {"track_id": None} for m in found]
        else:
            shown = self.tracker.update(found, ctx.frame.timestamp, ctx.get("ego"), c, in_view(cam, gray.shape))
        rows = []
        for m in shown:
            row = {k: v for k, v in m.items() if k not in ("x", "y")}
            rows.append(row | {"position": [round(m["x"], 3), round(m["y"], 3), 0.0],
                               "heading": round(heading(m["x"]), 4)})
        ctx.debug("markings", lambda: draw_view(view, paint, found, c))
        return {"markings": rows}

    def state_dict(self) -> dict:
        return {"tracker": self.tracker}

    def load_state(self, state: dict | None) -> None:
        self.tracker = state["tracker"] if state else MarkingTracker()

    def cut(self) -> None:
        self.tracker = MarkingTracker(next_id=self.tracker.next_id)

    def _view_maps(self, cam: Camera) -> tuple[np.ndarray, np.ndarray] | None:
        """The remap tables of a distorted camera (None for an undistorted one), made again
        only when the camera moves (a calibrated plane holds still; a measured one does not)."""
        if not cam.intrinsics.distorted:
            return None
        key = np.concatenate((cam.R.ravel(), cam.t, cam.intrinsics.K.ravel(), cam.intrinsics.dist)).tobytes()
        if self._maps is None or self._maps[0] != key:
            c = self.config
            self._maps = key, distorted_maps(cam, int(round((c.far - c.near) / c.resolution)),
                                             int(round(2 * c.half_width / c.resolution)), c)
        return self._maps[1]


def bird_view(gray: np.ndarray, cam: Camera, boxes: np.ndarray, c: MarkingsConfig,
              maps: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The road ahead seen from above (float32 grey) and where it shows road: inside the
    image, below the horizon, outside every object's box. A distorted camera's image is
    sampled through ``maps`` (:func:`distorted_maps`, made here if not given)."""
    rows = int(round((c.far - c.near) / c.resolution))
    cols = int(round(2 * c.half_width / c.resolution))
    road = np.full(gray.shape[:2], 255, np.uint8)
    for x1, y1, x2, y2 in np.round(boxes).astype(int):
        road[max(y1, 0):max(y2 + 1, 0), max(x1, 0):max(x2 + 1, 0)] = 0
    if cam.intrinsics.distorted:
        mx, my = maps if maps is not None else distorted_maps(cam, rows, cols, c)
        view = cv2.remap(gray, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        valid = cv2.remap(road, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
        return view.astype(np.float32), valid
    # view cell (col j, row i) -> ego ground point: x = far - i·res, y = half_width - j·res
    A = np.array([[0.0, -c.resolution, c.far], [-c.resolution, 0.0, c.half_width], [0.0, 0.0, 1.0]])
    M = cam.ground_homography() @ A
    view = cv2.warpPerspective(gray, M, (cols, rows), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(np.float32)
    valid = cv2.warpPerspective(road, M, (cols, rows), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
    return view, valid


def distorted_maps(cam: Camera, rows: int, cols: int, c: MarkingsConfig, step: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap tables from the view to the camera's distorted pixels: projected on a grid
    of every ``step``-th cell and interpolated between (the lens bends smoothly), which
    costs a fraction of projecting every cell of a plane that moves each frame."""
    i = np.arange(0, rows + step, step, dtype=np.float64)
    j = np.arange(0, cols + step, step, dtype=np.float64)
    jj, ii = np.meshgrid(j, i)
    xy = np.column_stack(((c.far - ii * c.resolution).ravel(), (c.half_width - jj * c.resolution).ravel()))
    uv, ok = cam.project_ego(np.column_stack((xy, np.zeros(len(xy)))))
    uv = np.where(ok[:, None], uv, -1e4).reshape(len(i), len(j), 2).astype(np.float32)
    # every cell's place among the projected ones (grid corners aligned, unlike cv2.resize's)
    fj, fi = np.meshgrid(np.arange(cols, dtype=np.float32) / step, np.arange(rows, dtype=np.float32) / step)
    big = cv2.remap(uv, fj, fi, cv2.INTER_LINEAR)
    return big[..., 0].copy(), big[..., 1].copy()


def paint_mask(view: np.ndarray, valid: np.ndarray, c: MarkingsConfig) -> np.ndarray:
    """Cells brighter than the road around them by ``contrast`` (the road's brightness is
    the mean over a ``background`` m window of the valid cells, so a mask edge does not
    darken it)."""
    k = max(int(round(c.background / c.resolution)) | 1, 3)
    w = valid.astype(np.float32)
    mean = cv2.blur(view * w, (k, k)) / np.maximum(cv2.blur(w, (k, k)), 1e-3)
    return valid & (view - mean > c.contrast)


def runs(mask: np.ndarray) -> np.ndarray:
    """Every True run of a 2D mask's rows: ``(K, 3)`` of row, first column, end column
    (exclusive), in row-major order."""
    d = np.diff(np.pad(mask, ((0, 0), (1, 1))).astype(np.int8), axis=1)
    i, a = np.nonzero(d == 1)
    _, b = np.nonzero(d == -1)  # the same rows, in the same order
    return np.column_stack((i, a, b))


def _groups(rows: list[tuple[int, float, float]], gap: int) -> list[list[tuple[int, float, float]]]:
    """Rows ``(i, lo, hi)`` grouped where they follow each other within ``gap`` rows and overlap across."""
    out: list[list] = []
    for r in sorted(rows):
        for g in out:
            i, lo, hi = g[-1]
            if r[0] - i <= gap and r[1] < hi and r[2] > lo:
                g.append(r)
                break
        else:
            out.append([r])
    return out


def find_markings(paint: np.ndarray, c: MarkingsConfig, templates: dict, view: np.ndarray | None = None,
                  valid: np.ndarray | None = None) -> list[dict]:
    """Stop lines, crosswalks and arrows in a paint mask of the bird's-eye view; each a
    row of the scene's ``markings`` with its anchor as ``x``, ``y`` (ego frame, m). With
    the ``view`` and where it is ``valid``, a stop line must be brighter than the road
    on both sides of it along the road by half the paint contrast."""
    res = c.resolution
    stripe_lo, stripe_hi = 0.3 / res, 0.8 / res  # a crosswalk's bar, and its gap, in cells
    r = runs(paint)
    width = r[:, 2] - r[:, 1]
    bars = [tuple(int(v) for v in x) for x in r[width >= c.bar_min / res]]
    if valid is not None:  # a bar parted by what stands on it: its parts across hidden road add up
        bars += _parted_bars(r[(width >= c.bar_part / res) & (width < c.bar_min / res)], valid, c)
    # a crosswalk's row: bars of a bar's width in a row, with gaps of a bar's width between them
    bar = (width >= stripe_lo) & (width <= stripe_hi)
    gap = np.r_[r[1:, 1] - r[:-1, 2], -1]
    pair = bar & np.r_[bar[1:], False] & np.r_[r[1:, 0] == r[:-1, 0], False] & \
        (gap >= stripe_lo * 0.6) & (gap <= stripe_hi * 1.4)
    stripes = []
    for a, b in _stretches(pair):  # runs a..b of paired bars: b - a + 2 bars
        period = np.diff(r[a:b + 2, 1])
        # painted at one pitch: a guard rail's or a kerb's streaks are no crosswalk
        if b - a + 1 >= c.stripes_min - 1 and period.std() <= c.stripe_regularity * period.mean():
            stripes.append((int(r[a, 0]), int(r[a, 1]), int(r[b + 1, 2])))
    out = []
    taken = np.zeros(paint.shape[0], bool)
    # each found: rows i0..i1, columns lo..hi (exclusive) and a score; the score of a
    # crosswalk is the share of its rows that show the bars, of a stop line how far it
    # stands out of the road beside it (twice the paint contrast is sure)
    walks: list[list[float]] = []
    for g in _groups(stripes, gap=int(0.5 / res)):
        i0, i1 = g[0][0], g[-1][0]
        fill = len(g) / (i1 - i0 + 1)
        if (i1 - i0 + 1) * res >= c.crosswalk_depth and fill >= c.crosswalk_fill:
            _join(walks, [i0, i1, np.median([r[1] for r in g]), np.median([r[2] for r in g]), fill])
    for i0, i1, lo, hi, score in walks:
        out.append(_row("crosswalk", (i0 + i1) / 2, (lo + hi - 1) / 2, (i1 - i0 + 1) * res, (hi - lo) * res, c,
                        style="bars", score=score))
        taken[int(i0):int(i1) + 1] = True
    lines: list[list[float]] = []
    for g in _groups([b for b in bars if not taken[b[0]]], gap=2):
        i0, i1 = g[0][0], g[-1][0]
        lo, hi = min(r[1] for r in g), max(r[2] for r in g)
        if not c.bar_depth_min <= (i1 - i0 + 1) * res <= c.bar_depth_max:
            continue
        lift = 2 * c.contrast if view is None else _bar_contrast(view, valid, i0, i1, lo, hi, c)
        if lift >= c.contrast / 2:
            _join(lines, [i0, i1, lo, hi, min(lift / (2 * c.contrast), 1.0)])
    pairs = _line_pairs(lines, c)
    for a, b in pairs:  # two lines across the road: a US crosswalk between them
        near, far = lines[a], lines[b]
        i0, i1, lo, hi = far[0], near[1], max(near[2], far[2]), min(near[3], far[3])
        out.append(_row("crosswalk", (i0 + i1) / 2, (lo + hi - 1) / 2, (i1 - i0 + 1) * res, (hi - lo) * res, c,
                        style="lines", score=min(near[4], far[4])))
        taken[int(i0):int(i1) + 1] = True
    paired = {k for pair in pairs for k in pair}
    for k, (i0, i1, lo, hi, score) in enumerate(lines):
        if k in paired:
            continue
        out.append(_row("stop_line", (i0 + i1) / 2, (lo + hi - 1) / 2, (i1 - i0 + 1) * res, (hi - lo) * res, c,
                        score=score))
        taken[int(i0):int(i1) + 1] = True
    out += find_arrows(paint & ~taken[:, None], c, templates)
    return out


def _parted_bars(parts: np.ndarray, valid: np.ndarray, c: MarkingsConfig) -> list[tuple[int, int, int]]:
    """Rows ``(i, lo, hi)`` where runs ``(K, 3)`` at least ``bar_part`` long, next to
    each other in a row with only hidden road (mostly not ``valid``: a car's box) between
    them, paint ``bar_min`` together: a stop line parted by the cars waiting at it."""
    out = []
    for i in np.unique(parts[:, 0]):
        row = parts[parts[:, 0] == i]
        if len(row) < 2:
            continue
        lo, hi, painted = row[0, 1], row[0, 2], row[0, 2] - row[0, 1]
        for a, b in row[1:, 1:]:
            if np.mean(~valid[i, hi:a]) >= 0.7:
                hi, painted = b, painted + b - a
            else:
                if painted >= c.bar_min / c.resolution:
                    out.append((int(i), int(lo), int(hi)))
                lo, hi, painted = a, b, b - a
        if painted >= c.bar_min / c.resolution:
            out.append((int(i), int(lo), int(hi)))
    return out


def _line_pairs(lines: list[list], c: MarkingsConfig) -> list[tuple[int, int]]:
    """Pairs (nearer, farther) of bars across the road ``crosswalk_lines_min`` to ``_max``
    m apart (middle to middle) that overlap across it by half the shorter one: a US crosswalk's two lines.
    The closest pairs first, each bar in one pair at most (a stop line 1.2 m before a
    crosswalk is nearer its first line than the crosswalk is wide)."""
    res = c.resolution
    mid = [(ln[0] + ln[1]) / 2 for ln in lines]
    cand = []
    for a, near in enumerate(lines):
        for b, far in enumerate(lines):
            gap = (mid[a] - mid[b]) * res  # rows fall as the road goes on
            overlap = min(near[3], far[3]) - max(near[2], far[2])
            if c.crosswalk_lines_min <= gap <= c.crosswalk_lines_max and \
                    overlap >= 0.5 * min(near[3] - near[2], far[3] - far[2]):
                cand.append((gap, a, b))
    used: set[int] = set()
    out = []
    for _, a, b in sorted(cand):
        if a not in used and b not in used:
            used |= {a, b}
            out.append((a, b))
    return out


def _join(found: list[list], item: list, gap: int = 6) -> None:
    """Add ``[i0, i1, lo, hi, score]`` to ``found``, or widen the one whose rows it shares,
    or nearly (``gap`` rows): the same marking across the road, parted by a vehicle
    standing on it (the surer score)."""
    same = next((f for f in found if item[0] <= f[1] + gap and item[1] >= f[0] - gap), None)
    if same is None:
        found.append(item)
    else:
        same[:] = [min(same[0], item[0]), max(same[1], item[1]), min(same[2], item[2]), max(same[3], item[3]),
                   max(same[4], item[4])]


def _bar_contrast(view: np.ndarray, valid: np.ndarray, i0: int, i1: int, lo: int, hi: int,
                  c: MarkingsConfig, side: float = 0.5) -> float:
    """How much brighter (grey levels) rows ``i0..i1`` over columns ``lo..hi`` are than
    the valid road ``side`` m before and after them, the smaller of the two (0 where
    either shows no road): paint stands out of both, the bright edge of a surface beside
    a dark one (a sidewalk along a car's body) of one only."""
    k = max(int(round(side / c.resolution)), 1)
    bar = view[i0:i1 + 1, lo:hi][valid[i0:i1 + 1, lo:hi]]
    lift = np.inf
    for a, b in ((max(i0 - k, 0), i0), (i1 + 1, min(i1 + 1 + k, view.shape[0]))):
        road = view[a:b, lo:hi][valid[a:b, lo:hi]]
        if not len(road) or not len(bar):
            return 0.0
        lift = min(lift, float(bar.mean() - road.mean()))
    return lift


def _stretches(ok: np.ndarray) -> np.ndarray:
    """First and last index ``(K, 2)`` of each stretch of consecutive True values."""
    r = runs(ok[None, :])
    return np.column_stack((r[:, 1], r[:, 2] - 1))


def _row(kind: str, i: float, j: float, length: float, width: float, c: MarkingsConfig, arrow: str = "none",
         score: float = 1.0, style: str = "none") -> dict:
    return {"kind": kind, "arrow": arrow, "style": style, "x": float(c.far - i * c.resolution),
            "y": float(c.half_width - j * c.resolution), "length": round(max(length, c.resolution), 3), "width": round(max(width, c.resolution), 3),
            "score": round(float(score), 3)}


def find_arrows(paint: np.ndarray, c: MarkingsConfig, templates: dict) -> list[dict]:
    """Blobs of an arrow's size, each called the arrow whose shape it overlaps most."""
    res = c.resolution
    n, labels, stats, _ = cv2.connectedComponentsWithStats(paint.astype(np.uint8), connectivity=8)
    out = []
    for k in range(1, n):
        x0, y0, w, h, area = stats[k]
        if not (2.0 <= h * res <= 7.0 and 0.55 <= w * res <= 2.0):  # an arrow head is 0.8 m wide
            continue
        blob = labels[y0:y0 + h, x0:x0 + w] == k
        across = np.count_nonzero(blob, axis=1)
        if across.max() < 2 * np.median(across):
            continue  # no head: a bar of constant width (a crosswalk's, seen far off)
        best, fit = None, 0.0
        for name, (mask, u0, v0) in templates.items():
            score, top, left = _best_fit(blob, mask[::-1, ::-1] > 0.5, c.arrow_shift / res)
            if score > fit:
                # the shape's anchor (u = 0, v = 0): its mask's rows rise with u from u0, the view's fall
                best = name, y0 + top + mask.shape[0] - 0.5 + u0 / res, x0 + left + mask.shape[1] - 0.5 + v0 / res
                fit = score
        if best is None or fit < c.arrow_fit:
            continue
        name, i_anchor, j_anchor = best
        out.append(_row("arrow", i_anchor, j_anchor, h * res, w * res, c, arrow=name, score=fit))
    return out


def _best_fit(blob: np.ndarray, shape: np.ndarray, shift: float) -> tuple[float, int, int]:
    """The best IoU of a blob and a shape (both as the view lays them) slid up to
    ``shift`` cells along the road and a fifth of that across from centred on each other
    (a blob cut by an occluder, or smeared far off, is off centre), and where the shape's
    top-left corner then lies in the blob's cells."""
    sa, sb = int(round(shift)), int(round(shift / 5))
    th, tw = shape.shape
    pad_i, pad_j = th + sa, tw + sb
    canvas = np.pad(blob.astype(np.float32), ((pad_i, pad_i), (pad_j, pad_j)))
    inter = cv2.matchTemplate(canvas, shape.astype(np.float32), cv2.TM_CCORR)  # overlap at each top-left
    ci, cj = pad_i + (blob.shape[0] - th) // 2, pad_j + (blob.shape[1] - tw) // 2  # centred on each other
    win = inter[ci - sa:ci + sa + 1, cj - sb:cj + sb + 1]
    iou = win / (np.count_nonzero(blob) + np.count_nonzero(shape) - win)
    a, b = np.unravel_index(int(np.argmax(iou)), iou.shape)
    return float(iou[a, b]), int(ci - sa + a - pad_i), int(cj - sb + b - pad_j)


def in_view(cam: Camera, shape: tuple[int, ...]):
    """``(x, y) -> bool``: whether the camera images that point of the road."""
    h, w = shape[:2]

    def seen(x: float, y: float) -> bool:
        uv, front = cam.project_ego(np.array([[x, y, 0.0]]))
        return bool(front[0] and 0 <= uv[0, 0] < w and 0 <= uv[0, 1] < h)

    return seen


def on_road(lanes: list[dict], x: float, y: float, margin: float = 0.75, lane_width: float = 3.5) -> bool:
    """Whether ``(x, y)`` lies on the road the lane lines found bound: between the
    outermost ones (within ``margin`` m), or in the lane beyond an outermost line that is
    dashed (a dashed line parts two lanes; the lane stage may not report the next line).
    Paint beyond is a kerb's, a verge's or a parking lot's. True with under two lines."""
    lines = [(cf[0] + cf[1] * x + cf[2] * x * x, ln.get("style")) for ln in lanes if (cf := ln.get("coeffs"))]
    if len(lines) < 2:
        return True
    (lo, lo_style), (hi, hi_style) = min(lines), max(lines)
    lo -= margin + (lane_width if lo_style == "dashed" else 0.0)
    hi += margin + (lane_width if hi_style == "dashed" else 0.0)
    return lo <= y <= hi


def off_lines(lanes: list[dict], x: float, y: float, clearance: float) -> bool:
    """Whether ``(x, y)`` lies at least ``clearance`` m from every lane line found: an
    arrow is painted in the middle of its lane; a blob on a line is the line's own paint
    with a patch of bright road beside it."""
    return all(abs(cf[0] + cf[1] * x + cf[2] * x * x - y) >= clearance for cf in (ln.get("coeffs") for ln in lanes) if cf)


def road_heading(lanes: list[dict]):
    """The road's heading (rad) at ``x`` m ahead from the ego lane's lines' polynomials
    (``y = c0 + c1·x + c2·x²``); 0 (along the ego) without them."""
    coeffs = [ln["coeffs"] for ln in lanes if ln.get("coeffs") and ln.get("side") in ("ego_left", "ego_right")]
    if not coeffs:
        return lambda x: 0.0
    c1, c2 = np.mean([cf[1] for cf in coeffs]), np.mean([cf[2] for cf in coeffs])
    return lambda x: float(math.atan(c1 + 2 * c2 * x))


def draw_view(view: np.ndarray, paint: np.ndarray, found: list[dict], c: MarkingsConfig) -> np.ndarray:
    """The bird's-eye view with its paint in green and what was found outlined."""
    img = cv2.cvtColor(np.clip(view, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)
    img[paint] = (0.5 * img[paint] + (0, 127, 0)).astype(np.uint8)
    for m in found:
        i = (c.far - m["x"]) / c.resolution
        j = (c.half_width - m["y"]) / c.resolution
        hl, hw = m["length"] / c.resolution / 2, m["width"] / c.resolution / 2
        cv2.rectangle(img, (int(j - hw), int(i - hl)), (int(j + hw), int(i + hl)), (0, 0, 255), 1)
        cv2.putText(img, m["arrow"] if m["kind"] == "arrow" else m["kind"], (int(j - hw), int(i - hl) - 2),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 255), 1)
    return img
