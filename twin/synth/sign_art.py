"""Traffic-sign artwork drawn in code: the plates the sign classifier is trained on
(``assets/models/train_signs.py``) and the synthetic world can paint.

European signs follow the Vienna convention as Germany draws them (red ring with the
limit, end-of-limit disc with grey stripes, red-bordered triangles, the yield triangle
point down, the no-entry disc, the blue mandatory disc, the yellow priority diamond, the
octagonal stop sign); US signs are the white "SPEED LIMIT" plate and the yellow warning
diamond ("BUMP", "HUMP" or a symbol).

Convention: :func:`draw` returns a square BGR ``uint8`` plate ``(S, S, 3)`` and its alpha
``(S, S)`` float32 in 0..1 (0 outside the sign's outline); the sign's outline touches the
square's border on its widest axis. Colours are BGR, as OpenCV draws.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

RED = (40, 30, 200)
WHITE = (235, 235, 235)
BLACK = (25, 25, 25)
BLUE = (160, 80, 20)
YELLOW = (20, 190, 240)
GREY = (130, 130, 130)

#: the signs the classifier tells apart: name -> (scene kind, value, unit). "background"
#: is what a proposal is when it is no sign at all.
SIGN_CLASSES: dict[str, tuple[str, int | None, str]] = {
    "background": ("none", None, "unknown"),
    **{f"limit_{v}": ("speed_limit", v, "km/h") for v in (20, 30, 40, 50, 60, 70, 80, 90, 100, 110, 120, 130)},
    "end_limit": ("end_of_limit", None, "unknown"),
    "stop": ("stop", None, "unknown"),
    "yield": ("yield", None, "unknown"),
    "no_entry": ("no_entry", None, "unknown"),
    "warning": ("warning", None, "unknown"),
    "bump": ("speed_bump", None, "unknown"),
    "prohibitory": ("other", None, "unknown"),
    "mandatory": ("other", None, "unknown"),
    "priority": ("other", None, "unknown"),
    **{f"us_limit_{v}": ("speed_limit", v, "mph") for v in (15, 20, 25, 30, 35, 40, 45, 50, 55, 60, 65, 70, 75)},
    "us_plate": ("other", None, "unknown"),
    "us_warning": ("warning", None, "unknown"),
    "us_bump": ("speed_bump", None, "unknown"),
}


def sign_text(kind: str, value: float | None, unit: str) -> str:
    """The words and figures a sign of this kind shows, as the scene's ``text``."""
    if kind == "stop":
        return "STOP"
    if kind == "speed_limit" and value is not None:
        return f"SPEED LIMIT {value:.0f}" if unit == "mph" else f"{value:.0f}"
    return ""


#: the words of US regulatory plates that are not limits (what the "us_plate" class shows)
US_WORDS = (("LEFT LANE", "MUST", "TURN LEFT"), ("ONE", "WAY"), ("NO TURN", "ON RED"), ("KEEP", "RIGHT"),
            ("DO NOT", "ENTER"), ("NO", "PARKING"), ("TO", "1A"), ("RIGHT LANE", "MUST", "TURN RIGHT"),
            ("BEGIN", "ONE WAY"), ("NO", "U TURN"), ("STOP", "HERE", "ON RED"), ("ROUTE", "9"))


@dataclass(frozen=True)
class Style:
    """How one plate is drawn: its font and the wear of its colours."""

    font: str | int = cv2.FONT_HERSHEY_SIMPLEX  # a TrueType file (drawn with Pillow) or a Hershey font id
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)  # BGR gains: faded or yellowed paint
    stroke: float = 1.0  # relative thickness of rings and borders
    rim: float = 0.0  # white rim outside the coloured edge of European signs, share of the radius


# ----------------------------------------------------------------------------- text


@lru_cache(maxsize=16)
def _ttf(path: str, px: int):
    from PIL import ImageFont  # only for TrueType faces (training); Hershey needs nothing

    return ImageFont.truetype(path, px)


def text(img: np.ndarray, s: str, center: tuple[float, float], max_w: float, max_h: float,
         colour: tuple[int, int, int], font: str | int = cv2.FONT_HERSHEY_SIMPLEX, weight: float = 0.14) -> None:
    """Draw ``s`` as large as fits ``max_w`` x ``max_h`` px, centred on ``center``, in place."""
    if isinstance(font, str):
        from PIL import Image, ImageDraw

        probe = _ttf(font, 100)
        x0, y0, x1, y1 = probe.getbbox(s)
        px = max(4, int(100 * min(max_w / max(x1 - x0, 1), max_h / max(y1 - y0, 1))))
        f = _ttf(font, px)
        x0, y0, x1, y1 = f.getbbox(s)
        mask = Image.new("L", (img.shape[1], img.shape[0]), 0)
        ImageDraw.Draw(mask).text((center[0] - (x0 + x1) / 2, center[1] - (y0 + y1) / 2), s, fill=255, font=f)
        a = np.asarray(mask, np.float32)[..., None] / 255.0
        img[:] = (img * (1 - a) + np.array(colour, np.float32) * a).astype(np.uint8)
        return
    (tw, th), _ = cv2.getTextSize(s, font, 1.0, 1)
    scale = min(max_w / tw, max_h / th)
    thick = max(1, round(weight * th * scale))
    (tw, th), _ = cv2.getTextSize(s, font, scale, thick)
    cv2.putText(img, s, (round(center[0] - tw / 2), round(center[1] + th / 2)), font, scale, colour, thick,
                cv2.LINE_AA)


