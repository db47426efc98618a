"""``twin eval markings --synth-seed S``: road-surface markings against a synthetic truth.

A ``twin synth --markings`` sequence (``--frames``, ``--preset``) runs through the detect,
ego, lanes and markings stages, as a run of a video does: the detector's boxes hide what
lies behind vehicles, the lanes bound the road, and the ego motion estimated from the
images carries the markings' tracks from frame to frame. A true marking
counts where its anchor lies ``--near`` to ``--far`` m ahead and is not hidden: its anchor's
pixel is inside no box of a labelled object standing nearer. A found marking pairs with
the nearest unpaired true one of its kind within ``1 m + 5 %`` of the range along the road
and, across it, within half the true width (stop lines, crosswalks: what shows may be a part)
or 1 m (arrows). Per kind ``<kind>_recall`` and ``<kind>_precision`` (a found marking
near a hidden true one of its kind is neither), ``arrow_accuracy`` (paired arrows with
the right direction) and ``along_err_median`` (m, paired markings' anchor along the road).
A found marking out of that range that pairs no true one in it is not counted either.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from twin.objects import greedy_pairs

HELP = "road markings (stop lines, crosswalks, lane arrows) on a synthetic sequence (--synth-seed S)"
KINDS = ("stop_line", "crosswalk", "arrow")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--synth-seed", type=int, default=0, help="synthetic scene seed (default: %(default)s)")
    p.add_argument("--frames", type=int, default=120, help="frames to render (default: %(default)s)")
    p.add_argument("--preset", choices=("small", "kitti"), default="kitti",
                   help="synthetic image size (default: %(default)s)")
    p.add_argument("--near", type=float, default=5.0, help="nearest true anchor counted, m (default: %(default)s)")
    p.add_argument("--far", type=float, default=25.0, help="farthest true anchor counted, m (default: %(default)s)")
    p.add_argument("--set", action="append", default=[], metavar="STAGE.OPTION=VALUE", help="stage option")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def hidden(camera, marking: dict, objects: list[dict]) -> bool:
    """Whether a marking's anchor is behind a labelled object: inside its box and farther."""
    uv, front = camera.project_ego(np.array([marking["position"]]))
    if not front[0]:
        return True
    u, v = uv[0]
    x = marking["position"][0]
    return any(o["box"]["x1"] <= u <= o["box"]["x2"] and o["box"]["y1"] <= v <= o["box"]["y2"]
               and o["center"][0] < x for o in objects)


def pair_frame(truth: list[dict], found: list[dict]) -> list[tuple[int, int]]:
    """Greedy nearest pairs (truth index, found index) of one kind, by the gates above."""
    closeness = np.full((len(truth), len(found)), -np.inf)
    for i, t in enumerate(truth):
        for j, f in enumerate(found):
            dx = abs(f["position"][0] - t["position"][0])
            dy = abs(f["position"][1] - t["position"][1])
            across = 1.0 if t["kind"] == "arrow" else max(t["width"] / 2, 1.0)
            if dx <= 1.0 + 0.05 * t["position"][0] and dy <= across:
                closeness[i, j] = -(dx + dy)
    return greedy_pairs(closeness, -np.inf)


def score(truths: list[dict], runs: list[dict], camera, near: float, far: float) -> dict:
    n_true = dict.fromkeys(KINDS, 0)
    n_found = dict.fromkeys(KINDS, 0)
    n_pair = dict.fromkeys(KINDS, 0)
    arrows_right = arrows = 0
    along: list[float] = []
    for t_frame, f_frame in zip(truths, runs):
        for kind in KINDS:
            truth = [m for m in t_frame["markings"] if m["kind"] == kind]
            counted = [near <= m["position"][0] <= far and not hidden(camera, m, t_frame["objects"]) for m in truth]
            found = [m for m in f_frame["markings"] if m["kind"] == kind]
            pairs = pair_frame(truth, found)
            paired = {j: i for i, j in pairs}
            for j, f in enumerate(found):
                if j not in paired:
                    n_found[kind] += near <= f["position"][0] <= far
                elif counted[paired[j]]:
                    n_found[kind] += 1
            n_true[kind] += sum(counted)
            for i, j in pairs:
                if not counted[i]:
                    continue  # a true one out of range or behind an object: neither a hit nor false
                n_pair[kind] += 1
                along.append(abs(found[j]["position"][0] - truth[i]["position"][0]))
                if kind == "arrow":
                    arrows += 1
                    arrows_right += found[j]["arrow"] == truth[i]["arrow"]
    out: dict = {}
    for kind in KINDS:
        out[f"{kind}_true"] = n_true[kind]
        out[f"{kind}_recall"] = round(n_pair[kind] / n_true[kind], 4) if n_true[kind] else None
        out[f"{kind}_precision"] = round(n_pair[kind] / n_found[kind], 4) if n_found[kind] else None
    total_t, total_f, total_p = sum(n_true.values()), sum(n_found.values()), sum(n_pair.values())
    out["recall"] = round(total_p / total_t, 4) if total_t else None
    out["precision"] = round(total_p / total_f, 4) if total_f else None
    out["arrow_accuracy"] = round(arrows_right / arrows, 4) if arrows else None
    out["along_err_median"] = round(float(np.median(along)), 3) if along else None
    return out


def run(args: argparse.Namespace) -> dict:
    from twin.cli import build_stages
    from twin.errors import InputError
    from twin.runner import Runner
    from twin.sources import open_source
    from twin.synth import synthesize

    if args.frames < 1:
        raise InputError("--frames must be at least 1")
    if not 0 <= args.near < args.far:
        raise InputError(f"--near {args.near} and --far {args.far}: need 0 <= near < far")
    names = "detect,ego,lanes,markings"
    with tempfile.TemporaryDirectory() as tmp:
        data = synthesize(Path(tmp) / "synth", frames=args.frames, seed=args.synth_seed, preset=args.preset,
                          progress=not args.quiet, markings=True)
        truth = [json.loads(p.read_text()) for p in sorted((data / "truth").glob("*.json"))]
        stages = [s for s in build_stages(names, args.set) if s.name in names.split(",")]
        source = open_source(data)
        source.choose_ego("images")  # as a run does: the ego stage estimates it
        camera = source.frame(0).calib.camera
        summary = Runner(source, Path(tmp) / "run", stages).run(progress=not args.quiet)
        frames = [json.loads(p.read_text()) for p in sorted((Path(tmp) / "run" / "frames").glob("*.json"))]
    metrics = {"data": "synthetic", "seed": args.synth_seed, "frames": len(frames), "preset": args.preset}
    metrics |= score(truth, frames, camera, args.near, args.far)
    metrics["ms_per_frame"] = {k: v["mean_ms"] for k, v in summary.timings.items()}
    return metrics
