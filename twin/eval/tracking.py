"""``twin eval tracking``: ids, world velocity and moving/parked on the KITTI tracking layout,
or (``--synth-seed S``) the whole detector and tracker on a synthetic sequence.

Synthetic: a ``twin synth`` sequence rendered on the fly with exact labels runs through the
bundled detector, lifting and tracking (the source's ego motion); the tracker's output is
the objects with a ``track_id``. Ground truth and output boxes of one frame are compared
by IoU (zero across the vehicle / person / bicycle families); an object less than
``--min-visible`` (0.5) seen behind nearer ones is ignored, with the output boxes on it
(neither missed nor false, as MOTChallenge's distractors). The rest is scored by TrackEval's
CLEAR, Identity and HOTA metrics: ``idf1``, ``mota``, ``hota`` (averaged over TrackEval's
IoU thresholds), ``id_switches``, and ``track_length_median``, the median number of frames
an output track id lasts.

KITTI: labelled boxes are replayed (``--boxes gt``) through lifting and tracking; OXTS gives the
ego motion. Ground truth world velocity is differentiated from the labelled 3D positions
carried into a world frame integrated from OXTS (forward speed and yaw rate per frame).
Cars (Car, Van) within 40 m count; moving means world speed > 0.5 m/s.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from twin.kitti import FRAME_INTERVAL
from twin.objects import boxes_of

HELP = "id switches, world velocity error and moving/parked accuracy on the KITTI tracking layout"
DT = FRAME_INTERVAL


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data_dir", nargs="?", help="KITTI tracking folder with label_02/, calib/, oxts/ (e.g. .../training)")
    p.add_argument("--synth-seed", type=int, help="the detector and tracker on a synthetic sequence of this seed instead")
    p.add_argument("--frames", type=int, default=90, help="synthetic frames (default: %(default)s)")
    p.add_argument("--preset", choices=("small", "kitti"), default="kitti",
                   help="synthetic image size (default: %(default)s)")
    p.add_argument("--min-visible", type=float, default=0.5,
                   help="synthetic: objects less visible than this behind nearer ones are ignored (default: %(default)s)")
    p.add_argument("--boxes", choices=("gt",), default="gt", help="replay the labelled boxes (default)")
    p.add_argument("--sequences", help="comma-separated sequence ids (default: all labelled)")
    p.add_argument("--max-range", type=float, default=40.0, help="metres (default: %(default)s)")
    p.add_argument("--set", action="append", default=[], metavar="STAGE.OPTION=VALUE",
                   help="synthetic: an option of the detect, lift or track stage, as for twin run")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def ego_poses(ego: list[dict | None]) -> tuple[np.ndarray, np.ndarray]:
    """World positions ``(N, 2)`` and headings ``(N,)`` of the ego, dead-reckoned from speed
    and yaw rate (the world frame is the first ego frame)."""
    pos = np.zeros((len(ego), 2))
    yaw = np.zeros(len(ego))
    for i in range(1, len(ego)):
        e = ego[i - 1] or {}
        v, w = e.get("speed") or 0.0, e.get("yaw_rate") or 0.0
        mid = yaw[i - 1] + w * DT / 2
        pos[i] = pos[i - 1] + v * DT * np.array([np.cos(mid), np.sin(mid)])
        yaw[i] = yaw[i - 1] + w * DT
    return pos, yaw


def rot(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def gt_world_tracks(labels: dict[int, list], camera, pos: np.ndarray, yaw: np.ndarray) -> dict[int, dict[int, np.ndarray]]:
    """World ground positions of each labelled car by track id and frame."""
    tracks: dict[int, dict[int, np.ndarray]] = {}
    for frame, lbs in labels.items():
        if frame >= len(pos):
            continue
        for lb in lbs:
            if lb.kind not in ("Car", "Van"):
                continue
            p = camera.cam_to_ego(np.array(lb.location))[0, :2]
            tracks.setdefault(lb.track_id, {})[frame] = pos[frame] + rot(yaw[frame]) @ p
    return tracks


def gt_velocity(track: dict[int, np.ndarray], frame: int, half: int = 2) -> np.ndarray | None:
    """Central difference over up to ``half`` frames each side."""
    for k in range(half, 0, -1):
        if frame - k in track and frame + k in track:
            return (track[frame + k] - track[frame - k]) / (2 * k * DT)
    return None


def sequences(root: Path, chosen: str | None) -> list[str]:
    """Sequence ids of a KITTI tracking folder: ``chosen`` (comma-separated) or all labelled."""
    from twin.errors import InputError

    if not (root / "label_02").is_dir():
        raise InputError(f"{root}: no label_02/ folder (expected the KITTI tracking layout)")
    return chosen.split(",") if chosen else sorted(p.stem for p in (root / "label_02").glob("*.txt"))


FAMILY = {"car": "vehicle", "truck": "vehicle", "bus": "vehicle", "person": "person", "bicycle": "bicycle",
          "motorcycle": "bicycle"}


def tracking_metrics(truth: list[list[dict]], output: list[list[dict]]) -> dict:
    """TrackEval's IDF1, MOTA and HOTA of per-frame ``{"id", "box", "cls"}`` lists."""
    import contextlib
    import io

    from twin.errors import InputError
    from twin.objects import box_iou

    try:
        with contextlib.redirect_stdout(io.StringIO()):  # it prints about optional datasets on import
            from trackeval.metrics import CLEAR, HOTA, Identity
    except ImportError:
        raise InputError("the synthetic tracking evaluation needs TrackEval: pip install --no-deps trackeval") from None

    def dense(frames):
        ids = sorted({o["id"] for f in frames for o in f})
        return {k: i for i, k in enumerate(ids)}

    gmap, tmap = dense(truth), dense(output)
    data = {"num_timesteps": len(truth), "num_gt_ids": len(gmap), "num_tracker_ids": len(tmap),
            "num_gt_dets": sum(len(f) for f in truth), "num_tracker_dets": sum(len(f) for f in output),
            "gt_ids": [], "tracker_ids": [], "similarity_scores": []}
    for g, t in zip(truth, output):
        data["gt_ids"].append(np.array([gmap[o["id"]] for o in g], int))
        data["tracker_ids"].append(np.array([tmap[o["id"]] for o in t], int))
        iou = box_iou(boxes_of(g), boxes_of(t)).reshape(len(g), len(t))
        same = np.array([[FAMILY.get(a["cls"], a["cls"]) == FAMILY.get(b["cls"], b["cls"]) for b in t] for a in g],
                        bool).reshape(len(g), len(t))
        data["similarity_scores"].append(np.where(same, iou, 0.0))
    if not data["num_gt_dets"]:
        raise InputError("the synthetic sequence holds no labelled objects")
    with contextlib.redirect_stdout(io.StringIO()):
        clear = CLEAR({"PRINT_CONFIG": False}).eval_sequence(data)
        ident = Identity({"PRINT_CONFIG": False}).eval_sequence(data)
        hota = HOTA().eval_sequence(data)
    lengths = np.bincount(np.concatenate(data["tracker_ids"]).astype(int)) if data["num_tracker_dets"] else np.zeros(0)
    return {"idf1": round(float(ident["IDF1"]), 4), "mota": round(float(clear["MOTA"]), 4),
            "hota": round(float(np.mean(hota["HOTA"])), 4), "id_switches": int(clear["IDSW"]),
            "track_length_median": float(np.median(lengths)) if len(lengths) else 0.0,
            "gt_tracks": len(gmap), "tracks": len(tmap), "gt_boxes": data["num_gt_dets"],
            "boxes": data["num_tracker_dets"], "recall": round(float(clear["CLR_Re"]), 4),
            "precision": round(float(clear["CLR_Pr"]), 4)}