# ----------------------------------------------------------------------------- outlines


def _poly(n: int, c: float, r: float, start: float) -> np.ndarray:
    a = start + np.arange(n) * 2 * math.pi / n
    return np.column_stack((c + r * np.cos(a), c + r * np.sin(a)))


def _fill(img: np.ndarray, pts: np.ndarray, colour) -> None:
    cv2.fillPoly(img, [np.round(pts * 16).astype(np.int32)], colour, cv2.LINE_AA, shift=4)


def _triangle(c: float, r: float, down: bool) -> np.ndarray:
    """Equilateral triangle of circumradius r whose bbox is centred on c."""
    pts = _poly(3, 0.0, r, math.pi / 2 if down else -math.pi / 2)
    pts[:, 1] -= (pts[:, 1].max() + pts[:, 1].min()) / 2
    return pts + c


def outline(kind: str, S: int) -> np.ndarray:
    """Polygon (N, 2) of the plate's outer edge, px, in an S x S square."""
    c, h = (S - 1) / 2, S / 2 - 0.5
    if kind == "stop":
        return _poly(8, c, h / math.cos(math.pi / 8), math.pi / 8)
    if kind in ("warning", "bump", "yield"):
        return _triangle(c, h / math.cos(math.pi / 6), kind == "yield")
    if kind in ("priority", "us_warning", "us_bump"):
        return _poly(4, c, h, 0.0)
    if kind.startswith("us_limit") or kind == "us_plate":
        w = 0.8 * h
        return np.array([[c - w, c - h], [c + w, c - h], [c + w, c + h], [c - w, c + h]])
    return _poly(64, c, h, 0.0)


# ----------------------------------------------------------------------------- pictograms


def _pictogram(img: np.ndarray, c: float, r: float, rng: np.random.Generator, colour=BLACK) -> None:
    """A random black symbol of radius ~r at (c, c): what warning and prohibitory signs carry
    that is neither digits nor a bump (exclamation mark, bends, figures, vehicles, lights)."""
    t = max(1, round(r * 0.18))
    pick = int(rng.integers(7))
    if pick == 0:  # exclamation mark
        cv2.line(img, (round(c), round(c - 0.8 * r)), (round(c), round(c + 0.3 * r)), colour, t * 2, cv2.LINE_AA)
        cv2.circle(img, (round(c), round(c + 0.7 * r)), max(1, t), colour, -1, cv2.LINE_AA)
    elif pick == 1:  # bend arrow
        s = 1 if rng.random() < 0.5 else -1
        pts = np.array([[c - 0.2 * r * s, c + 0.8 * r], [c - 0.2 * r * s, c], [c + 0.3 * r * s, c - 0.4 * r],
                        [c + 0.3 * r * s, c - 0.8 * r]])
        cv2.polylines(img, [np.round(pts).astype(np.int32)], False, colour, t * 2, cv2.LINE_AA)
    elif pick == 2:  # walking figure
        cv2.circle(img, (round(c), round(c - 0.65 * r)), max(1, round(0.18 * r)), colour, -1, cv2.LINE_AA)
        for a, b in (((0, -0.45), (0, 0.25)), ((0, 0.25), (-0.35, 0.85)), ((0, 0.25), (0.35, 0.85)),
                     ((0, -0.3), (-0.4, 0.1)), ((0, -0.3), (0.4, 0.0))):
            cv2.line(img, (round(c + a[0] * r), round(c + a[1] * r)), (round(c + b[0] * r), round(c + b[1] * r)),
                     colour, t + 1, cv2.LINE_AA)
    elif pick == 3:  # car or truck side view
        w = r * (0.9 if rng.random() < 0.5 else 1.1)
        cv2.rectangle(img, (round(c - w), round(c - 0.1 * r)), (round(c + w), round(c + 0.4 * r)), colour, -1)
        cv2.rectangle(img, (round(c - 0.5 * w), round(c - 0.5 * r)), (round(c + 0.4 * w), round(c)), colour, -1)
        for x in (-0.6, 0.6):
            cv2.circle(img, (round(c + x * w), round(c + 0.45 * r)), max(1, round(0.2 * r)), colour, -1, cv2.LINE_AA)
    elif pick == 4:  # three lamps of a signal
        for k, col in enumerate(((40, 30, 200), (20, 190, 240), (60, 160, 40))):
            cv2.circle(img, (round(c), round(c + (k - 1) * 0.55 * r)), max(1, round(0.22 * r)), col, -1, cv2.LINE_AA)
    elif pick == 5:  # zigzag / slippery tracks
        xs = np.linspace(c - 0.7 * r, c + 0.7 * r, 5)
        ys = c + np.array([0.5, -0.4, 0.5, -0.4, 0.5]) * r * rng.uniform(0.5, 1.0)
        cv2.polylines(img, [np.round(np.column_stack((xs, ys))).astype(np.int32)], False, colour, t * 2,
                      cv2.LINE_AA)
    else:  # animal / blob
        cv2.ellipse(img, (round(c), round(c)), (round(0.6 * r), round(0.3 * r)), float(rng.uniform(-30, 30)), 0,
                    360, colour, -1, cv2.LINE_AA)
        cv2.line(img, (round(c + 0.5 * r), round(c)), (round(c + 0.8 * r), round(c - 0.6 * r)), colour, t + 1,
                 cv2.LINE_AA)


