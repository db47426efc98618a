"""Indicator stage: turn indicators per tracked vehicle (``objects.indicator``): left,
right, hazard or none, from the blinking of the rear lamps (:mod:`stages.lamp_signals`).

Debug image: ``indicator`` (lamp regions and each track's left/right brightness trace
with the fitted blink, :func:`draw_blink_trace`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from twin.stage import Context, Stage, StageConfig, option
from twin.vocab import VEHICLES

from .lamp_signals import (LAMP_BGR, NO_BLINK, BlinkConfig, LampHistory, classify_indicator, faces_camera, lamp_energy,
                           lamp_regions, occluders_of, rows_with, vehicle_boxes)


@dataclass
class IndicatorConfig(BlinkConfig, StageConfig):
    min_history: float = option(0.8, 0)  # s of a track before it gets a decision (else "unknown")
    hold: float = option(0.4, 0)  # s a blink decision is held when the evidence dips
    box_alpha: float = option(1.0, gt=0, hi=1)  # weight of the new box in the track's smoothed box (1: no smoothing)
    pad: float = option(0.0, 0, 1)  # side lamp regions reach this share of the width past the box
    min_height: float = option(12.0, 0)  # px: smaller boxes are "unknown"
    max_age: int = option(10, 0)  # frames a track's lamp memory is kept without the track


class Indicator(Stage):
    """Turn indicators per vehicle track: blinking (1-2.5 Hz periodicity) of the left and
    right lamps' brightness history; left / right / hazard, braking kept apart."""

    name = "indicator"
    Config = IndicatorConfig
    consumes = ("objects.track_id", "objects.box", "objects.cls")
    uses = ("objects.yaw", "objects.center")
    provides = ("objects.indicator",)
    stateful = True
    state_types = (LampHistory,)

    def __init__(self, config: IndicatorConfig | None = None) -> None:
        super().__init__(config)
        self.histories: dict[int, LampHistory] = {}
        self.frame_no = 0

    def step(self, track_id: int, t: float, left: float, right: float) -> tuple[str, LampHistory, tuple]:
        c = self.config
        h = self.histories.setdefault(track_id, LampHistory())
        h.push(t, left, right, c.window)
        h.last_frame = self.frame_no
        if t - h.first < c.min_history - 1e-6:
            return "unknown", h, (NO_BLINK, NO_BLINK)
        label, fl, fr = classify_indicator(np.array(h.t), np.array(h.left), np.array(h.right), c)
        if label != "none":
            h.decision, h.decided_at = label, t
        elif h.decision in ("left", "right", "hazard") and t - h.decided_at <= c.hold:
            label = h.decision  # a blink's evidence dips at the edges of the window
        else:
            h.decision = label
        return label, h, (fl, fr)

    def process(self, ctx: Context) -> dict:
        c = self.config
        self.frame_no += 1
        objects = [dict(o) for o in ctx.get("objects", [])]
        for o in objects:
            if o.get("cls") in VEHICLES:
                o["indicator"] = "unknown"  # unless measured below
        todo = list(vehicle_boxes(objects, c.min_height))
        image = ctx.frame.image if todo else None
        shown = []
        if todo:
            H, W = image.shape[:2]
        for o in todo:
            hist = self.histories.setdefault(int(o["track_id"]), LampHistory())
            rects = lamp_regions(hist.smooth(o["box"], c.box_alpha), W, H, pad=c.pad)
            occ = occluders_of(o, objects)
            a, b = lamp_energy(image, rects["left"], occ), lamp_energy(image, rects["right"], occ)
            if faces_camera(o):  # the vehicle's left lamp is on the image right
                a, b = b, a
            if a is None or b is None:  # a lamp hidden by a nearer object: no sample, last decision holds
                o["indicator"] = hist.decision
                hist.last_frame = self.frame_no
                continue
            label, h, fits = self.step(int(o["track_id"]), ctx.frame.timestamp, a, b)
            o["indicator"] = label
            shown.append((o, rects, h, fits))
        self.histories = {k: h for k, h in self.histories.items() if self.frame_no - h.last_frame <= c.max_age}
        if shown:
            ctx.debug("indicator", lambda: draw_indicators(image, shown, c))
        return {"objects": rows_with(objects, "indicator")}

    def state_dict(self) -> dict:
        return {"histories": self.histories, "frame_no": self.frame_no}

    def load_state(self, state: dict | None) -> None:
        state = state or {}
        self.histories = dict(state.get("histories", {}))
        self.frame_no = state.get("frame_no", 0)