def visible_share(boxes: np.ndarray, ranges: np.ndarray, n: int = 12) -> np.ndarray:
    """``(N,)`` share of each box not covered by the boxes of nearer objects (an ``n`` x
    ``n`` grid of points over the box)."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    t = (np.arange(n) + 0.5) / n
    out = np.ones(len(boxes))
    for i, (x1, y1, x2, y2) in enumerate(boxes):
        nearer = boxes[ranges < ranges[i]]
        if not len(nearer):
            continue
        px, py = np.meshgrid(x1 + t * (x2 - x1), y1 + t * (y2 - y1))
        px, py = px.ravel()[:, None], py.ravel()[:, None]
        hidden = ((px >= nearer[:, 0]) & (px <= nearer[:, 2]) & (py >= nearer[:, 1]) & (py <= nearer[:, 3])).any(axis=1)
        out[i] = 1.0 - hidden.mean()
    return out


def drop_hidden(truth: list[dict], output: list[dict], min_visible: float) -> tuple[list[dict], list[dict]]:
    """One frame's ground truth without the objects hidden behind nearer ones (less than
    ``min_visible`` of the box seen), and the output without the boxes on them: they are
    neither missed nor false (MOTChallenge's distractors)."""
    from twin.objects import box_iou

    if not truth:
        return truth, output
    ranges = np.array([np.hypot(*o["center"][:2]) if o.get("center") else 0.0 for o in truth])
    seen = visible_share(boxes_of(truth), ranges) >= min_visible
    hidden = [o for o, v in zip(truth, seen) if not v]
    if hidden and output:
        on_hidden = (box_iou(boxes_of(output), boxes_of(hidden)) >= 0.5).any(axis=1)
        output = [o for o, h in zip(output, on_hidden) if not h]
    return [o for o, v in zip(truth, seen) if v], output


def run_synthetic(args: argparse.Namespace) -> dict:
    from twin.cli import build_stages
    from twin.runner import Runner
    from twin.sources import open_source
    from twin.synth import synthesize

    with tempfile.TemporaryDirectory() as tmp:
        data = synthesize(Path(tmp) / "synth", frames=args.frames, seed=args.synth_seed, preset=args.preset,
                          progress=not args.quiet)
        truth = [json.loads(p.read_text()) for p in sorted((data / "truth").glob("*.json"))]
        stages = build_stages("detect,lift,track", args.set)
        summary = Runner(open_source(data), Path(tmp) / "run", stages).run(progress=not args.quiet)
        frames = [json.loads(p.read_text()) for p in sorted((Path(tmp) / "run" / "frames").glob("*.json"))]
    road = set(FAMILY)
    gt, out = [], []
    for tf, fr in zip(truth, frames):
        g = [{"id": o["track_id"], "box": o["box"], "cls": o["cls"], "center": o.get("center")} for o in tf["objects"]
             if o.get("box") and o.get("track_id") is not None and o["cls"] in road]
        t = [{"id": o["track_id"], "box": o["box"], "cls": o["cls"]} for o in fr["objects"]
             if o.get("box") and o.get("track_id") is not None and o["cls"] in road]
        g, t = drop_hidden(g, t, args.min_visible)
        gt.append(g)
        out.append(t)
    return {"data": "synthetic", "seed": args.synth_seed, "frames": len(frames), "preset": args.preset,
            **tracking_metrics(gt, out), "ms_per_frame": {k: v["mean_ms"] for k, v in summary.timings.items()}}


def run(args: argparse.Namespace) -> dict:
    from twin.errors import InputError
    from twin.kitti import read_tracking_labels

    if args.synth_seed is not None:
        return run_synthetic(args)
    if not args.data_dir:
        raise InputError("give a KITTI tracking DATA_DIR or --synth-seed S")
    from twin.runner import Runner
    from twin.sources import TrackingLabelsSource
    from twin.stages import Detect, Lift, Track
    from twin.stages.detect import DetectConfig

    root = Path(args.data_dir)
    seqs = sequences(root, args.sequences)
    switches = 0
    speed_err, vec_err, state_ok, state_n, matched = [], [], 0, 0, 0
    timings: dict[str, list[float]] = {}
    for seq in seqs:
        source = TrackingLabelsSource(root, seq)
        labels = read_tracking_labels(root / "label_02" / f"{seq}.txt")
        stages = [Detect(DetectConfig(backend="files", boxes=str(root / "label_02" / f"{seq}.txt"))), Lift(), Track()]
        with tempfile.TemporaryDirectory() as tmp:
            summary = Runner(source, Path(tmp) / "run", stages).run(progress=not args.quiet)
            frames = [json.loads(p.read_text()) for p in sorted((Path(tmp) / "run" / "frames").glob("*.json"))]
        for k, v in summary.timings.items():
            timings.setdefault(k, []).append(v["mean_ms"])
        if source.ego is None:
            raise InputError(f"sequence {seq}: no OXTS file, so no world velocity")
        pos, yaw = ego_poses(source.ego)
        cam = source.calib.camera
        gt_tracks = gt_world_tracks(labels, cam, pos, yaw)
        last_id: dict[int, int] = {}
        for frame in frames:
            t = frame["index"]
            objs = [o for o in frame["objects"] if o.get("track_id") is not None]
            boxes = boxes_of(objs)
            for lb in labels.get(t, []):
                if lb.kind not in ("Car", "Van") or not len(boxes):
                    continue
                d = np.abs(boxes - np.array(lb.box)).max(axis=1)
                j = int(np.argmin(d))
                if d[j] > 0.05:  # replayed boxes come back (rounded to 0.01 px)
                    continue
                o = objs[j]
                matched += 1
                if lb.track_id in last_id and last_id[lb.track_id] != o["track_id"]:
                    switches += 1
                last_id[lb.track_id] = o["track_id"]
                if np.hypot(lb.location[0], lb.location[2]) > args.max_range or o.get("velocity") is None:
                    continue
                v_gt = gt_velocity(gt_tracks.get(lb.track_id, {}), t)
                if v_gt is None:
                    continue
                v_est = rot(yaw[t]) @ np.array(o["velocity"][:2])
                speed_err.append(abs(np.linalg.norm(v_est) - np.linalg.norm(v_gt)))
                vec_err.append(float(np.linalg.norm(v_est - v_gt)))
                if o["motion"] != "unknown":
                    state_n += 1
                    state_ok += (o["motion"] == "moving") == (np.linalg.norm(v_gt) > 0.5)
    return {
        "sequences": len(seqs), "matched": matched, "id_switches": switches,
        "velocity_err_median": float(np.median(speed_err)) if speed_err else None,
        "velocity_err_p90": float(np.percentile(speed_err, 90)) if speed_err else None,
        "velocity_vector_err_median": float(np.median(vec_err)) if vec_err else None,
        "velocity_count": len(speed_err),
        "moving_parked_accuracy": state_ok / state_n if state_n else None, "state_count": state_n,
        "ms_per_frame": {k: round(float(np.mean(v)), 3) for k, v in timings.items()},
    }
