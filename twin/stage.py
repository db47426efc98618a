"""The stage contract: a dataclass config plus a small class over pure functions.

A stage **declares** what moves between it and the others, by name:

- ``provides``: scene fields it creates (``"lanes"``, ``"objects"`` for the object rows
  themselves, ``"objects.center"`` for one field of them) and in-memory products (names
  of :data:`twin.products.PRODUCTS`: ``"flow"``, ``"disparity"``, ...). Each name has
  exactly one provider among the selected stages: its owner.
- ``refines``: fields another stage owns that this one improves (stereo refines
  ``objects.center``). Refinements are declared, ordered after the owner, and read by
  every later consumer.
- ``consumes``: what it cannot work without; the CLI adds the provider when it is not
  selected, and the runner fails with a line naming both stages where it is missing.
- ``uses``: what it takes when a selected stage provides it (the stage then runs after it).

The runner orders the stages from these declarations, hands each the scene merged so far
and the products of the frame (:class:`Context`), and accepts from it only what it
declared. ``process`` returns the stage's fragment of the frame's scene: top-level fields
(``{"lanes": [...]}``) and, for the keyed collections ``objects``, ``traffic_lights``
and ``signs``, rows ``{"key": k, field: value}`` (:func:`twin.objects.rows`); the owner
of a collection creates its rows, everyone else only adds fields to rows by key.
Products are handed over with :meth:`Context.provide`.

Stages with memory across frames set ``stateful = True`` and implement ``state_dict`` /
``load_state``; the runner checkpoints that state as data (:mod:`twin.state`: numbers,
arrays and the dataclasses listed in ``state_types``, never pickles) so runs can resume.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar

import numpy as np

from .calib import Calibration
from .objects import Objects

#: scene fields that are lists of keyed rows
COLLECTIONS = ("objects", "traffic_lights", "signs")


@dataclass
class FrameInput:
    """One frame of a source. Images are decoded on first access, so stages that work
    from files alone (replayed boxes) cost no decoding."""

    index: int
    timestamp: float
    calib: Calibration
    image_path: str | None = None
    ego: dict | None = None  # twin.schema.EgoState fields when the source knows its motion
    still: bool = False  # one of unrelated pictures (stills), not a frame of a video
    load_image: Callable[[], np.ndarray] | None = field(default=None, repr=False)
    load_right: Callable[[], np.ndarray] | None = field(default=None, repr=False)
    _images: dict = field(default_factory=dict, repr=False)  # decoded images, nothing else

    @property
    def image(self) -> np.ndarray:
        """Left (or only) image, BGR uint8 ``(H, W, 3)``."""
        if "image" not in self._images:
            if self.load_image is None:
                raise RuntimeError(f"frame {self.index} has no image")
            self._images["image"] = self.load_image()
        return self._images["image"]

    @property
    def right(self) -> np.ndarray | None:
        """Right image of a rectified stereo pair, or None for mono sources."""
        if self.load_right is None:
            return None
        if "right" not in self._images:
            self._images["right"] = self.load_right()
        return self._images["right"]


class MissingProduct(Exception):
    """A stage asked for a declared input that no stage provided on this frame."""


def _no_debug(name: str, image: Any) -> None:
    return None


def _no_save(name: str, suffix: str, data: bytes) -> None:
    return None


@dataclass
class Context:
    """What a stage sees for one frame: the frame, the scene merged so far (collections
    as lists of rows with their ``key``) and the frame's products."""

    frame: FrameInput
    previous: FrameInput | None = None
    scene: dict[str, Any] = field(default_factory=dict)
    products: dict[str, Any] = field(default_factory=dict)
    # debug(name, image): saved when the run has debug on; pass a function returning the
    # image to skip drawing it otherwise
    debug: Callable[[str, Any], None] = _no_debug
    # save(name, suffix, data): a per-frame side file for the viewers (e.g. a point cloud),
    # listed in the frame's ``files``
    save: Callable[[str, str, bytes], None] = _no_save
    stage: str = ""  # who is asking, for error messages
    providers: dict[str, str] = field(default_factory=dict)  # product -> providing stage
    provided: dict[str, Any] = field(default_factory=dict)  # products this stage handed over
    prefetched: Any = None  # what the stage's prefetch() made of this frame ahead of time, if it ran

    def __post_init__(self) -> None:
        # rows given without keys (tests, tools) are keyed by their index
        for name in COLLECTIONS:
            items = self.scene.get(name)
            if items and any("key" not in x for x in items):
                self.scene[name] = [dict(x, key=x.get("key", i)) for i, x in enumerate(items)]

    @property
    def calib(self) -> Calibration:
        return self.frame.calib

    def get(self, key: str, default: Any = None) -> Any:
        """A scene field as merged so far this frame."""
        return self.scene.get(key, default)

    def table(self, name: str = "objects") -> Objects:
        """A keyed collection as an :class:`~twin.objects.Objects` table."""
        return Objects.from_rows(self.scene.get(name) or [],
                                 default_class={"traffic_lights": "traffic_light", "signs": "sign"}.get(name, "unknown"))

    @property
    def objects(self) -> Objects:
        return self.table("objects")

    def product(self, name: str, required: bool = False) -> Any:
        """A product of this frame (``None`` when it was not made: a mono frame has no
        disparity, the first frame no flow). ``required``: a missing one is an error that
        names the stage that should have provided it."""
        if name in self.products:
            return self.products[name]
        if required:
            who = self.providers.get(name)
            by = f"stage '{who}' provided none on frame {self.frame.index}" if who else "no selected stage provides it"
            raise MissingProduct(f"stage '{self.stage}' needs product '{name}', but {by}")
        return None

    def provide(self, name: str, value: Any) -> None:
        """Hand a product to the stages that follow."""
        self.provided[name] = value


