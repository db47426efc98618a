"""``twin eval tracking``: ids, world velocity and moving/parked on the KITTI tracking layout.

Labelled boxes are replayed (``--boxes gt``) through lifting and tracking; OXTS gives the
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
    p.add_argument("data_dir", help="KITTI tracking folder with label_02/, calib/, oxts/ (e.g. .../training)")
    p.add_argument("--boxes", choices=("gt",), default="gt", help="replay the labelled boxes (default)")
    p.add_argument("--sequences", help="comma-separated sequence ids (default: all labelled)")
    p.add_argument("--max-range", type=float, default=40.0, help="metres (default: %(default)s)")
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


def run(args: argparse.Namespace) -> dict:
    from twin.errors import InputError
    from twin.kitti import read_tracking_labels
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
