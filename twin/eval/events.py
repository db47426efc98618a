"""``twin eval events --synth-seed S``: driver events from the perceived scene against
the same rules applied to the exact scene.

A ``twin synth`` sequence (``--frames``, ``--preset``) is rendered and run through the
stages that events rest on (detect, lift, track, traffic lights, signs, brake, lead,
events; the source's exact ego motion). The **truth** is the events stage run on the
sequence's labelled frames (exact signs, lights, people, vehicles and their brakes; the
lead from the lead stage on the labelled objects), so the evaluation measures
perception, not the rules. Neither side sees lane lines: people and the lead are in the
path by the driven arc.

Per frame and kind, events are paired up to the smaller count; ``event_recall`` is the
share of true events paired, ``event_precision`` the share of called events paired,
``distance_err_median`` the median of ``|d - d_true| / d_true`` over paired events that
have a distance (nearest with nearest). Also per kind: ``<kind>_true``, ``<kind>_recall``,
``<kind>_precision``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np

HELP = "driver events (stop sign, speed limit, bump, red light, pedestrian, lead braking, collision) on a " \
       "synthetic sequence (--synth-seed S) against the rules on its exact scene"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--synth-seed", type=int, default=0, help="synthetic scene seed (default: %(default)s)")
    p.add_argument("--frames", type=int, default=200, help="frames to render (default: %(default)s)")
    p.add_argument("--preset", choices=("small", "kitti"), default="kitti",
                   help="synthetic image size (default: %(default)s)")
    p.add_argument("--set", action="append", default=[], metavar="STAGE.OPTION=VALUE", help="stage option")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def true_events(frames: list[dict], sets: list[str]) -> list[list[dict]]:
    """The events stage run on labelled frames (with the lead found on the labels)."""
    from twin.cli import build_stages
    from twin.stage import Context, FrameInput

    lead, events = [s for s in build_stages("lead,events", sets) if s.name in ("lead", "events")]
    out = []
    for fr in frames:
        scene = {k: fr[k] for k in ("objects", "traffic_lights", "signs", "ego")}
        for name in ("objects", "traffic_lights", "signs"):
            scene[name] = [dict(x, key=i) for i, x in enumerate(scene[name])]
        frame = FrameInput(fr["index"], fr["timestamp"], None, ego=fr["ego"])  # type: ignore[arg-type]
        scene |= lead.process(Context(frame, None, scene))
        out.append(events.process(Context(frame, None, scene))["events"])
    return out


def pair(truth: list[list[dict]], called: list[list[dict]]) -> dict:
    """Recall, precision and relative distance error of per-frame, per-kind pairings."""
    n_true, n_called, n_pair = Counter(), Counter(), Counter()
    errors = []
    for t, c in zip(truth, called):
        kinds = {e["kind"] for e in t} | {e["kind"] for e in c}
        for k in kinds:
            a = sorted((e["distance"] for e in t if e["kind"] == k), key=lambda d: (d is None, d))
            b = sorted((e["distance"] for e in c if e["kind"] == k), key=lambda d: (d is None, d))
            n_true[k] += len(a)
            n_called[k] += len(b)
            n_pair[k] += min(len(a), len(b))
            errors += [abs(y - x) / x for x, y in zip(a, b) if x is not None and y is not None and x > 0]
    total_t, total_c, total_p = sum(n_true.values()), sum(n_called.values()), sum(n_pair.values())
    out = {"event_recall": round(total_p / total_t, 4) if total_t else None,
           "event_precision": round(total_p / total_c, 4) if total_c else None,
           "distance_err_median": round(float(np.median(errors)), 4) if errors else None,
           "true_events": total_t, "called_events": total_c}
    for k in sorted(set(n_true) | set(n_called)):
        out[f"{k}_true"] = n_true[k]
        out[f"{k}_recall"] = round(n_pair[k] / n_true[k], 4) if n_true[k] else None
        out[f"{k}_precision"] = round(n_pair[k] / n_called[k], 4) if n_called[k] else None
    return out


def run(args: argparse.Namespace) -> dict:
    from twin.cli import build_stages
    from twin.runner import Runner
    from twin.sources import open_source
    from twin.synth import synthesize

    names = "detect,lift,track,traffic_lights,signs,brake,lead,events"
    with tempfile.TemporaryDirectory() as tmp:
        data = synthesize(Path(tmp) / "synth", frames=args.frames, seed=args.synth_seed, preset=args.preset,
                          progress=not args.quiet)
        truth = [json.loads(p.read_text()) for p in sorted((data / "truth").glob("*.json"))]
        stages = [s for s in build_stages(names, args.set) if s.name in names.split(",")]
        source = open_source(data)
        summary = Runner(source, Path(tmp) / "run", stages).run(progress=not args.quiet)
        frames = [json.loads(p.read_text()) for p in sorted((Path(tmp) / "run" / "frames").glob("*.json"))]
    sets = [s for s in args.set if s.split(".")[0] in ("lead", "events")]
    metrics = {"data": "synthetic", "seed": args.synth_seed, "frames": len(frames), "preset": args.preset}
    metrics |= pair(true_events(truth, sets), [f["events"] for f in frames])
    metrics["ms_per_frame"] = {k: v["mean_ms"] for k, v in summary.timings.items()}
    return metrics
