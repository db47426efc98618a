"""``twin eval motion`` (moving / parked / stopped per object) and ``twin eval ego`` (metric
ego speed and yaw rate).

**motion**, two kinds of data:

- ``--synth-seed S``: a ``twin synth`` sequence rendered on the fly with exact labels. Its
  labelled boxes are replayed through lifting, stereo (``--no-stereo``: left images only),
  tracking, flow and the motion stage (the source's exact ego motion, or with
  ``--estimate-ego`` the ego stage's estimate: stereo odometry, or with ``--no-stereo``
  the road's homography from the left images);
  ``state_accuracy`` is the fraction of labelled vehicles and people, per object per
  frame after the first second, whose state (moving / parked / stopped) is exactly the
  label's ("unknown" counts as wrong).
- ``DATA_DIR --boxes gt``: the KITTI tracking layout (label_02/, calib/, oxts/). Labelled
  boxes are replayed through lifting, tracking and the motion stage with the OXTS ego
  motion (no images, so no flow: the state comes from the track alone). Ground truth is
  the world speed differentiated from the labelled positions carried into a world frame
  dead-reckoned from OXTS (the helpers of :mod:`twin.eval.tracking`): moving when it
  exceeds 0.5 m/s; cars (Car, Van) within ``--max-range`` count, as in ``twin eval
  tracking``. ``state_accuracy`` is over objects with a state (``state_coverage`` says
  how many have one); ``tracker_state_accuracy`` is the tracking stage's own state on the
  same objects. KITTI frames are ``--frame-interval`` apart (0.1036 s, as the odometry
  layout's ``times.txt`` shows, not 0.1 s: at 0.1 s a parked car seems to drift backwards
  at 3.6 % of the ego speed, which crosses 0.5 m/s from 14 m/s on).

**ego**: a KITTI odometry sequence (``image_2/``, ``image_3/``, ``calib.txt``,
``times.txt``, ``../../poses/NN.txt``), or a folder of them, or ``--synth-seed S``. The
source's ego motion is withheld, the ego stage estimates it from the images (stereo
visual odometry, or ``--method mono`` for the left images only), and the
estimate is compared per frame with the poses': ``ego_speed_err_median`` (m/s),
``yaw_rate_err_median`` (rad/s).

Both evaluations live in this module; :mod:`twin.eval.ego` names the second for the
evaluation registry.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from twin.kitti import FRAME_INTERVAL
from twin.objects import box_array, boxes_of

HELP = "moving/parked/stopped accuracy: synthetic (--synth-seed) or the KITTI tracking layout (--boxes gt)"
WARMUP = 1.0  # s


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data_dir", nargs="?", help="KITTI tracking folder with label_02/, calib/, oxts/ (e.g. .../training)")
    p.add_argument("--synth-seed", type=int, help="evaluate on a synthetic sequence of this seed instead")
    p.add_argument("--frames", type=int, default=90, help="synthetic frames (default: %(default)s)")
    p.add_argument("--preset", choices=("small", "kitti"), default="small", help="synthetic image size (default: %(default)s)")
    p.add_argument("--estimate-ego", action="store_true",
                   help="synthetic: withhold the exact ego motion, estimate it (ego stage; mono with --no-stereo)")
    p.add_argument("--no-flow", action="store_true", help="synthetic: classify from the tracks alone")
    p.add_argument("--no-stereo", action="store_true", help="synthetic: the left images alone (no stereo stage)")
    p.add_argument("--boxes", choices=("gt",), default="gt", help="replay the labelled boxes (default)")
    p.add_argument("--sequences", help="KITTI: comma-separated sequence ids (default: all labelled)")
    p.add_argument("--max-range", type=float, default=40.0, help="KITTI: metres (default: %(default)s)")
    p.add_argument("--frame-interval", type=float, default=FRAME_INTERVAL,
                   help="KITTI: seconds between frames (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> dict:
    from twin.errors import InputError

    if args.synth_seed is not None:
        return run_synthetic(args)
    if not args.data_dir:
        raise InputError("give a KITTI tracking DATA_DIR or --synth-seed S")
    return run_kitti(args)


# ----------------------------------------------------------------------------- helpers


def _timings(summary, into: dict[str, list[float]]) -> None:
    for k, v in summary.timings.items():
        into.setdefault(k, []).append(v["mean_ms"])


def _box_match(objs: list[dict], box, tol: float = 0.02) -> dict | None:
    """The output object whose box is the replayed ``box`` (rounded to 0.01 px by detection)."""
    if not objs:
        return None
    d = np.abs(boxes_of(objs) - np.asarray(box, np.float64)).max(axis=1)
    j = int(np.argmin(d))
    return objs[j] if d[j] <= tol else None


def _read_frames(folder: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))]


def gt_velocity_fit(track: dict[int, np.ndarray], frame: int, half: int = 5, dt: float = 0.1) -> np.ndarray | None:
    """World velocity by a least-squares line through up to ``half`` frames each side
    (a 1 s window: far less label noise than a central difference)."""
    ts = [k for k in range(frame - half, frame + half + 1) if k in track]
    if frame not in track or len(ts) < 5 or min(ts) >= frame or max(ts) <= frame:
        return None
    tt = (np.array(ts, np.float64) - np.mean(ts)) * dt
    P = np.array([track[k] for k in ts])
    return (tt[:, None] * (P - P.mean(axis=0))).sum(axis=0) / (tt**2).sum()


# ----------------------------------------------------------------------------- synthetic


def run_synthetic(args: argparse.Namespace) -> dict:
    from twin.runner import Runner
    from twin.sources import open_source
    from twin.stages.detect import Detect, DetectConfig
    from twin.stages.ego import Ego, EgoConfig
    from twin.stages.flow import Flow
    from twin.stages.lift import Lift
    from twin.stages.motion import Motion
    from twin.stages.stereo import Stereo
    from twin.stages.track import Track
    from twin.synth import synthesize

    with tempfile.TemporaryDirectory() as tmp:
        data = synthesize(Path(tmp) / "synth", frames=args.frames, seed=args.synth_seed, preset=args.preset,
                          progress=not args.quiet)
        truth = _read_frames(data / "truth")
        boxes = Path(tmp) / "boxes.jsonl"
        with boxes.open("w") as f:
            for fr in truth:
                for o in fr["objects"]:
                    b = o["box"]
                    f.write(json.dumps({"frame": fr["index"], "cls": o["cls"], "score": 1.0,
                                        "box": box_array(b).tolist()}) + "\n")
        source = open_source(data)
        stages = [Detect(DetectConfig(backend="files", boxes=str(boxes), min_height=0.0)), Lift(), Track(), Motion()]
        if not args.no_flow:
            stages.append(Flow())
        if not args.no_stereo:
            stages.append(Stereo())
        if args.estimate_ego:  # from the left images alone with --no-stereo
            source.ego = None
            stages.append(Ego(EgoConfig(method="mono" if args.no_stereo else "auto")))
        summary = Runner(source, Path(tmp) / "run", stages).run(progress=not args.quiet)
        frames = _read_frames(Path(tmp) / "run" / "frames")

    first_seen: dict[int, float] = {}
    n = ok = unknown = binary_ok = 0
    by_state: dict[str, list[int]] = {}
    ego_err = []
    for tf, fr in zip(truth, frames):
        t = tf["timestamp"]
        if args.estimate_ego and fr["ego"].get("speed") is not None:
            ego_err.append(abs(fr["ego"]["speed"] - tf["ego"]["speed"]))
        for lb in tf["objects"]:
            first_seen.setdefault(lb["track_id"], t)
            if t < WARMUP or lb["motion"] == "unknown":
                continue
            b = lb["box"]
            o = _box_match(fr["objects"], box_array(b))
            got = o["motion"] if o is not None else "unknown"
            n += 1
            good = got == lb["motion"]
            ok += good
            unknown += got == "unknown"
            binary_ok += (got == "moving") == (lb["motion"] == "moving")
            by_state.setdefault(lb["motion"], [0, 0])
            by_state[lb["motion"]][0] += 1
            by_state[lb["motion"]][1] += good
    # objects tracked for at least the warm-up (a new object needs history)
    out = {
        "data": "synthetic", "seed": args.synth_seed, "frames": len(frames), "preset": args.preset,
        "ego": "estimated" if args.estimate_ego else "source", "flow": not args.no_flow, "stereo": not args.no_stereo,
        "state_accuracy": ok / n if n else None, "state_count": n,
        "moving_accuracy": binary_ok / n if n else None, "unknown": unknown,
        "state_accuracy_by_label": {k: round(v[1] / v[0], 4) for k, v in sorted(by_state.items())},
        "ms_per_frame": {k: v["mean_ms"] for k, v in summary.timings.items()},
    }
    if ego_err:
        out["ego_speed_err_median"] = float(np.median(ego_err))
    return out


# ----------------------------------------------------------------------------- KITTI tracking


def run_kitti(args: argparse.Namespace) -> dict:
    from twin.errors import InputError
    from twin.eval.tracking import ego_poses, gt_velocity, gt_world_tracks
    from twin.kitti import read_tracking_labels
    from twin.runner import Runner
    from twin.sources import TrackingLabelsSource
    from twin.stages.detect import Detect, DetectConfig
    from twin.stages.lift import Lift
    from twin.stages.motion import Motion
    from twin.stages.track import Track
    from twin.eval import tracking

    root = Path(args.data_dir)
    seqs = tracking.sequences(root, args.sequences)
    dt = float(args.frame_interval)
    if not dt > 0:
        raise InputError("--frame-interval must be positive")
    k = dt / tracking.DT  # the tracking helpers integrate at their DT: scale the ego rates to ours
    n = ok = ok_fit = n_fit = tracker_ok = tracker_n = undecided = 0
    per_seq: dict[str, float] = {}
    timings: dict[str, list[float]] = {}
    for seq in seqs:
        source = TrackingLabelsSource(root, seq)
        if source.ego is None:
            raise InputError(f"sequence {seq}: no OXTS file, so no world velocity")
        source.timestamps = [i * dt for i in range(len(source))]
        labels = read_tracking_labels(root / "label_02" / f"{seq}.txt")
        stages = [Detect(DetectConfig(backend="files", boxes=str(root / "label_02" / f"{seq}.txt"))), Lift(),
                  Track(), Motion()]
        with tempfile.TemporaryDirectory() as tmp:
            summary = Runner(source, Path(tmp) / "run", stages).run(progress=not args.quiet)
            frames = _read_frames(Path(tmp) / "run" / "frames")
            track_frags = _read_frames(Path(tmp) / "run" / "stages" / "track")
        _timings(summary, timings)
        scaled = [{"speed": (e or {}).get("speed", 0.0) * k, "yaw_rate": (e or {}).get("yaw_rate", 0.0) * k}
                  for e in source.ego]
        pos, yaw = ego_poses(scaled)
        gt_tracks = gt_world_tracks(labels, source.calib.camera, pos, yaw)
        s_ok = s_n = 0
        for frame, tfrag in zip(frames, track_frags):
            t = frame["index"]
            objs = [o for o in frame["objects"] if o.get("track_id") is not None]
            # the tracker's own state: its fragment's rows, by key (= index in the frame's objects)
            tobjs = [frame["objects"][r["key"]] | r for r in tfrag.get("objects", []) if r.get("track_id") is not None]
            for lb in labels.get(t, []):
                if lb.kind not in ("Car", "Van") or np.hypot(lb.location[0], lb.location[2]) > args.max_range:
                    continue
                o = _box_match(objs, lb.box, 0.05)
                if o is None:
                    continue
                track = gt_tracks.get(lb.track_id, {})
                v = gt_velocity(track, t)
                if v is None:
                    continue
                moving = float(np.linalg.norm(v)) / k > 0.5
                if o["motion"] == "unknown":
                    undecided += 1
                    continue
                n += 1
                s_n += 1
                good = (o["motion"] == "moving") == moving
                ok += good
                s_ok += good
                vf = gt_velocity_fit(track, t, dt=tracking.DT)
                if vf is not None:
                    n_fit += 1
                    ok_fit += (o["motion"] == "moving") == (float(np.linalg.norm(vf)) / k > 0.5)
                to = _box_match(tobjs, lb.box, 0.05)
                if to is not None and to.get("motion", "unknown") != "unknown":
                    tracker_n += 1
                    tracker_ok += (to["motion"] == "moving") == moving
        per_seq[seq] = round(s_ok / s_n, 4) if s_n else None
    return {
        "data": "kitti-tracking", "sequences": len(seqs), "frame_interval": dt,
        "state_accuracy": ok / n if n else None, "state_count": n,
        "state_coverage": n / (n + undecided) if n + undecided else None,
        "state_accuracy_gt_1s_fit": ok_fit / n_fit if n_fit else None,
        "tracker_state_accuracy": tracker_ok / tracker_n if tracker_n else None,
        "state_accuracy_by_sequence": per_seq,
        "ms_per_frame": {k_: round(float(np.mean(v)), 3) for k_, v in timings.items()},
    }


# ----------------------------------------------------------------------------- ego


EGO_HELP = "ego speed and yaw rate from the images (stereo odometry / road flow) against KITTI odometry poses"


def add_ego_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data_dir", nargs="?", help="KITTI odometry sequence folder (image_2/, image_3/, calib.txt, "
                                               "times.txt; poses in ../../poses/), or a folder of sequences")
    p.add_argument("--synth-seed", type=int, help="evaluate on a synthetic stereo sequence of this seed instead")
    p.add_argument("--frames", type=int, default=40, help="synthetic frames (default: %(default)s)")
    p.add_argument("--preset", choices=("small", "kitti"), default="small", help="synthetic image size (default: %(default)s)")
    p.add_argument("--method", choices=("auto", "stereo", "mono"), default="auto",
                   help="ego stage method: stereo odometry, or mono (the left images only: the road's homography "
                        "between frames, metric from the calibrated camera height); default: %(default)s, stereo "
                        "where there is a right image")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _ego_errors(source, stages, tmp: Path, progress: bool) -> tuple[list[float], list[float], list[float], dict]:
    from twin.runner import Runner

    truth = list(source.ego)
    source.ego = None  # withheld: the ego stage must estimate it
    summary = Runner(source, tmp / "run", stages).run(progress=progress)
    frames = _read_frames(tmp / "run" / "frames")
    sp, yr, gts = [], [], []
    for i, fr in enumerate(frames):
        e, g = fr.get("ego") or {}, truth[i] if i < len(truth) else None
        if i == 0 or not g or g.get("speed") is None or e.get("speed") is None:
            continue
        sp.append(abs(e["speed"] - g["speed"]))
        yr.append(abs(e["yaw_rate"] - g["yaw_rate"]))
        gts.append(g["speed"])
    return sp, yr, gts, summary.timings


def run_ego(args: argparse.Namespace) -> dict:
    from twin.errors import InputError
    from twin.sources import open_source
    from twin.stages.ego import Ego, EgoConfig

    def stages():
        return [Ego(EgoConfig(method=args.method))]

    sp: list[float] = []
    yr: list[float] = []
    gts: list[float] = []
    timings: dict[str, list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        if args.synth_seed is not None:
            from twin.synth import synthesize

            data = synthesize(Path(tmp) / "synth", frames=args.frames, seed=args.synth_seed, preset=args.preset,
                              progress=not args.quiet)
            folders = [data]
        else:
            if not args.data_dir:
                raise InputError("give a KITTI odometry sequence folder or --synth-seed S")
            root = Path(args.data_dir)
            folders = [root] if (root / "image_2").is_dir() else sorted(
                p for p in ((root / "sequences") if (root / "sequences").is_dir() else root).iterdir()
                if (p / "image_2").is_dir())
            if not folders:
                raise InputError(f"{root}: no KITTI odometry sequence (image_2/, calib.txt) found")
        for i, folder in enumerate(folders):
            source = open_source(folder)
            if source.ego is None:
                if args.synth_seed is None and len(folders) > 1:
                    continue
                raise InputError(f"{folder}: no ground-truth ego motion (poses/NN.txt and times.txt)")
            a, b, c, tim = _ego_errors(source, stages(), Path(tmp) / f"seq{i}", not args.quiet)
            sp += a
            yr += b
            gts += c
            for k, v in tim.items():
                timings.setdefault(k, []).append(v["mean_ms"])
    return {
        "data": "synthetic" if args.synth_seed is not None else "kitti-odometry", "method": args.method,
        "frames": len(sp),
        "ego_speed_err_median": float(np.median(sp)) if sp else None,
        "ego_speed_err_p90": float(np.percentile(sp, 90)) if sp else None,
        "yaw_rate_err_median": float(np.median(yr)) if yr else None,
        "yaw_rate_err_p90": float(np.percentile(yr, 90)) if yr else None,
        "gt_speed_mean": float(np.mean(gts)) if gts else None,
        "ms_per_frame": {k: round(float(np.mean(v)), 3) for k, v in timings.items()},
    }