@dataclass
class StageConfig:
    """Base of every stage config (a plain dataclass of JSON-able fields)."""


class Stage:
    name: ClassVar[str]
    Config: ClassVar[type[StageConfig]] = StageConfig
    provides: ClassVar[tuple[str, ...]] = ()
    refines: ClassVar[tuple[str, ...]] = ()
    consumes: ClassVar[tuple[str, ...]] = ()
    uses: ClassVar[tuple[str, ...]] = ()
    needs_right: ClassVar[bool] = False
    needs_previous: ClassVar[bool] = False
    stateful: ClassVar[bool] = False
    state_types: ClassVar[tuple[type, ...]] = ()  # dataclasses its state holds (checkpoints rebuild only these)

    def __init__(self, config: StageConfig | None = None) -> None:
        self.config = config if config is not None else self.Config()

    @property
    def needs_image(self) -> bool:
        """Whether :meth:`process` reads the image; the runner then decodes it first, so
        decoding counts as I/O, not as the stage's time."""
        return True

    def process(self, ctx: Context) -> dict:
        raise NotImplementedError

    def prefetch(self, frame: FrameInput) -> Any:
        """Work on ``frame`` that needs its images and the stage's config only (no state,
        no products, no previous frame), which the runner may do in a second thread while
        the frame before is made: :meth:`process` then finds it as ``ctx.prefetched`` and
        must give the same result as without it. None (the default): nothing to do ahead."""
        return None

    def state_dict(self) -> Any:
        return None

    def load_state(self, state: Any) -> None:
        """Restore :meth:`state_dict`'s value; ``None`` means a fresh start."""

    def cut(self) -> None:
        """The next frame does not follow the last one (stills, a gap in the numbering, a
        scene cut): forget what ties frames together, but keep ids unique over the run
        (a state's ``next_id`` carries over)."""
        state = self.state_dict()
        self.load_state({"next_id": state["next_id"]} if isinstance(state, dict) and "next_id" in state else None)

    def config_dict(self) -> dict:
        return dataclasses.asdict(self.config)


