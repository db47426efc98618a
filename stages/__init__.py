"""Pipeline stages. Each module holds one stage: a dataclass config and a small class
over pure functions (see :mod:`twin.stage`). ``STAGES`` lists those available by name,
in a sensible default order (the runner sorts by declared requirements anyway)."""

from __future__ import annotations

from twin.stage import Stage

from .detect import Detect
from .ego import Ego
from .flow import Flow
from .lamps import Brake, Indicator
from .lanes import Lanes
from .lift import Lift
from .lights import Lights
from .motion import Motion
from .stereo import Stereo
from .track import Track

STAGES: dict[str, type[Stage]] = {s.name: s for s in (Detect, Lift, Track)}
STAGES[Stereo.name] = Stereo
STAGES["lanes"] = Lanes
STAGES[Lights.name] = Lights
STAGES[Brake.name] = Brake
STAGES[Indicator.name] = Indicator
STAGES[Flow.name] = Flow
STAGES[Ego.name] = Ego
STAGES[Motion.name] = Motion
