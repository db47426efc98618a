"""Pipeline stages. Each module holds one stage: a dataclass config and a small class
over pure functions (see :mod:`twin.stage`). ``STAGES`` lists those available by name."""

from __future__ import annotations

from twin.stage import Stage

STAGES: dict[str, type[Stage]] = {}