def draw_blink_trace(t: np.ndarray, left: np.ndarray, right: np.ndarray, fits: tuple, label: str,
                     size: tuple[int, int] = (240, 120)) -> np.ndarray:
    """Plot of a track's left (amber) and right (cyan) lamp energy over its history, with
    each side's fitted sinusoid (thin) where it was found blinking, and the decision."""
    w, h = size
    img = np.full((h, w, 3), 24, np.uint8)
    t = np.asarray(t, np.float64)
    if len(t) < 2:
        return img
    series = [np.asarray(left, np.float64), np.asarray(right, np.float64)]
    lo = min(float(s.min()) for s in series)
    hi = max(float(s.max()) for s in series)
    span = max(hi - lo, 1e-6)
    t0, t1 = float(t[0]), float(max(t[-1], t[0] + 1e-6))

    def px(tt, v):
        x = 6 + (np.asarray(tt) - t0) / (t1 - t0) * (w - 12)
        y = h - 18 - (np.asarray(v) - lo) / span * (h - 34)
        return np.column_stack((x, y)).round().astype(np.int32)

    for s, colour, fit in zip(series, ((0, 190, 255), (255, 220, 0)), fits):
        cv2.polylines(img, [px(t, s)], False, colour, 1, cv2.LINE_AA)
        for p in px(t, s):
            cv2.circle(img, tuple(int(v) for v in p), 2, colour, -1)
        if fit.blinking:
            tt = np.linspace(t0, t1, 80)
            trend = fit.level
            curve = trend + fit.amplitude * np.cos(2 * np.pi * fit.freq * tt - fit.phase)
            cv2.polylines(img, [px(tt, curve)], False, tuple(int(c * 0.6) for c in colour), 1, cv2.LINE_AA)
    fl, fr = fits
    cv2.putText(img, f"{label}  L {fl.freq:.1f}Hz r2 {fl.r2:.2f}  R {fr.freq:.1f}Hz r2 {fr.r2:.2f}", (4, h - 5),
                cv2.FONT_HERSHEY_SIMPLEX, 0.3, (230, 230, 230), 1, cv2.LINE_AA)
    return img


def draw_indicators(image: np.ndarray, shown: list, cfg: IndicatorConfig) -> np.ndarray:
    """The frame with each vehicle's lamp regions and indicator decision, and below it the
    blink trace plot of every track."""
    out = image.copy()
    plots = []
    for o, rects, h, fits in shown:
        for k in ("left", "right"):
            x0, y0, x1, y1 = rects[k]
            cv2.rectangle(out, (x0, y0), (max(x1 - 1, x0), max(y1 - 1, y0)), (0, 200, 255), 1)
        b = o["box"]
        colour = LAMP_BGR[o["indicator"]]
        cv2.putText(out, f"#{o['track_id']} {o['indicator']}", (int(b["x1"]), max(int(b["y1"]) - 3, 9)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.35, colour, 1, cv2.LINE_AA)
        p = draw_blink_trace(np.array(h.t), np.array(h.left), np.array(h.right), fits, o["indicator"])
        cv2.putText(p, f"#{o['track_id']}", (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (230, 230, 230), 1, cv2.LINE_AA)
        plots.append(p)
    W = out.shape[1]
    per_row = max(1, W // plots[0].shape[1])
    rows = []
    for i in range(0, len(plots), per_row):
        row = np.hstack(plots[i:i + per_row])
        pad = np.zeros((row.shape[0], W, 3), np.uint8)
        pad[:, :min(W, row.shape[1])] = row[:, :W]
        rows.append(pad)
    return np.vstack([out] + rows)
