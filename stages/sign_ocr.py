"""Reading the text on a sign with a text recogniser: a speed limit's number, STOP.

The sign classifier (trained on signs drawn in code) tells a speed limit from other signs
well but confuses its values (70 / 80 / 100 / 120 look alike at 32x32 px), and is unsure
of real stop signs cropped tightly. What a sign says is text, so it is read as text:
PP-OCRv4's recognition network (``assets/models/ppocr-rec.onnx``, from the
``rapidocr-onnxruntime`` wheel, see ``export_ocr.py``) runs on the band of the sign that
holds the text, and its per-column character probabilities are decoded against the texts
the sign can show (CTC forward algorithm over each text's characters), not freely: a
blurred "80" that reads "8O" or "电0" still scores as 80, and a crop without the text
scores low for every text.

Conventions: boxes are ``(N, 4)`` x1 y1 x2 y2 in pixels of the BGR image. Bands
(:data:`BANDS`, shares of the box): a round sign's number (km/h ring) is at its centre, a
US plate's ("SPEED LIMIT" over the number) in its lower part, a stop sign's word across
its middle. The network takes ``(1, 3, 48, W)`` float32 BGR ``(pixel / 255 - 0.5) / 0.5``
and gives ``(1, T, C)`` probabilities over ``C`` characters, class 0 the CTC blank (the
character list is in the model's metadata, ``character``, one a line).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .detectors.nanodet import open_checked

DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "assets" / "models" / "ppocr-rec.onnx"
HEIGHT = 48  # the network's input rows
#: where a sign's text is: (half widths tried, top, bottom), shares of the box from its
#: centre column and top row; the reading is the mean over the widths (two digits or
#: three, a box a little off the sign)
BANDS = {
    "ring": ((0.30, 0.36, 0.42), 0.20, 0.80),  # a km/h ring's number
    "plate": ((0.36, 0.42, 0.48), 0.45, 0.94),  # a US plate's number, under SPEED LIMIT
    "octagon": ((0.48,), 0.20, 0.80),  # STOP
}


def ctc_log_likelihood(log_probs: np.ndarray, labels: list[list[int]]) -> np.ndarray:
    """``log P(labels[k] | log_probs)`` for each label sequence (CTC, blank = class 0).

    ``log_probs`` is ``(T, C)`` per-column log probabilities; all sequences are run at once
    through the forward recursion over their blank-extended states."""
    T = log_probs.shape[0]
    L = max(len(s) for s in labels)
    S = 2 * L + 1
    ext = np.zeros((len(labels), S), np.int64)  # blank, c1, blank, c2, ..., padded with blanks
    n_states = np.zeros(len(labels), np.int64)
    for k, s in enumerate(labels):
        ext[k, 1:2 * len(s):2] = s
        n_states[k] = 2 * len(s) + 1
    skip = np.zeros_like(ext, bool)  # a label may follow the label two states back when they differ
    skip[:, 2:] = (ext[:, 2:] != 0) & (ext[:, 2:] != ext[:, :-2])
    alpha = np.full(ext.shape, -np.inf)
    alpha[:, :2] = log_probs[0][ext[:, :2]]
    for t in range(1, T):
        a = alpha.copy()
        a[:, 1:] = np.logaddexp(a[:, 1:], alpha[:, :-1])
        a[:, 2:] = np.where(skip[:, 2:], np.logaddexp(a[:, 2:], alpha[:, :-2]), a[:, 2:])
        alpha = a + log_probs[t][ext]
    rows = np.arange(len(labels))
    last = n_states - 1
    return np.logaddexp(alpha[rows, last], alpha[rows, last - 1])


def text_bands(bgr: np.ndarray, box: np.ndarray, where: str) -> list[np.ndarray]:
    """The parts of the sign in ``box`` that may hold its text (:data:`BANDS`), one per
    width tried; empty where none has pixels."""
    x1, y1, x2, y2 = np.asarray(box, np.float64)
    w, h = x2 - x1, y2 - y1
    widths, top, bottom = BANDS[where]
    H, W = bgr.shape[:2]
    cx = (x1 + x2) / 2
    c, d = int(max(0, np.floor(y1 + top * h))), int(min(H, np.ceil(y1 + bottom * h)))
    out = []
    for hw in widths:
        a, b = int(max(0, np.floor(cx - hw * w))), int(min(W, np.ceil(cx + hw * w)))
        if b - a >= 2 and d - c >= 2:
            out.append(bgr[c:d, a:b])
    return out


class TextReader:
    """Texts read off sign crops by the PP-OCRv4 recogniser (module docstring)."""

    def __init__(self, path: str | Path = DEFAULT_MODEL, threads: int = 1) -> None:
        self.session, _ = open_checked(path, threads)
        chars = self.session.get_modelmeta().custom_metadata_map.get("character", "").splitlines()
        if not all(c in chars for c in "0123456789STOP"):
            raise ValueError(f"{Path(path).name}: its character list (metadata 'character') lacks the digits or STOP")
        self.index = {ch: i + 1 for i, ch in enumerate(chars)}  # class 0 is the blank
        self.input = self.session.get_inputs()[0].name

    def _log_probs(self, bands: list[np.ndarray]) -> np.ndarray:
        """``(B, T, C)`` log probabilities of the bands, run as one batch."""
        widths = [max(8, int(round(b.shape[1] * HEIGHT / b.shape[0]))) for b in bands]
        # narrower bands are padded to the widest (grey: 0 after normalising); padding them
        # further, as to a text line's width, read no better on GTSRB and GTSDB and costs
        # time in proportion
        batch = np.zeros((len(bands), 3, HEIGHT, max(widths)), np.float32)
        for i, (band, w) in enumerate(zip(bands, widths)):
            x = cv2.resize(band, (w, HEIGHT), interpolation=cv2.INTER_CUBIC).astype(np.float32)
            batch[i, :, :, :w] = (x / 127.5 - 1.0).transpose(2, 0, 1)
        probs = self.session.run(None, {self.input: batch})[0]
        return np.log(np.maximum(probs, 1e-12))

    def read(self, bgr: np.ndarray, boxes: np.ndarray, texts: tuple[str, ...], where: str = "ring") -> np.ndarray:
        """``(N, len(texts))``: the probability that the text in each box (in its band
        ``where``, :data:`BANDS`) reads as each of ``texts``; a row sums to at most 1, and
        the less, the less the box shows one of them (blurred, unreadable, or none). The
        bands of all boxes run as one batch (they are about as wide: one band's shape)."""
        boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
        out = np.zeros((len(boxes), len(texts)))
        bands, owner = [], []
        for i, box in enumerate(boxes):
            b = text_bands(bgr, box, where)
            bands += b
            owner += [i] * len(b)
        if not bands:
            return out
        labels = [[self.index[c] for c in t] for t in texts]
        p = np.stack([np.exp(ctc_log_likelihood(x, labels)) for x in self._log_probs(bands)])
        owner = np.asarray(owner)
        np.add.at(out, owner, p)
        return out / np.maximum(np.bincount(owner, minlength=len(boxes)), 1)[:, None]