def _bump(img: np.ndarray, c: float, r: float, two: bool, colour=BLACK) -> None:
    """Road profile with one (hump) or two (uneven road) bumps."""
    xs = np.linspace(-1, 1, 40)
    bumps = (np.exp(-((xs + 0.4) / 0.22) ** 2) + np.exp(-((xs - 0.4) / 0.22) ** 2)) if two else \
        np.exp(-(xs / 0.35) ** 2)
    ys = c + 0.45 * r - 0.7 * r * bumps
    pts = np.column_stack((c + 0.85 * r * xs, ys))
    base = np.array([[c + 0.85 * r, c + 0.6 * r], [c - 0.85 * r, c + 0.6 * r]])
    _fill(img, np.vstack((pts, base)), colour)


# ----------------------------------------------------------------------------- plates


def draw(name: str, S: int = 96, style: Style = Style(), rng: np.random.Generator | None = None,
         end_value: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The plate of class ``name`` (:data:`SIGN_CLASSES`) drawn at ``S`` px (4x supersampled).

    ``rng`` picks the symbol on warning and prohibitory signs and the word on a US bump
    sign; ``end_value`` is the grey number of an end-of-limit sign (None: the plain
    end-of-all-restrictions disc)."""
    if name not in SIGN_CLASSES or name == "background":
        raise ValueError(f"no artwork for sign class '{name}'")
    rng = rng if rng is not None else np.random.default_rng(0)
    ss = 4
    N = S * ss
    img = np.zeros((N, N, 3), np.uint8)
    alpha = np.zeros((N, N), np.uint8)
    c, h = (N - 1) / 2, N / 2
    edge = outline(name, N)
    _fill(alpha, edge, 255)
    k = style.stroke
    font = style.font
    if style.rim > 0 and not name.startswith("us_") and name not in ("stop", "priority"):
        _fill(img, edge, WHITE)  # the rim: what is drawn next stays inside it
        cc = np.array([c, c])
        edge = cc + (edge - cc) * (1 - style.rim)
    if name.startswith("limit_") or name in ("prohibitory", "no_entry", "end_limit", "mandatory"):
        if name == "no_entry":
            _fill(img, edge, RED)
            cv2.rectangle(img, (round(c - 0.62 * h), round(c - 0.14 * h)), (round(c + 0.62 * h), round(c + 0.14 * h)),
                          WHITE, -1)
        elif name == "mandatory":
            _fill(img, edge, BLUE)
            _arrow(img, c, 0.6 * h, rng)
        else:
            _fill(img, edge, RED if name != "end_limit" else BLACK)
            _fill(img, _poly(64, c, h * (1 - (0.2 if name != "end_limit" else 0.03) * k), 0.0), WHITE)
            if name.startswith("limit_"):
                digits = name.split("_")[1]
                text(img, digits, (c, c), h * (1.3 if len(digits) == 3 else 1.1), h * 0.75, BLACK, font)
            elif name == "prohibitory":
                _pictogram(img, c, 0.55 * h, rng)
            else:
                if end_value is not None:
                    text(img, str(end_value), (c, c), h * 1.1, h * 0.75, GREY, font)
                for off in np.linspace(-0.12, 0.12, 5) * h:  # the diagonal stripes
                    p0 = (round(c - 0.62 * h + off), round(c + 0.62 * h + off))
                    p1 = (round(c + 0.62 * h + off), round(c - 0.62 * h + off))
                    cv2.line(img, p0, p1, (60, 60, 60), max(1, round(0.03 * h)), cv2.LINE_AA)
    elif name == "stop":
        _fill(img, edge, WHITE)
        _fill(img, _poly(8, c, 0.92 * h / math.cos(math.pi / 8), math.pi / 8), RED)
        text(img, "STOP", (c, c), h * 1.45, h * 0.55, WHITE, font)
    elif name in ("warning", "bump", "yield"):
        down = name == "yield"
        _fill(img, edge, RED)
        r_out = h / math.cos(math.pi / 6)
        inner = _triangle(c, r_out * (1 - 0.32 * k), down)
        _fill(img, inner, WHITE)
        if name == "warning":  # the symbol sits low, where the triangle is wide
            _pictogram(img, c + 0.15 * h, 0.4 * h, rng)
        elif name == "bump":
            _bump(img, c + 0.15 * h, 0.45 * h, two=bool(rng.random() < 0.5))
    elif name == "priority":
        _fill(img, edge, WHITE)
        _fill(img, _poly(4, c, h * 0.72, 0.0), YELLOW)
        _fill(img, _poly(4, c, h * 0.62, 0.0), (25, 160, 230))
    elif name in ("us_warning", "us_bump"):
        _fill(img, edge, BLACK)
        _fill(img, _poly(4, c, h * 0.92, 0.0), YELLOW)
        if name == "us_bump":
            word = ("BUMP", "HUMP", "SPEED HUMP")[int(rng.integers(3))]
            if " " in word:
                a, b = word.split()
                text(img, a, (c, c - 0.18 * h), h * 0.9, h * 0.26, BLACK, font)
                text(img, b, (c, c + 0.18 * h), h * 0.9, h * 0.26, BLACK, font)
            else:
                text(img, word, (c, c), h * 1.0, h * 0.34, BLACK, font)
        else:
            _pictogram(img, c, 0.45 * h, rng)
    elif name == "us_plate":  # a US regulatory plate with words, not a limit
        _fill(img, edge, WHITE)
        x0, y0, x1, y1 = edge[:, 0].min(), edge[:, 1].min(), edge[:, 0].max(), edge[:, 1].max()
        b = 0.06 * (x1 - x0)
        cv2.rectangle(img, (round(x0 + b), round(y0 + b)), (round(x1 - b), round(y1 - b)), BLACK,
                      max(1, round(0.03 * N * k)), cv2.LINE_AA)
        lines = US_WORDS[int(rng.integers(len(US_WORDS)))]
        step = (y1 - y0) * 0.8 / len(lines)
        for i, line in enumerate(lines):
            text(img, line, (c, y0 + (y1 - y0) * 0.1 + step * (i + 0.5)), 0.75 * (x1 - x0), 0.6 * step, BLACK, font)
    else:  # US speed-limit plate
        _fill(img, edge, WHITE)
        x0, y0 = edge[:, 0].min(), edge[:, 1].min()
        x1, y1 = edge[:, 0].max(), edge[:, 1].max()
        b = 0.06 * (x1 - x0)
        cv2.rectangle(img, (round(x0 + b), round(y0 + b)), (round(x1 - b), round(y1 - b)), BLACK,
                      max(1, round(0.03 * N * k)), cv2.LINE_AA)
        W, H = x1 - x0, y1 - y0
        text(img, "SPEED", (c, y0 + 0.2 * H), 0.72 * W, 0.13 * H, BLACK, font)
        text(img, "LIMIT", (c, y0 + 0.38 * H), 0.66 * W, 0.13 * H, BLACK, font)
        text(img, name.split("_")[2], (c, y0 + 0.7 * H), 0.8 * W, 0.36 * H, BLACK, font)
    img = (img.astype(np.float32) * np.array(style.tint, np.float32)).clip(0, 255).astype(np.uint8)
    img = cv2.resize(img, (S, S), interpolation=cv2.INTER_AREA)
    a = cv2.resize(alpha, (S, S), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    return img, a


def _arrow(img: np.ndarray, c: float, r: float, rng: np.random.Generator) -> None:
    """White arrow of a mandatory sign, in one of eight directions."""
    ang = float(rng.integers(8)) * math.pi / 4
    d = np.array([math.cos(ang), math.sin(ang)])
    n = np.array([-d[1], d[0]])
    tail, tip = np.array([c, c]) - d * 0.8 * r, np.array([c, c]) + d * 0.8 * r
    cv2.line(img, tuple(np.round(tail).astype(int)), tuple(np.round(tip - d * 0.4 * r).astype(int)), WHITE,
             max(1, round(0.3 * r)), cv2.LINE_AA)
    head = np.array([tip, tip - d * 0.7 * r + n * 0.5 * r, tip - d * 0.7 * r - n * 0.5 * r])
    _fill(img, head, WHITE)
