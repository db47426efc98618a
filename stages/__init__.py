"""Pipeline stages. Each module holds one stage: a dataclass config and a small class
over pure functions (see :mod:`twin.stage`); the other modules here (``box_carry``, ``box_depth``,
``box_flow``, ``cone_proposals``, ``draw``, ``lamp_signals``, ``lanes_geometry``, ``road_align``,
``sign_proposals``, ``detectors``) are their helpers and hold no stage. ``STAGES`` lists the stages by name, in a sensible default order (the runner
sorts them by what they declare anyway)."""

from __future__ import annotations

from twin.plan import check_declarations
from twin.stage import Stage

from .brake import Brake
from .detect import Detect
from .ego import Ego
from .events import Events
from .flow import Flow
from .indicator import Indicator
from .lanes import Lanes
from .lead import Lead
from .lift import Lift
from .markings import Markings
from .motion import Motion
from .pose import Pose
from .signs import Signs
from .stereo import Stereo
from .track import Track
from .traffic_lights import TrafficLights

STAGES: dict[str, type[Stage]] = {s.name: s for s in (Detect, Lift, Track, Stereo, Lanes, Markings, TrafficLights, Signs,
                                                        Brake, Indicator, Pose, Flow, Ego, Motion, Lead, Events)}
for _stage in STAGES.values():
    check_declarations(_stage)
