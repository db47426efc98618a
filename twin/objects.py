"""One frame's objects as a columnar table, and the box operations beside it.

In the spirit of supervision's ``Detections``: the columns every stage works on are
arrays (``xyxy (N, 4)``, ``cls (N,)``, ``score (N,)``), the other scene fields of an
object (``center``, ``track_id``, ``brake``, ...) are per-field columns in
:attr:`Objects.fields`, ``None`` where a row has no value.

Each row has a **key**, its index in the frame's ``objects`` list as the detection stage
created it. Keys never change within a frame: a stage that adds a field to some objects
returns rows ``{"key": k, field: value}`` (:func:`rows`), and the runner puts them where
they belong; nobody matches objects by their coordinates.

Convention: boxes are image pixels ``(x1, y1, x2, y2)``, x right, y down; in the scene
JSON a box is ``{"x1": .., "y1": .., "x2": .., "y2": ..}`` (:func:`box_dict`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

import numpy as np

BOX_KEYS = ("x1", "y1", "x2", "y2")
#: the columns held as arrays; everything else an object carries goes to ``fields``
CORE = ("key", "box", "cls", "score")


# ----------------------------------------------------------------------------- boxes


def box_area(x: np.ndarray) -> np.ndarray:
    """Areas of xyxy boxes ``(..., 4)``."""
    return (x[..., 2] - x[..., 0]) * (x[..., 3] - x[..., 1])


def box_intersection(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise intersection areas ``(N, M)`` of ``(N, 4)`` and ``(M, 4)`` xyxy boxes."""
    a, b = np.asarray(a, np.float64).reshape(-1, 1, 4), np.asarray(b, np.float64).reshape(1, -1, 4)
    w = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
    h = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
    return w * h


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU ``(N, M)`` of ``(N, 4)`` and ``(M, 4)`` xyxy boxes."""
    a, b = np.asarray(a, np.float64).reshape(-1, 4), np.asarray(b, np.float64).reshape(-1, 4)
    inter = box_intersection(a, b)
    return inter / np.maximum(box_area(a)[:, None] + box_area(b)[None, :] - inter, 1e-9)


def greedy_pairs(iou: np.ndarray, min_iou: float) -> list[tuple[int, int]]:
    """One-to-one pairs ``(i, j)`` of the rows and columns of a pairwise IoU matrix
    ``(N, M)``, best overlap first, each at least ``min_iou`` (the evaluations' matching of
    found boxes to labelled ones). Any score that ranks pairs will do (minus a distance);
    a pair scored -inf never pairs."""
    iou = np.asarray(iou, np.float64)
    used_i, used_j, out = set(), set(), []
    for i, j in zip(*np.unravel_index(np.argsort(-iou, axis=None, kind="stable"), iou.shape)):
        if iou[i, j] < min_iou or iou[i, j] == -np.inf:
            break
        if i not in used_i and j not in used_j:
            used_i.add(i), used_j.add(j)
            out.append((int(i), int(j)))
    return out


def box_containment(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise share ``(N, M)`` of each ``a`` box's area lying inside each ``b`` box."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    return box_intersection(a, b) / np.maximum(box_area(a), 1e-9)[:, None]


def box_array(box: dict | None) -> np.ndarray:
    """A scene box dict as ``(4,)`` xyxy; NaN for a missing box."""
    if box is None:
        return np.full(4, np.nan)
    return np.array([box[k] for k in BOX_KEYS], np.float64)


def boxes_of(items: Iterable[dict]) -> np.ndarray:
    """The ``box`` of each scene item (object, light, sign) as ``(N, 4)`` xyxy, NaN rows
    where an item has no box."""
    return np.array([box_array(x.get("box")) for x in items], np.float64).reshape(-1, 4)


def box_dict(xyxy: Sequence[float], decimals: int = 2) -> dict[str, float]:
    """A ``(4,)`` xyxy box as the scene's dict, rounded to ``decimals``."""
    return {k: round(float(v), decimals) for k, v in zip(BOX_KEYS, xyxy)}


# ----------------------------------------------------------------------------- table


