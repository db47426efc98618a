"""Signs stage: find traffic signs, tell their kind and value, follow them across frames.

1. **Proposals** (:mod:`twin.stages.sign_proposals`): the outlines of the red, blue
   and yellow sign paint, the holes inside red rings and triangles, white plates with
   writing, and the detector's COCO stop signs (product ``coco_signs``); where the camera is calibrated, only those
   whose centre is no more than ``below_horizon`` of the image height under the horizon
   (signs stand above the road; tail lamps and paint on the road lie below it).
2. **Classification**: the bundled CNN (``assets/models/signs-cnn.onnx``, trained by
   ``assets/models/train_signs.py`` on signs drawn in code, never on real images) reads a
   32x32 crop of each proposal into one of the classes of
   :data:`twin.synth.sign_art.SIGN_CLASSES`: speed limits by value (km/h rings, mph
   plates), end of limit, stop, yield, no entry, warning, speed bump / hump, other
   (prohibitory, mandatory, priority) or background. The class gives the scene's
   ``kind``, ``value``, ``unit`` and ``text``. What found a proposal bounds what it can
   be: paint holds no US white plate, a white plate with writing nothing else (the
   excluded classes' probability goes to the background); on a detector's stop sign the
   detector's score is a second witness of "stop" (noisy-OR). What signs say is read as
   text (:mod:`twin.stages.sign_ocr`, PP-OCRv4's recogniser decoded against the texts
   signs show), once per look and before the signs are called: STOP on every proposal
   that may be a stop sign (nested proposals of one object once), the number on every
   one that may be a speed limit, whose reading takes the place of the classifier's among
   the values in proportion to how surely it reads one. Either reading is evidence on
   the kind too (:func:`text_evidence`): STOP read makes a stop sign likelier, no number
   read a speed limit less likely. In a video most proposals
   are where they were a frame ago (façades, parked cars, the signs themselves): one that
   overlaps a proposal of the last frame by ``reuse_iou`` takes over its probabilities,
   for at most ``refresh`` frames before it is read again, so the classifier runs on what
   is new.
3. **One box per sign**: a proposal is a sign when the probability of its most likely
   kind (the classes of that kind summed) beats the background's and reaches
   ``min_score``; of overlapping ones the best is kept, its box traced again at full
   resolution (:func:`~twin.stages.sign_proposals.refine`: the range comes from its
   height). The value is the most likely class within the kind.
4. **Tracks** (:class:`SignTracker`): boxes join the previous frames' signs by overlap
   with each track's predicted box, else by centre distance; each track sums the class
   probabilities of its crops, so its kind and value are a vote over every look at it
   and one blurred frame does not flip a 50 to an 80.

Output: ``{"signs": [...]}`` (:class:`twin.schema.Sign`) with ``track_id``, ``kind``,
``value``, ``unit``, ``text``, ``score``, ``box``; the lift stage adds ``position``.
Debug image ``signs``: proposals (thin grey) and signs with their class.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from twin.errors import InputError
from twin.objects import box_area, box_dict, box_intersection, box_iou
from twin.stage import Context, Stage, StageConfig, option
from twin.synth.sign_art import sign_text
from twin.vocab import VEHICLES

from .detectors.nanodet import nms_per_class, open_checked
from .sign_proposals import DETECTOR, PAINT, PLATE, crops, propose, refine
from .sign_ocr import DEFAULT_MODEL as OCR_MODEL
from .sign_ocr import TextReader

DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "assets" / "models" / "signs-cnn.onnx"


@dataclass
class SignsConfig(StageConfig):
    model: str = ""  # ONNX sign classifier (default: the bundled assets/models/signs-cnn.onnx)
    min_score: float = option(0.5, 0, 1)  # probability of its kind a sign needs
    min_px: int = option(12, 4)  # smallest sign side proposed, px
    max_px: int = option(300, 8)  # largest, px
    chroma: int = option(10, 0, 255)  # levels a sign colour's channel must lead the others by ...
    share: float = option(0.25, 0, 1)  # ... and this share of its own level
    limit: int = option(160, 1)  # most proposals classified per frame (the largest kept)
    pad: float = option(0.15, 0, 1)  # crop margin around a proposal, share of its size per side
    below_horizon: float = option(0.25, 0, 1)  # proposals centred further under the horizon (share of height) dropped
    on_vehicle: float = option(0.8, 0, 1)  # ... and those this much inside a detected vehicle's box, under its top third
    coco_min: float = option(0.25, 0, 1)  # detector stop signs proposed from this score
    overlap: float = option(0.3, 0, 1)  # signs overlapping more (IoU, or containment 2x this) are one
    match_iou: float = option(0.2, 0, 1)  # a box joins the previous frame's sign it overlaps this much
    max_age: int = option(3, 0)  # frames a sign track is kept unseen
    reuse_iou: float = option(0.7, 0, 1)  # a proposal this close to one of the last frame takes its class ...
    refresh: int = option(3, 0)  # ... for at most this many frames in a row (0: classify every proposal each frame)
    threads: int = option(2, 1)  # classifier threads
    ocr: bool = True  # read the signs' text (speed-limit numbers, STOP) with the text recogniser
    ocr_model: str = ""  # its ONNX file (default: the bundled assets/models/ppocr-rec.onnx)
    read_px: int = option(20, 4)  # text is read on proposals at least this tall, px ...
    read_stop: float = option(0.05, 0, 1)  # ... STOP on those at least this likely a stop sign
    read_limit: float = option(0.3, 0, 1)  # ... a number on those at least this likely a speed limit
    read_share: float = option(0.2, 0, 1)  # ... and a speed limit with this share of their sign probability


class SignClassifier:
    """The ONNX sign classifier: crops ``(N, 3, S, S)`` BGR 0..255 -> probabilities ``(N, K)``."""

    def __init__(self, path: str | Path, threads: int = 2) -> None:
        try:
            self.session, meta = open_checked(path, threads)
        except (FileNotFoundError, ValueError) as e:
            raise InputError(f"signs: {e}") from None
        self.classes: list[str] = list(meta["classes"])
        self.kinds: dict[str, dict] = meta["kinds"]
        self.size = int(meta["input"]["shape"][2])
        self.background = self.classes.index("background")
        kinds = sorted({self.kinds[n]["kind"] for n in self.classes if n != "background"})
        #: (K classes, kinds) 0/1: which kind each class is (background in none)
        self.kind_of = np.array([[self.kinds[n]["kind"] == k and n != "background" for k in kinds]
                                 for n in self.classes], np.float32)
        #: the US white-plate classes: what a white-plate proposal can be, and a paint one cannot
        self.plate = np.array([n.startswith("us_limit") or n == "us_plate" for n in self.classes])
        #: whether each class shows a number: 1 a speed limit, 0.5 an end of limit (an
        #: end of all limits shows none), 0 the rest and the background
        self.shows_number = np.array([0.0 if n == "background" else 1.0 if self.kinds[n]["kind"] == "speed_limit"
                                      else 0.5 if self.kinds[n]["kind"] == "end_of_limit" else 0.0
                                      for n in self.classes])
        #: the speed limits of each unit: (unit, their class indices, their values)
        self.limits = []
        for unit in ("km/h", "mph"):
            idx = [i for i, n in enumerate(self.classes) if n != "background"
                   and self.kinds[n]["kind"] == "speed_limit" and self.kinds[n]["unit"] == unit]
            if idx:
                self.limits.append((unit, np.array(idx), tuple(int(self.kinds[self.classes[i]]["value"]) for i in idx)))

    def allowed(self, probs: np.ndarray, family: np.ndarray) -> np.ndarray:
        """``probs (N, K)`` with the classes a proposal of its ``family (N,)`` cannot be
        taken out (their share goes to the background): a box around red, blue or yellow
        paint holds no US white plate, a white plate with writing only one."""
        out = probs.copy()
        for fam, banned in ((PAINT, self.plate), (PLATE, ~self.plate)):
            rows = family == fam
            ban = banned.copy()
            ban[self.background] = False
            out[np.ix_(rows, ban)] = 0.0
            out[rows, self.background] += probs[np.ix_(rows, ban)].sum(axis=1)
        return out

    def with_detector(self, probs: np.ndarray, stop_score: np.ndarray) -> np.ndarray:
        """``probs (N, K)`` with the detector's stop-sign scores ``(N,)`` as a second,
        independent witness: P(stop) = 1 - (1 - P_cnn)(1 - score) (noisy-OR), the other
        classes scaled to make room."""
        if not np.any(stop_score > 0):
            return probs
        i = self.classes.index("stop")
        p = probs[:, i]
        fused = 1.0 - (1.0 - p) * (1.0 - np.clip(stop_score, 0.0, 1.0))
        out = probs * ((1.0 - fused) / np.maximum(1.0 - p, 1e-9))[:, None]
        out[:, i] = fused
        return out.astype(np.float32)

    def decide(self, probs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per row of ``probs (N, K)``: the class called (index), the probability of its
        kind (its classes summed: a 50 read half as 50 and half as 60 is surely a speed
        limit) and whether that beats the background."""
        kind_p = probs @ self.kind_of
        kind = kind_p.argmax(axis=1)
        within = np.where(self.kind_of[:, kind].T > 0, probs, -1.0)
        return within.argmax(axis=1), kind_p.max(axis=1), kind_p.max(axis=1) > probs[:, self.background]

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        if len(batch) == 0:
            return np.zeros((0, len(self.classes)), np.float32)
        return self.session.run(None, {"crops": np.ascontiguousarray(batch, np.float32)})[0]


