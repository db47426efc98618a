"""The bundled networks (NanoDet, CenterNet, MoveNet; a YOLO ONNX of the user's), each a small
class over an onnxruntime session of a model whose sha256 its provenance file checks."""

from __future__ import annotations

from typing import Callable, TypeVar

from twin.errors import InputError

T = TypeVar("T")


def opened(make: Callable[[], T]) -> T:
    """The network ``make()`` opens; a model file that is missing or not the one its
    provenance names is one clear error line, not a traceback."""
    try:
        return make()
    except (FileNotFoundError, ValueError) as e:
        raise InputError(str(e)) from None