@dataclass(frozen=True)
class Objects:
    """Columnar objects of one frame.

    ``key (N,)`` int, ``xyxy (N, 4)`` float64 px (NaN where an item has no box), ``cls
    (N,)`` str, ``score (N,)`` float64 in [0, 1]; ``fields`` maps every other scene field to
    a list of N values (``None`` where unset)."""

    xyxy: np.ndarray
    cls: np.ndarray
    score: np.ndarray
    key: np.ndarray
    fields: dict[str, list] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.key)
        if self.xyxy.shape != (n, 4) or self.cls.shape != (n,) or self.score.shape != (n,):
            raise ValueError(f"Objects columns disagree: key {self.key.shape}, xyxy {self.xyxy.shape}, "
                             f"cls {self.cls.shape}, score {self.score.shape}")
        for name, col in self.fields.items():
            if len(col) != n:
                raise ValueError(f"Objects field '{name}' has {len(col)} values for {n} rows")

    @classmethod
    def create(cls, xyxy: np.ndarray, score: Sequence[float], classes: Sequence[str],
               key: Sequence[int] | None = None, **fields: list) -> Objects:
        xyxy = np.asarray(xyxy, np.float64).reshape(-1, 4)
        n = len(xyxy)
        keys = np.arange(n) if key is None else np.asarray(key, np.int64).reshape(-1)
        return cls(xyxy, np.asarray(list(classes), dtype=object).reshape(-1),
                   np.asarray(score, np.float64).reshape(-1), keys, {k: list(v) for k, v in fields.items()})

    @classmethod
    def empty(cls) -> Objects:
        return cls.create(np.zeros((0, 4)), [], [])

    @classmethod
    def from_rows(cls, rows: Sequence[dict], default_class: str = "unknown") -> Objects:
        """The table of scene items (dicts with ``box``, ``cls``, ``score``, other fields);
        a row's ``key`` is kept, else it is its index."""
        names = sorted({k for r in rows for k in r} - set(CORE))
        return cls.create(boxes_of(rows), [r.get("score", 1.0) for r in rows],
                          [r.get("cls", default_class) for r in rows],
                          [r.get("key", i) for i, r in enumerate(rows)],
                          **{k: [r.get(k) for r in rows] for k in names})

    def __len__(self) -> int:
        return len(self.key)

    def __getitem__(self, index) -> Objects:
        """Rows selected by a boolean mask or an index array (keys kept)."""
        idx = np.arange(len(self))[index]
        idx = np.atleast_1d(idx)
        return Objects(self.xyxy[idx], self.cls[idx], self.score[idx], self.key[idx],
                       {k: [v[i] for i in idx] for k, v in self.fields.items()})

    def column(self, name: str, default: Any = None) -> list:
        """Values of a field, ``default`` where unset."""
        col = self.fields.get(name)
        if col is None:
            return [default] * len(self)
        return [default if v is None else v for v in col]

    def array(self, name: str, width: int | None = None) -> np.ndarray:
        """A numeric field as float64 ``(N,)`` or ``(N, width)``, NaN where unset."""
        nan = np.nan if width is None else [np.nan] * width
        return np.array(self.column(name, nan), np.float64).reshape((len(self),) if width is None else (-1, width))

    def flag(self, name: str) -> np.ndarray:
        """A boolean field as ``(N,)`` bool, False where unset."""
        return np.array(self.column(name, False), bool).reshape(-1)

    def of_class(self, classes: Iterable[str]) -> np.ndarray:
        """``(N,)`` bool: rows whose class is one of ``classes``."""
        return np.isin(self.cls.astype(str), list(classes)) if len(self) else np.zeros(0, bool)

    def has(self, name: str) -> np.ndarray:
        """``(N,)`` bool: rows where field ``name`` is set (``box`` for a box)."""
        if name == "box":
            return np.isfinite(self.xyxy).all(axis=1)
        return np.array([v is not None for v in self.column(name)], bool).reshape(-1)

    def to_rows(self, with_key: bool = True) -> list[dict]:
        """Scene dicts (``box`` as the scene's dict, unset fields left out)."""
        out = []
        for i in range(len(self)):
            r: dict[str, Any] = {"key": int(self.key[i])} if with_key else {}
            r["cls"] = str(self.cls[i])
            r["score"] = float(self.score[i])
            if np.isfinite(self.xyxy[i]).all():
                r["box"] = box_dict(self.xyxy[i], 6)
            r.update({k: v[i] for k, v in self.fields.items() if v[i] is not None})
            out.append(r)
        return out


def rows(keys: Iterable[int], **columns: Sequence) -> list[dict]:
    """A stage's fragment of a keyed collection: one ``{"key": k, name: value, ...}`` per
    key, a column's ``None`` values left out (the field stays unset for that row)."""
    keys = [int(k) for k in keys]
    for name, col in columns.items():
        if len(col) != len(keys):
            raise ValueError(f"column '{name}' has {len(col)} values for {len(keys)} keys")
    out = []
    for i, k in enumerate(keys):
        r = {"key": k}
        r.update({name: col[i] for name, col in columns.items() if col[i] is not None})
        out.append(r)
    return out