#: P(not read | shown), P(read | not shown) of a speed limit's number (GTSRB crops: 3 of
#: 24 speed limits read under 0.25, two of them blurred by motion; no number read on the 15
#: signs that show none, but house numbers and plates stand beside roads) and of STOP
#: (GTSDB: 1 of 14 stop proposals read under 0.4, none of 25 other red proposals over 0.01)
NUMBER_READ = (0.1, 0.1)
STOP_READ = (0.15, 0.02)


def text_evidence(probs: np.ndarray, seen: np.ndarray, shows: np.ndarray, rates: tuple[float, float]) -> np.ndarray:
    """``probs (N, K)`` given a reading: each class's probability scaled by how likely
    reading ``seen (N,)`` (0..1, how surely the text was read) is under it, the rows'
    sums kept. ``shows (K,)`` is 1 for a class that shows the text, 0 for one that does
    not (and the background), between where either may be; ``rates`` are P(not read |
    shown) and P(read | not shown)."""
    missed, false = rates
    s = np.asarray(seen, np.float64).reshape(-1, 1)
    on, off = missed + (1 - missed) * s, (1 - s) + false * s
    scaled = probs * (shows[None, :] * on + (1 - shows[None, :]) * off)
    total = probs.sum(axis=1, keepdims=True)
    return scaled * total / np.maximum(scaled.sum(axis=1, keepdims=True), 1e-12)