@dataclass(frozen=True)
class Range:
    """The valid values of a config option: bounds (``lo``/``hi`` inclusive, ``gt``/``lt``
    exclusive, ``None`` unbounded), odd integers only, or a fixed vocabulary of strings."""

    lo: float | None = None
    hi: float | None = None
    gt: float | None = None
    lt: float | None = None
    odd: bool = False
    choices: tuple[str, ...] | None = None

    def __contains__(self, value: Any) -> bool:
        if self.choices is not None:
            return value in self.choices
        if isinstance(value, float) and not math.isfinite(value):
            return False
        return ((self.lo is None or value >= self.lo) and (self.hi is None or value <= self.hi)
                and (self.gt is None or value > self.gt) and (self.lt is None or value < self.lt)
                and (not self.odd or value % 2 == 1))

    def bounds(self) -> str:
        """``[0, 1]``, ``(0, 1]``, ``>= 16``, ``> 0`` ...; empty without bounds."""
        low = (f"[{_num(self.lo)}", f">= {_num(self.lo)}") if self.lo is not None else \
            (f"({_num(self.gt)}", f"> {_num(self.gt)}") if self.gt is not None else None
        high = (f"{_num(self.hi)}]", f"<= {_num(self.hi)}") if self.hi is not None else \
            (f"{_num(self.lt)})", f"< {_num(self.lt)}") if self.lt is not None else None
        if low and high:
            return f"{low[0]}, {high[0]}"
        return low[1] if low else high[1] if high else ""

    def __str__(self) -> str:
        """As ``twin run --help`` shows it next to the default."""
        if self.choices is not None:
            return " | ".join(self.choices)
        return ", ".join(x for x in ("odd" if self.odd else "", self.bounds()) if x)

    def wanted(self, kind: type, value: Any = None) -> str:
        """What an option of this range and type takes, for the error message on ``value``."""
        if self.choices is not None:
            return f"one of {', '.join(self.choices)}"
        b = self.bounds()
        if kind is float:
            noun = "a number" if b and math.isfinite(value if value is not None else 0.0) else "a finite number"
        else:
            noun = "an odd integer" if self.odd else "an integer" if kind is int else "a value"
        return f"{noun} in {b}" if "," in b else f"{noun} {b}".rstrip()


def _num(x: float) -> str:
    return f"{x:g}"


def option(default: Any, lo: float | None = None, hi: float | None = None, *, gt: float | None = None,
           lt: float | None = None, odd: bool = False, choices: tuple[str, ...] | None = None) -> Any:
    """A config field with its valid values declared next to it: ``option(0.35, 0, 1)``
    is [0, 1], ``option(1.5, gt=0)`` is > 0, ``option(0.25, 0, lt=1)`` is [0, 1),
    ``option(5, 1, odd=True)`` odd and >= 1, ``option("a", choices=("a", "b"))`` a
    vocabulary. :func:`make_config` rejects values outside it, ``twin run --help`` shows it."""
    return field(default=default, metadata={"range": Range(lo, hi, gt, lt, odd, choices)})


def option_range(f: dataclasses.Field) -> Range | None:
    """The declared valid values of a config field (None where it declares none)."""
    return f.metadata.get("range")


def make_config(cls: type[StageConfig], overrides: dict[str, str]) -> StageConfig:
    """A config with ``field=value`` strings parsed to each field's declared type and
    checked against its declared range (:func:`option`); floats must be finite. Errors are
    ValueErrors of one line naming the option, the value and what it takes."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values: dict[str, Any] = {}
    for key, raw in overrides.items():
        if key not in fields:
            raise ValueError(f"unknown option '{key}' (options: {', '.join(fields) or 'none'})")
        default = fields[key].default
        kind = type(default) if default is not dataclasses.MISSING else str
        rng = option_range(fields[key]) or Range()
        if kind is bool:
            if raw.lower() not in ("1", "0", "true", "false", "yes", "no"):
                raise ValueError(f"option '{key}' takes true/false, got '{raw}'")
            values[key] = raw.lower() in ("1", "true", "yes")
            continue
        try:
            value = kind(raw)
        except ValueError:
            noun = {int: "an integer", float: "a number"}.get(kind, f"a {kind.__name__}")
            raise ValueError(f"option '{key}' takes {noun}, got '{raw}'") from None
        if value not in rng:  # NaN and inf are in no range
            shown = f"'{raw}'" if kind is str else raw.strip()
            raise ValueError(f"option '{key}' takes {rng.wanted(kind, value)}, got {shown}")
        values[key] = value
    return cls(**values)
