"""Evaluations (``twin eval NAME``). Each module defines ``HELP``, ``add_arguments(parser)``
and ``run(args) -> dict``; the CLI prints the returned metrics as one JSON object on the
last stdout line. Modules keep heavy imports inside their functions so ``twin --help``
stays fast."""

from __future__ import annotations

import importlib
from types import ModuleType

EVALUATIONS: dict[str, str] = {
    "objects": "twin.eval.objects",
    "stereo": "twin.eval.stereo",
    "depth": "twin.eval.depth",
    "tracking": "twin.eval.tracking",
    "motion": "twin.eval.motion",
    "ego": "twin.eval.ego",
    "lanes": "twin.eval.lanes",
    "lane-stability": "twin.eval.lane_stability",
    "traffic-lights": "twin.eval.lights",
    "lights": "twin.eval.lights",
    "signs": "twin.eval.signs",
    "events": "twin.eval.events",
    "markings": "twin.eval.markings",
    "pose": "twin.eval.pose",
    "roadside": "twin.eval.roadside",
}
"""Evaluation name -> module path."""


def load(name: str) -> ModuleType:
    return importlib.import_module(EVALUATIONS[name])