def with_values(probs: np.ndarray, limits: list, rows: np.ndarray, read, shows: np.ndarray) -> np.ndarray:
    """``probs (N, K)`` with the number on the signs of ``rows (N,)`` read as text.

    ``limits`` are :attr:`SignClassifier.limits`; ``read(rows, values, unit)`` gives
    ``(len(rows), V)`` reading probabilities (:meth:`TextReader.read`, a row sums to at
    most 1: how surely the crop shows one of the values). Each row is read in the unit
    it most likely shows. Within that unit the classifier's distribution over the values
    is mixed with the reading, which weighs as much as it sums to (a sure reading replaces
    the classifier's value, an unreadable crop leaves it). Across kinds the reading is
    evidence too (:func:`text_evidence`, ``shows`` 1 for a class that shows a number, 0.5
    where it may, :data:`NUMBER_READ`)."""
    out = probs.astype(np.float64)
    masses = np.stack([probs[:, idx].sum(axis=1) for _, idx, _ in limits])
    unit_of = masses.argmax(axis=0)
    for k, (unit, idx, values) in enumerate(limits):
        r = np.flatnonzero(rows & (unit_of == k))
        if not len(r):
            continue
        q = read(r, values, unit)
        seen = q.sum(axis=1, keepdims=True)
        mass = masses[k, r][:, None]
        within = out[np.ix_(r, idx)] / np.maximum(mass, 1e-12)
        out[np.ix_(r, idx)] = mass * ((1.0 - seen) * within + q)
        out[r] = text_evidence(out[r], seen[:, 0], shows, NUMBER_READ)
    return out.astype(probs.dtype)


