"""``twin eval traffic-lights DATA_DIR``: traffic-light colour on labelled crops, and
``twin eval lights --synth-seed S``: brake, indicator and traffic-light states along a
synthetic sequence.

**Crops** (``traffic-lights``): ``DATA_DIR/{red,yellow,green}/*.{jpg,png}``, one light per
image, the folder naming the lit lamp's colour. Each crop goes through the traffic-light
stage's single-crop classifier (:func:`twin.stages.traffic_lights.classify_crop`: lamp position
confirmed by hue, no temporal smoothing). Metrics: ``accuracy``, ``recall_red``,
``recall_yellow``, ``recall_green``, ``red_as_green`` (red lights called green: the
dangerous mistake, a count), ``unknown`` (crops read as showing no lit lamp, counted as
wrong), ``confusion`` (truth -> predicted -> count) and ``ms_per_crop``.

**Synthetic** (``lights``): renders ``--frames`` frames of ``twin synth`` seed
``--synth-seed`` (or reuses ``--synth-dir``) and runs the ``traffic_lights``, ``brake``
and ``indicator`` stages frame by frame. The evaluation measures the lamp heuristics,
not the detector or the tracker, so the stages get the ground truth's boxes: vehicles
as tracked objects built directly from the truth (class, box, truth track id, heading),
traffic lights as detections without ids (the traffic-light stage associates them
itself, as it does with the detector's). Counted, per frame after a 1 s warm-up of both
the sequence and the object (``--warmup``; a vehicle's starts when it is first counted,
i.e. its lamps first in view):

- vehicles (car, truck, bus) whose box is not truncated, at least ``--min-height`` px
  tall, with both lamp regions (:data:`twin.stages.lamp_signals.REGIONS`) at least 75 %
  uncovered by nearer truth boxes (the lamps must be visible):
  ``brake_accuracy`` (on/off), ``indicator_accuracy`` (none/left/right/hazard);
- traffic lights at least 8 px tall and not cut by the image border (the cut part may
  hold the lit lamp): ``traffic_light_accuracy`` (state).

Also the counts and the mean ms per object of each stage (``ms_per_object``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from twin.errors import InputError
from twin.objects import box_array
from twin.vocab import VEHICLES

HELP = ("traffic-light colour on labelled crops (traffic-lights DATA_DIR: red/ yellow/ green/), or brake, "
        "indicator and traffic-light states on a synthetic sequence (lights --synth-seed S)")
COLOURS = ("red", "yellow", "green")
IMAGE_EXT = {".jpg", ".jpeg", ".png", ".bmp"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data_dir", nargs="?", help="traffic-lights: folder with red/ yellow/ green/ crops")
    p.add_argument("--set", action="append", default=[], metavar="[STAGE.]OPTION=VALUE",
                   help="stage option (traffic_lights., brake., indicator.; without a stage: traffic_lights)")
    p.add_argument("--limit", type=int, help="traffic-lights: evaluate only the first N crops of each colour")
    p.add_argument("--synth-seed", type=int, default=0, help="lights: synthetic scene seed (default: %(default)s)")
    p.add_argument("--frames", type=int, default=60, help="lights: frames to render (default: %(default)s)")
    p.add_argument("--preset", choices=("small", "kitti"), default="small",
                   help="lights: synthetic image size (default: %(default)s)")
    p.add_argument("--synth-dir", help="lights: evaluate this existing 'twin synth' folder instead of rendering")
    p.add_argument("--warmup", type=float, default=1.0, help="lights: seconds not counted (default: %(default)s)")
    p.add_argument("--min-height", type=float, default=16.0,
                   help="lights: smallest vehicle box counted, px (default: %(default)s)")


def _configs(sets: list[str]) -> dict:
    from twin.stage import make_config
    from twin.stages.brake import BrakeConfig
    from twin.stages.indicator import IndicatorConfig
    from twin.stages.traffic_lights import TrafficLightsConfig

    classes = {"traffic_lights": TrafficLightsConfig, "brake": BrakeConfig, "indicator": IndicatorConfig}
    values: dict[str, dict[str, str]] = {k: {} for k in classes}
    for item in sets:
        if "=" not in item:
            raise InputError(f"--set takes [STAGE.]OPTION=VALUE, got '{item}'")
        key, value = item.split("=", 1)
        stage, _, option = key.rpartition(".")
        stage = stage or "traffic_lights"
        if stage not in classes:
            raise InputError(f"--set: unknown stage '{stage}' (traffic_lights, brake, indicator)")
        values[stage][option] = value
    try:
        return {k: make_config(cls, values[k]) for k, cls in classes.items()}
    except ValueError as e:
        raise InputError(f"--set: {e}") from None


# ----------------------------------------------------------------------------- crops


def list_crops(root: Path, limit: int | None = None) -> list[tuple[Path, str]]:
    """``(path, colour)`` of the crops under ``root/{red,yellow,green}/``."""
    if not root.is_dir():
        raise InputError(f"traffic-light crops folder not found: {root}")
    items = []
    for colour in COLOURS:
        folder = root / colour
        if not folder.is_dir():
            continue
        files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXT)
        items += [(p, colour) for p in files[:limit]]
    if not items:
        raise InputError(f"{root} holds no crops in red/, yellow/ or green/")
    return items


def crop_metrics(truth: list[str], pred: list[str]) -> dict:
    """Accuracy, per-colour recall, red taken for green, and the confusion matrix."""
    labels = list(COLOURS) + ["unknown"]
    confusion = {t: {p: 0 for p in labels} for t in COLOURS}
    for t, p in zip(truth, pred):
        confusion[t][p if p in labels else "unknown"] += 1
    n = len(truth)
    out = {"n": n, "accuracy": round(sum(t == p for t, p in zip(truth, pred)) / max(n, 1), 4)}
    for c in COLOURS:
        total = sum(confusion[c].values())
        out[f"n_{c}"] = total
        out[f"recall_{c}"] = round(confusion[c][c] / total, 4) if total else None
    out["red_as_green"] = confusion["red"]["green"]
    out["unknown"] = sum(confusion[c]["unknown"] for c in COLOURS)
    out["confusion"] = confusion
    return out


def evaluate_crops(root: Path, sets: list[str], limit: int | None = None) -> dict:
    import time

    from twin.sources import read_image
    from twin.stages.traffic_lights import classify_crop

    cfg = _configs(sets)["traffic_lights"]
    items = list_crops(root, limit)
    truth, pred = [], []
    seconds = 0.0
    for path, colour in items:
        image = read_image(path)
        t0 = time.perf_counter()
        reading = classify_crop(image, cfg)
        seconds += time.perf_counter() - t0
        truth.append(colour)
        pred.append(reading.state)
    out = crop_metrics(truth, pred)
    out["ms_per_crop"] = round(1e3 * seconds / len(items), 4)
    return out


# ----------------------------------------------------------------------------- synthetic


def visible_fraction(box, nearer: list, region: tuple[float, float, float, float] = (0.0, 1.0, 0.3, 0.8)) -> float:
    """Share of a region of a box (fractions ``x0, x1, y0, y1`` of it) not covered by the
    nearer boxes."""
    import numpy as np

    x1, y1, x2, y2 = box
    w, h = x2 - x1, y2 - y1
    xs = np.linspace(x1 + region[0] * w, x1 + region[1] * w, 12)
    ys = np.linspace(y1 + region[2] * h, y1 + region[3] * h, 12)
    gx, gy = np.meshgrid(xs, ys)
    covered = np.zeros(gx.shape, bool)
    for a in nearer:
        covered |= (gx >= a[0]) & (gx <= a[2]) & (gy >= a[1]) & (gy <= a[3])
    return 1.0 - float(covered.mean())


def vehicle_targets(frame: dict, min_height: float) -> dict[int, dict]:
    """Truth vehicles of a frame whose rear lamps are visible enough to count: both lamp
    regions at least 75 % uncovered by nearer truth boxes."""
    import math

    from twin.stages.lamp_signals import REGIONS

    vehicles = {}
    objs = [o for o in frame["objects"] if o.get("box")]
    rng = {id(o): math.hypot(*o["center"][:2]) if o.get("center") else 1e9 for o in objs}
    for o in objs:
        if o["cls"] not in VEHICLES or o.get("truncated"):
            continue
        b = box_array(o["box"])
        if b[3] - b[1] < min_height:
            continue
        nearer = [box_array(p["box"]) for p in objs if p is not o and rng[id(p)] < rng[id(o)]]
        if min(visible_fraction(b, nearer, REGIONS[k]) for k in ("left", "right")) < 0.75:
            continue
        vehicles[o["track_id"]] = o
    return vehicles


def evaluate_synthetic(folder: Path, sets: list[str], warmup: float = 1.0, min_height: float = 16.0) -> dict:
    import json
    import time

    from twin.sources import open_source
    from twin.plan import merge_fragment
    from twin.stage import Context
    from twin.stages.brake import Brake
    from twin.stages.indicator import Indicator
    from twin.stages.traffic_lights import TrafficLights

    cfgs = _configs(sets)
    src = open_source(folder)
    truth_dir = folder / "truth"
    lights = TrafficLights(cfgs["traffic_lights"])
    brake, indicator = Brake(cfgs["brake"]), Indicator(cfgs["indicator"])
    first_seen: dict[tuple[str, int], float] = {}
    counts = {"brake": [0, 0], "indicator": [0, 0], "light": [0, 0]}
    ms = {"traffic_lights": [0.0, 0], "brake": [0.0, 0], "indicator": [0.0, 0]}
    indicator_confusion: dict[str, dict[str, int]] = {}
    for i in range(len(src)):
        frame = src.frame(i)
        truth = json.loads((truth_dir / f"{Path(frame.image_path).stem}.json").read_text())
        t = float(truth["timestamp"])
        objects = [{"track_id": o["track_id"], "cls": o["cls"], "score": 1.0, "box": o["box"],
                    "truncated": o["truncated"], "center": o["center"], "yaw": o["yaw"]}
                   for o in truth["objects"] if o.get("box")]
        detected_lights = [{"score": 1.0, "box": x["box"]} for x in truth["traffic_lights"] if x.get("box")]
        # the truth stands in for detection and tracking
        scene = Context(frame, None, {"objects": objects, "traffic_lights": detected_lights}).scene
        H, W = frame.image.shape[:2]  # decoded before the stages are timed
        for stage in (lights, brake, indicator):
            ctx = Context(frame, None, scene)
            t0 = time.perf_counter()
            frag = stage.process(ctx)
            dt = time.perf_counter() - t0
            merge_fragment(scene, stage, frag)
            ms[stage.name][0] += dt
            ms[stage.name][1] += len(frag.get("traffic_lights" if stage is lights else "objects", []))
        targets = vehicle_targets(truth, min_height)
        for tid in targets:  # a vehicle's warm-up starts when its lamps are first in view
            first_seen.setdefault(("obj", tid), t)
        for x in truth["traffic_lights"]:
            first_seen.setdefault(("light", x["track_id"]), t)
        if t < warmup - 1e-6:
            continue
        pred = {o["track_id"]: o for o in scene["objects"]}
        for tid, o in targets.items():
            if t - first_seen[("obj", tid)] < warmup - 1e-6:
                continue
            p = pred[tid]
            for key, ck in (("brake", "brake"), ("indicator", "indicator")):
                counts[ck][0] += p.get(key) == o[key]
                counts[ck][1] += 1
            row = indicator_confusion.setdefault(o["indicator"], {})
            row[p.get("indicator", "unknown")] = row.get(p.get("indicator", "unknown"), 0) + 1
        # traffic lights: the stage keeps the detections' order
        boxed = [x for x in truth["traffic_lights"] if x.get("box")]
        for x, p in zip(boxed, scene["traffic_lights"]):
            b = x["box"]
            cut = b["x1"] <= 1 or b["y1"] <= 1 or b["x2"] >= W - 2 or b["y2"] >= H - 2
            if b["y2"] - b["y1"] < 8 or cut or t - first_seen[("light", x["track_id"])] < warmup - 1e-6:
                continue
            counts["light"][0] += p["state"] == x["state"]
            counts["light"][1] += 1

    def acc(k):
        ok, n = counts[k]
        return round(ok / n, 4) if n else None

    return {"frames": len(src), "brake_accuracy": acc("brake"), "indicator_accuracy": acc("indicator"),
            "traffic_light_accuracy": acc("light"), "n_vehicles": counts["brake"][1],
            "n_traffic_lights": counts["light"][1], "indicator_confusion": indicator_confusion,
            "ms_per_object": {k: round(1e3 * v[0] / v[1], 4) if v[1] else None for k, v in ms.items()}}


def run(args: argparse.Namespace) -> dict:
    which = getattr(args, "evaluation", None)
    if which == "traffic-lights" or (which is None and args.data_dir):
        if not args.data_dir:
            raise InputError("traffic-lights needs DATA_DIR (a folder with red/ yellow/ green/ crops)")
        if args.limit is not None and args.limit < 1:
            raise InputError("--limit must be at least 1")
        return evaluate_crops(Path(args.data_dir), args.set, args.limit)
    if args.data_dir:  # lights reads a synthetic sequence, never a folder it would silently ignore
        raise InputError(f"'twin eval lights' takes no DATA_DIR (got {args.data_dir}): it evaluates a synthetic "
                         "sequence (--synth-seed S, or --synth-dir DIR); traffic-light crops: 'twin eval "
                         "traffic-lights DIR'")
    if args.synth_dir:
        folder = Path(args.synth_dir)
        if not (folder / "truth").is_dir():
            raise InputError(f"{folder} is not a 'twin synth' folder (no truth/)")
        return evaluate_synthetic(folder, args.set, args.warmup, args.min_height)
    if args.frames < 1:
        raise InputError("--frames must be at least 1")
    import tempfile

    from twin.synth import synthesize

    with tempfile.TemporaryDirectory(prefix="twin-lights-") as tmp:
        folder = synthesize(Path(tmp) / "synth", frames=args.frames, seed=args.synth_seed, preset=args.preset)
        out = evaluate_synthetic(folder, args.set, args.warmup, args.min_height)
    out["seed"] = args.synth_seed
    return out
