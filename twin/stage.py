"""The stage interface: a dataclass config plus a small class over pure functions.

A stage declares what it needs (``requires`` other stages' fragments, the right image,
the previous frame) and returns its fragment of the frame's scene: a dict whose keys are
fields of :class:`twin.schema.Frame` (``{"objects": [...]}``). Later stages may replace a
key an earlier one wrote (lifting refines detection's objects, tracking adds ids).

Stages with memory across frames (trackers) set ``stateful = True`` and implement
``state_dict`` / ``load_state``; the runner checkpoints that state so runs can resume.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar

import numpy as np

from .calib import Calibration


@dataclass
class FrameInput:
    """One frame of a source. Images are decoded on first access, so stages that work
    from files alone (replayed boxes) cost no decoding."""

    index: int
    timestamp: float
    calib: Calibration
    image_path: str | None = None
    ego: dict | None = None  # twin.schema.Ego fields when the source knows its motion
    load_image: Callable[[], np.ndarray] | None = field(default=None, repr=False)
    load_right: Callable[[], np.ndarray] | None = field(default=None, repr=False)
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def image(self) -> np.ndarray:
        """Left (or only) image, BGR uint8 ``(H, W, 3)``."""
        if "image" not in self._cache:
            if self.load_image is None:
                raise RuntimeError(f"frame {self.index} has no image")
            self._cache["image"] = self.load_image()
        return self._cache["image"]

    @property
    def right(self) -> np.ndarray | None:
        """Right image of a rectified stereo pair, or None for mono sources."""
        if self.load_right is None:
            return None
        if "right" not in self._cache:
            self._cache["right"] = self.load_right()
        return self._cache["right"]


@dataclass
class Context:
    """What a stage sees for one frame."""

    frame: FrameInput
    previous: FrameInput | None
    outputs: dict[str, dict]  # fragments of the stages already run on this frame
    # debug(name, image): saved when the run has debug on; pass a function returning the
    # image to skip drawing it otherwise
    debug: Callable[[str, np.ndarray | Callable[[], np.ndarray]], None]
    # save(name, suffix, data): a per-frame side file for the viewers (e.g. a point cloud),
    # listed in the frame's ``files``
    save: Callable[[str, str, bytes], None] = lambda name, suffix, data: None

    @property
    def calib(self) -> Calibration:
        return self.frame.calib

    def get(self, key: str, default: Any = None) -> Any:
        """The latest value of a scene key written by an earlier stage this frame."""
        for frag in reversed(list(self.outputs.values())):
            if key in frag:
                return frag[key]
        return default


@dataclass
class StageConfig:
    """Base of every stage config (a plain dataclass of JSON-able fields)."""


class Stage:
    name: ClassVar[str]
    Config: ClassVar[type[StageConfig]] = StageConfig
    requires: ClassVar[tuple[str, ...]] = ()  # stages that must run first (added when missing)
    after: ClassVar[tuple[str, ...]] = ()  # stages that run first when they are selected
    needs_right: ClassVar[bool] = False
    needs_previous: ClassVar[bool] = False
    stateful: ClassVar[bool] = False

    def __init__(self, config: StageConfig | None = None) -> None:
        self.config = config if config is not None else self.Config()

    @property
    def needs_image(self) -> bool:
        """Whether :meth:`process` reads the image; the runner then decodes it first, so
        decoding counts as I/O, not as the stage's time."""
        return True

    def process(self, ctx: Context) -> dict:
        raise NotImplementedError

    def state_dict(self) -> Any:
        return None

    def load_state(self, state: Any) -> None:
        """Restore :meth:`state_dict`'s value; ``None`` means a fresh start."""

    def config_dict(self) -> dict:
        return dataclasses.asdict(self.config)


def make_config(cls: type[StageConfig], overrides: dict[str, str]) -> StageConfig:
    """A config with ``field=value`` strings parsed to each field's declared type."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values: dict[str, Any] = {}
    for key, raw in overrides.items():
        if key not in fields:
            raise ValueError(f"unknown option '{key}' (options: {', '.join(fields) or 'none'})")
        default = fields[key].default
        kind = type(default) if default is not dataclasses.MISSING else str
        if kind is bool:
            if raw.lower() not in ("1", "0", "true", "false", "yes", "no"):
                raise ValueError(f"option '{key}' takes true/false, got '{raw}'")
            values[key] = raw.lower() in ("1", "true", "yes")
        else:
            try:
                values[key] = kind(raw)
            except ValueError:
                raise ValueError(f"option '{key}' takes a {kind.__name__}, got '{raw}'") from None
    return cls(**values)