def same_object(boxes: np.ndarray, score: np.ndarray, alone: np.ndarray | None = None) -> np.ndarray:
    """For each box the index of the box whose reading it shares: nested and overlapping
    proposals of one object (most of the smaller inside the larger) are read once, in the
    box with the best ``score`` among them; boxes ``alone`` marks share with none."""
    area = box_area(boxes)
    same = box_intersection(boxes, boxes) >= 0.7 * np.minimum(area[:, None], area[None, :])
    if alone is not None:
        same &= ~(alone[:, None] | alone[None, :]) | np.eye(len(boxes), dtype=bool)
    leader = np.arange(len(boxes))
    for i in np.argsort(-np.asarray(score), kind="stable"):
        if leader[i] == i:
            leader[same[i] & (leader == np.arange(len(boxes)))] = i
    return leader


def one_per_sign(boxes: np.ndarray, score: np.ndarray, overlap: float) -> np.ndarray:
    """Indices of the boxes kept, best first: a box overlapping a better one (IoU above
    ``overlap``, or lying mostly inside it or around it) is the same sign."""
    return nms_per_class(boxes, score, np.zeros(len(boxes), np.int64), overlap, containment=min(2 * overlap, 0.9))


@dataclass
class Looks:
    """One frame's proposals and what the classifier made of them, for the next frame."""

    boxes: np.ndarray  # (M, 4) xyxy px
    probs: np.ndarray  # (M, K) class probabilities
    age: np.ndarray  # (M,) frames since each was last classified
    read: np.ndarray  # (M,) whether its text has been read since
    stop: np.ndarray  # (M,) how surely STOP was read on it (NaN: not read)


@dataclass
class SignTrack:
    id: int
    box: np.ndarray
    votes: np.ndarray  # summed class probabilities over the track's crops
    looks: int = 1
    misses: int = 0
    step: np.ndarray = field(default_factory=lambda: np.zeros(4))  # box change per frame (a sign grows and drifts)

    def predicted(self) -> np.ndarray:
        return self.box + self.step * (1 + self.misses)


@dataclass
class SignTracker:
    """Ids by overlap with each track's predicted box (a near sign moves and grows fast),
    else by centre distance, and a vote over each track's class probabilities; plain data."""

    match_iou: float
    max_age: int
    tracks: list[SignTrack] = field(default_factory=list)
    next_id: int = 1

    def update(self, boxes: np.ndarray, probs: np.ndarray) -> list[SignTrack]:
        """The track of each box after this frame's look (new tracks for new signs)."""
        out: list[SignTrack | None] = [None] * len(boxes)
        if self.tracks and len(boxes):
            pred = np.array([t.predicted() for t in self.tracks])
            iou = box_iou(boxes, pred)
            size = np.maximum(pred[:, 2] - pred[:, 0], pred[:, 3] - pred[:, 1])
            centre, pred_centre = (boxes[:, :2] + boxes[:, 2:]) / 2, (pred[:, :2] + pred[:, 2:]) / 2
            gap = np.linalg.norm(centre[:, None] - pred_centre[None], axis=2)
            near = np.clip(1.0 - gap / np.maximum(size[None, :], 1.0), 0.0, None)  # 1 at the centre, 0 a size away
            grow = (boxes[:, None, 3] - boxes[:, None, 1]) / np.maximum(pred[None, :, 3] - pred[None, :, 1], 1.0)
            score = np.where(iou >= self.match_iou, 1.0 + iou, np.where((grow > 0.6) & (grow < 1.7), near, 0.0))
            rows, cols = linear_sum_assignment(-score)
            for r, c in zip(rows, cols):
                if score[r, c] > 0:
                    t = self.tracks[c]
                    t.step = (boxes[r] - t.box) / (1 + t.misses)
                    t.box, t.votes, t.looks, t.misses = boxes[r].copy(), t.votes + probs[r], t.looks + 1, 0
                    out[r] = t
        seen = {id(t) for t in out if t is not None}
        for t in self.tracks:
            if id(t) not in seen:
                t.misses += 1
        self.tracks = [t for t in self.tracks if t.misses <= self.max_age]
        for i, t in enumerate(out):
            if t is None:
                out[i] = t = SignTrack(self.next_id, boxes[i].copy(), probs[i].astype(np.float64))
                self.next_id += 1
                self.tracks.append(t)
        return out  # type: ignore[return-value]


