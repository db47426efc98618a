"""Stage state as plain data: what the runner checkpoints so that a run can resume.

A run folder is something people share, so nothing in it may run code when it is read:
checkpoints are JSON, with numpy arrays, tuples, dicts with non-string keys and
dataclasses tagged, and a dataclass is rebuilt only when it is one of the types its
stage declares (``Stage.state_types``). Floats round-trip exactly (Python writes the
shortest repr that reads back to the same double), so a resumed run stays byte-identical.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Iterable

import numpy as np

ARRAY_KINDS = "biuf"  # bool, int, unsigned, float: no object arrays


def encode(obj: Any) -> Any:
    """A JSON-able form of ``obj`` (raises TypeError for anything else)."""
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in ARRAY_KINDS:
            raise TypeError(f"cannot checkpoint an array of dtype {obj.dtype}")
        return {"__array__": obj.dtype.str, "shape": list(obj.shape), "data": obj.ravel().tolist()}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {"__type__": type(obj).__qualname__,
                "fields": {f.name: encode(getattr(obj, f.name)) for f in dataclasses.fields(obj)}}
    if isinstance(obj, tuple):
        return {"__tuple__": [encode(x) for x in obj]}
    if isinstance(obj, list):
        return [encode(x) for x in obj]
    if isinstance(obj, dict):
        if all(isinstance(k, str) and not k.startswith("__") for k in obj):
            return {k: encode(v) for k, v in obj.items()}
        return {"__items__": [[encode(k), encode(v)] for k, v in obj.items()]}
    raise TypeError(f"cannot checkpoint a {type(obj).__name__}")


def decode(doc: Any, types: Iterable[type]) -> Any:
    """The value :func:`encode` made, rebuilding only dataclasses among ``types``;
    ValueError for anything that does not fit."""
    allowed = {t.__qualname__: t for t in types}

    def walk(x: Any) -> Any:
        if x is None or isinstance(x, (bool, int, float, str)):
            return x
        if isinstance(x, list):
            return [walk(v) for v in x]
        if not isinstance(x, dict):
            raise ValueError(f"unexpected {type(x).__name__}")
        if "__array__" in x:
            dtype = np.dtype(str(x["__array__"]))
            if dtype.kind not in ARRAY_KINDS:
                raise ValueError(f"array of dtype {dtype} refused")
            shape = tuple(int(n) for n in x["shape"])
            return np.array(x["data"], dtype).reshape(shape)
        if "__type__" in x:
            cls = allowed.get(x["__type__"])
            if cls is None:
                raise ValueError(f"type '{x['__type__']}' is not one this stage keeps")
            return cls(**{k: walk(v) for k, v in dict(x["fields"]).items()})
        if "__tuple__" in x:
            return tuple(walk(v) for v in x["__tuple__"])
        if "__items__" in x:
            return {_key(walk(k)): walk(v) for k, v in x["__items__"]}
        return {k: walk(v) for k, v in x.items()}

    return walk(doc)


def _key(k: Any) -> Any:
    return tuple(k) if isinstance(k, list) else k
