"""Speed units for display: the one table the viewers and ``twin render`` convert with.

Convention: the scene JSON holds m/s (see :mod:`twin.schema`); only the text shown to a
person is converted. Unit names are those of the ``--units`` option: ``ms`` (m/s, the
default, so labels stay as the golden images have them), ``kmh`` and ``mph``.
"""

from __future__ import annotations

from .errors import InputError

#: option name -> (label shown after the number, factor from m/s)
SPEED_UNITS: dict[str, tuple[str, float]] = {
    "ms": ("m/s", 1.0),
    "kmh": ("km/h", 3.6),
    "mph": ("mph", 3600.0 / 1609.344),  # the international mile, exactly 1609.344 m
}
DEFAULT_UNITS = "ms"


def check_units(units: str) -> str:
    """``units`` when it names a speed unit, else an InputError listing the valid ones."""
    if units not in SPEED_UNITS:
        raise InputError(f"unknown speed unit {units!r} (choose from {', '.join(SPEED_UNITS)})")
    return units


def speed_label(units: str = DEFAULT_UNITS) -> str:
    """What is written after a speed in ``units``: ``"m/s"``, ``"km/h"``, ``"mph"``."""
    return SPEED_UNITS[check_units(units)][0]


def to_units(speed: float, units: str = DEFAULT_UNITS) -> float:
    """``speed`` in m/s expressed in ``units``."""
    return speed * SPEED_UNITS[check_units(units)][1]


def speed_text(speed: float | None, units: str = DEFAULT_UNITS, *, signed: bool = False) -> str:
    """A speed in m/s as text in ``units`` with one decimal, e.g. ``"36.0 km/h"``; ``signed``
    writes the sign of a closing speed; unknown (None) is ``"–"``."""
    if speed is None:
        return "–"
    label, factor = SPEED_UNITS[check_units(units)]
    return f"{speed * factor:{'+' if signed else ''}.1f} {label}"