def describe(name: str, kinds: dict[str, dict]) -> dict:
    """Scene fields of a sign class: kind, value, unit and the text it shows."""
    k = kinds[name]
    value = None if k["value"] is None else float(k["value"])
    return {"kind": k["kind"], "value": value, "unit": k["unit"], "text": sign_text(k["kind"], value, k["unit"])}


class Signs(Stage):
    """Traffic signs: colour/shape proposals and detector stop signs, a CNN for the kind,
    the text read (speed-limit numbers, STOP), a vote along each sign's track."""

    name = "signs"
    Config = SignsConfig
    # vehicles' boxes: paint inside one (tail lamps, a truck's panels, a bus's adverts) is no road sign
    uses = ("coco_signs", "ground", "objects.box", "objects.cls")
    provides = ("signs", "signs.track_id", "signs.kind", "signs.value", "signs.unit", "signs.text", "signs.score",
                "signs.box")
    stateful = True
    state_types = (SignTrack, SignTracker, Looks)

    def __init__(self, config: SignsConfig | None = None) -> None:
        super().__init__(config)
        c = self.config
        self.net = SignClassifier(c.model or DEFAULT_MODEL, c.threads)
        self.reader = None
        if c.ocr:
            try:
                self.reader = TextReader(c.ocr_model or OCR_MODEL)
            except (FileNotFoundError, ValueError) as e:
                raise InputError(f"signs: {e}") from None
        self.tracker = SignTracker(c.match_iou, c.max_age)
        self.looks: Looks | None = None

    def find(self, image: np.ndarray, extra: np.ndarray | None = None, top: float | None = None,
             known: Looks | None = None, extra_score: np.ndarray | None = None,
             vehicles: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, Looks]:
        """Sign boxes ``(N, 4)``, their class probabilities ``(N, K)``, the proposals
        ``(M, 4)`` they came from and this frame's looks, in one image (``extra``: the
        detector's stop signs, ``extra_score`` its scores; ``top``: the lowest row a
        proposal's centre may have; ``known``: the previous frame's looks, whose
        probabilities a proposal in nearly the same place takes over instead of being
        classified again, for up to ``refresh`` frames; ``vehicles``: ``(V, 4)`` boxes of the
        detected vehicles, inside which no proposal is a sign)."""
        c = self.config
        cand, family = propose(image, c.min_px, c.max_px, c.chroma, c.share,
                               None if top is None else top + c.max_px / 2, c.limit)
        coco = np.zeros(len(cand))
        if extra is not None and len(extra):
            cand = np.vstack((cand, extra))
            family = np.concatenate((family, np.full(len(extra), DETECTOR)))
            coco = np.concatenate((coco, extra_score if extra_score is not None else np.zeros(len(extra))))
        side = np.maximum(cand[:, 2] - cand[:, 0], cand[:, 3] - cand[:, 1])
        ok = side <= c.max_px  # grown proposals (a diamond's rim) and detector boxes may exceed it
        if top is not None:
            ok &= (cand[:, 1] + cand[:, 3]) / 2 <= top
        if vehicles is not None and len(vehicles) and len(cand):
            # inside a vehicle's box, under its top third: its lamps, plates and panels; a sign
            # standing in front of a truck or bus is higher up
            third = vehicles[:, 1] + (vehicles[:, 3] - vehicles[:, 1]) / 3
            low = ((cand[:, 1] + cand[:, 3]) / 2)[:, None] > third[None, :]
            inside = box_intersection(cand, vehicles) >= c.on_vehicle * box_area(cand)[:, None]
            ok &= ~(inside & low).any(axis=1)
        cand, family, coco = cand[ok], family[ok], coco[ok]
        probs = np.zeros((len(cand), len(self.net.classes)), np.float32)
        age = np.zeros(len(cand), np.int64)
        read = np.zeros(len(cand), bool)
        stop = np.full(len(cand), np.nan)
        fresh = np.ones(len(cand), bool)
        if known is not None and len(known.boxes) and len(cand):
            iou = box_iou(cand, known.boxes)
            j = iou.argmax(axis=1)
            reuse = (iou[np.arange(len(cand)), j] >= c.reuse_iou) & (known.age[j] < c.refresh)
            probs[reuse], age[reuse], read[reuse] = known.probs[j[reuse]], known.age[j[reuse]] + 1, known.read[j[reuse]]
            stop[reuse] = known.stop[j[reuse]]
            fresh = ~reuse
        probs[fresh] = self.classify(image, cand[fresh], family[fresh])
        # the text is read on every proposal that may show it, once per look, before the
        # signs are called: the classifier is unsure of real signs cropped tightly. STOP
        # weighs after the detector's witness, which it may contradict (the detector takes
        # round red signs for stop signs)
        probs[~read] = self.read_values(image, cand[~read], probs[~read])
        fused = self.net.with_detector(probs, coco)
        stop[~read] = self.read_stop(image, cand[~read], fused[~read], family[~read] == DETECTOR)
        read[:] = True
        fused = self.with_stop(fused, stop)
        _, score, sign = self.net.decide(fused)
        ok = np.flatnonzero(sign & (score >= c.min_score))
        ok = ok[one_per_sign(cand[ok], score[ok], c.overlap)]
        looks = Looks(cand.copy(), probs.copy(), age, read, stop)  # before the detector's witness and STOP
        boxes = np.array([refine(image, b, c.chroma, c.share) for b in cand[ok]]).reshape(-1, 4)
        return boxes, fused[ok], cand, looks

    def classify(self, image: np.ndarray, boxes: np.ndarray, family: np.ndarray | None = None) -> np.ndarray:
        """The classifier's class probabilities ``(N, K)`` of the signs in ``boxes``
        (``(N, 4)`` px), less what a proposal of its ``family`` cannot be (None: anything)."""
        probs = self.net(crops(image, boxes, self.net.size, self.config.pad))
        return probs if family is None else self.net.allowed(probs, family)

    def read_values(self, image: np.ndarray, boxes: np.ndarray, probs: np.ndarray) -> np.ndarray:
        """``probs (N, K)`` of ``boxes`` with the numbers on them read as text
        (:func:`with_values`) where a box at least ``read_px`` tall may be a speed limit
        (``read_limit`` of its probability, ``read_share`` of its probability of being a
        sign); unchanged without :attr:`reader`."""
        if self.reader is None or not len(probs):
            return probs
        net = self.net
        limit = sum(probs[:, idx].sum(axis=1) for _, idx, _ in net.limits)
        share = limit / np.maximum(probs.sum(axis=1) - probs[:, net.background], 1e-9)
        rows = (limit >= self.config.read_limit) & (share >= self.config.read_share) \
            & (boxes[:, 3] - boxes[:, 1] >= self.config.read_px)
        reader = self.reader

        def read(r, values, unit):  # every box: the number's band of a ring's hole and of its outline differ
            return reader.read(image, boxes[r], tuple(str(v) for v in values), "plate" if unit == "mph" else "ring")

        return with_values(probs, net.limits, rows, read, net.shows_number)

    def read_text(self, image: np.ndarray, boxes: np.ndarray, probs: np.ndarray) -> np.ndarray:
        """``probs (N, K)`` of ``boxes`` with the numbers and STOP read (:meth:`read_values`,
        :meth:`read_stop`), as :meth:`find` reads a proposal without a detector's witness."""
        probs = self.read_values(image, boxes, probs)
        return self.with_stop(probs, self.read_stop(image, boxes, probs))

    def read_stop(self, image: np.ndarray, boxes: np.ndarray, probs: np.ndarray,
                  alone: np.ndarray | None = None) -> np.ndarray:
        """``(N,)`` how surely STOP reads on each box at least ``read_px`` tall that may be
        a stop sign (``read_stop`` of its probability in ``probs (N, K)``), NaN on the others
        and without :attr:`reader`. Nested proposals of one object are read once, but for
        those ``alone`` marks (the detector's boxes, looser than the paint's: a reading of
        theirs is no reading of the sign's outline)."""
        seen = np.full(len(probs), np.nan)
        if self.reader is None or not len(probs):
            return seen
        stop = self.net.classes.index("stop")
        rows = np.flatnonzero((probs[:, stop] >= self.config.read_stop)
                              & (boxes[:, 3] - boxes[:, 1] >= self.config.read_px))
        if not len(rows):
            return seen
        leader = same_object(boxes[rows], probs[rows, stop], None if alone is None else alone[rows])
        first = np.unique(leader)
        got = np.zeros(len(rows))
        got[first] = self.reader.read(image, boxes[rows[first]], ("STOP",), "octagon")[:, 0]
        seen[rows] = got[leader]
        return seen

    def with_stop(self, probs: np.ndarray, seen: np.ndarray) -> np.ndarray:
        """``probs (N, K)`` with the STOP readings ``seen (N,)`` (NaN: none) as evidence
        (:func:`text_evidence`, :data:`STOP_READ`)."""
        rows = np.flatnonzero(np.isfinite(seen))
        if not len(rows):
            return probs
        out = probs.copy()
        shows = (np.arange(len(self.net.classes)) == self.net.classes.index("stop")).astype(np.float64)
        out[rows] = text_evidence(probs[rows].astype(np.float64), seen[rows], shows, STOP_READ)
        return out

    def process(self, ctx: Context) -> dict:
        c = self.config
        image = ctx.frame.image
        ground = ctx.product("ground")
        cam = ground.camera if ground is not None else ctx.calib.camera
        H = image.shape[0]
        top = None
        if c.below_horizon < 1:
            horizon = cam.horizon_v()
            top = horizon + c.below_horizon * H if np.isfinite(horizon) else None
        coco = ctx.product("coco_signs")
        extra = score = None
        if coco is not None and len(coco):
            keep = coco.score >= c.coco_min
            extra, score = coco.xyxy[keep], coco.score[keep]
        objects = ctx.objects
        vehicles = objects.xyxy[objects.has("box") & objects.of_class(VEHICLES)]
        boxes, probs, cand, self.looks = self.find(image, extra, top, self.looks, score, vehicles)
        tracks = self.tracker.update(boxes, probs)
        signs = []
        for key, (box, t) in enumerate(zip(boxes, tracks)):
            best, score, _ = self.net.decide(t.votes[None] / t.looks)
            name = self.net.classes[int(best[0])]
            signs.append({"key": key, "track_id": t.id, **describe(name, self.net.kinds),
                          "score": round(float(min(score[0], 1.0)), 4), "box": box_dict(box)})
        ctx.debug("signs", lambda: draw_signs(image, cand, signs))
        return {"signs": signs}

    def state_dict(self) -> dict:
        return {"tracker": self.tracker, "looks": self.looks}

    def load_state(self, state: dict | None) -> None:
        c = self.config
        self.tracker = state["tracker"] if state else SignTracker(c.match_iou, c.max_age)
        self.looks = state["looks"] if state else None

    def cut(self) -> None:
        self.tracker = SignTracker(self.config.match_iou, self.config.max_age, next_id=self.tracker.next_id)
        self.looks = None


def draw_signs(image: np.ndarray, proposals: np.ndarray, signs: list[dict]) -> np.ndarray:
    """The image with every proposal (thin grey) and each sign's box and call."""
    out = image.copy()
    for x1, y1, x2, y2 in np.round(proposals).astype(int):
        cv2.rectangle(out, (x1, y1), (x2, y2), (150, 150, 150), 1)
    for s in signs:
        b = s["box"]
        p1, p2 = (round(b["x1"]), round(b["y1"])), (round(b["x2"]), round(b["y2"]))
        cv2.rectangle(out, p1, p2, (0, 255, 255), 2)
        label = f"{s['kind']} {s['text']} {s['score']:.2f}".replace("  ", " ")
        cv2.putText(out, label, (p1[0], max(p1[1] - 4, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 255, 255), 1,
                    cv2.LINE_AA)
    return out
