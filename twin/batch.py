"""Many drive logs on Ray: ``twin batch SOURCE... --out DIR``.

Each source gets the run folder ``DIR/NAME`` (``NAME`` its folder's or video's name) that
``twin run SOURCE --out DIR/NAME`` would write, byte for byte. A sequence is a chain of
Ray tasks, one per chunk of frames: a chunk starts from the stateful stages' checkpoint
after the chunk before (handed over as the task's input, so a chunk needs no other file
of the run), which is what makes chunked frames equal a single run's. Sequences run side
by side, one task per CPU. A task whose worker dies is retried by Ray and resumes the
run folder where the dead one stopped (every file is written atomically, the run lock is
the kernel's); a sequence that fails for its own reasons (bad input, a stage error) is
reported and the others go on. A sequence whose run is done with the same configuration
is skipped.

``DIR`` must be a folder every worker writes to: local disk for the local Ray started by
default, a shared file system for a cluster (``--address``), with twin installed on
every node.
"""

from __future__ import annotations

import json
import logging
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .errors import InputError
from .io import atomic_write_text
from .runner import Runner, RunSummary, Timings

DEFAULT_CHUNK = 300  # frames per task: 30 s of KITTI, a minute or two of work; a retry loses at most that


@dataclass(frozen=True)
class Job:
    """One sequence's ``twin run`` arguments as plain data: what opens its run anywhere
    (it travels to Ray workers)."""

    source: str
    out: str
    calib: str | None = None
    kind: str | None = None
    fps: float | None = None
    ego: str = "images"
    stills: bool = False
    stages: str | None = None
    sets: tuple[str, ...] = ()
    debug: bool = False
    force: bool = False
    realtime: bool = False

    def runner(self) -> Runner:
        from .cli import build_stages
        from .sources import open_source

        source = open_source(self.source, self.calib, self.kind, fps=self.fps)
        source.choose_ego(self.ego)
        if self.stills:
            if self.fps is not None:
                raise InputError("--stills and --fps do not go together: unrelated pictures have no frame rate")
            source.as_stills()
        return Runner(source, self.out, build_stages(self.stages, list(self.sets)), debug=self.debug,
                      force=self.force, realtime=self.realtime)


@dataclass
class Chunk:
    """What a chunk task returns: its frames, their times, and the state after its last frame."""

    start: int
    stop: int
    computed: int
    seconds: float
    ms: dict[str, list[float]]
    state: dict


def run_chunk(job: Job, start: int, stop: int, before: Chunk | None) -> Chunk:
    """Frames ``start``-``stop - 1`` of ``job``'s run, from the state ``before`` left."""
    runner = job.runner()
    summary: RunSummary = runner.run(progress=False, limit=stop, start=start,
                                     handover=before.state if before is not None else None)
    return Chunk(start, stop, summary.computed, summary.seconds, summary.ms, runner.checkpoint(stop - 1))


def run_names(sources: list[str]) -> list[str]:
    """Run folder names: each source's folder (or video file's) name, with as many of its
    parents' names in front as make the names unique."""
    paths = [Path(s).absolute() for s in sources]
    seen = Counter(str(p) for p in paths)
    twice = [p for p, k in seen.items() if k > 1]
    if twice:
        raise InputError(f"{twice[0]} is given twice")

    def name(p: Path, depth: int) -> str:
        parents = [q.name for q in list(p.parents)[:depth - 1]][::-1]
        return "-".join(parents + [p.stem if p.is_file() else p.name])

    depth = {p: 1 for p in paths}
    for _ in range(max((len(p.parts) for p in paths), default=1)):
        names = {p: name(p, depth[p]) for p in paths}
        counts = Counter(names.values())
        clash = [p for p in paths if counts[names[p]] > 1]
        if not clash:
            return [names[p] for p in paths]
        for p in clash:
            depth[p] += 1
    raise InputError("cannot name the run folders apart: " + ", ".join(str(p) for p in paths))


@dataclass
class Sequence:
    """One source's part of a batch and, once it ran, how it went."""

    name: str
    job: Job
    frames: int
    status: str = "pending"  # pending, done, skipped, failed
    error: str = ""
    computed: int = 0
    seconds: float = 0.0
    ms: dict[str, list[float]] = field(default_factory=dict)


def _finished(runner: Runner) -> bool:
    """Whether ``runner``'s folder holds its whole run, made with the same configuration."""
    import hashlib

    from .io import dumps

    try:
        doc = json.loads((runner.out / "run.json").read_text())
    except (OSError, ValueError):
        return False
    digest = hashlib.sha256(dumps(runner.config()).encode()).hexdigest()
    return isinstance(doc, dict) and doc.get("status") == "done" and doc.get("config_hash") == digest


def plan(sources: list[str], out: str | Path, **options) -> list[Sequence]:
    """The batch's sequences: each source opened once here, so bad input fails before Ray starts."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} exists and is not a folder")
    seqs = []
    for src, name in zip(sources, run_names(sources)):
        job = Job(source=str(Path(src).absolute()), out=str((out / name).absolute()), **options)
        runner = job.runner()
        seq = Sequence(name, job, len(runner.source))
        if _finished(runner) and not job.force:
            seq.status = "skipped"
        seqs.append(seq)
    return seqs


def _error_line(e: BaseException) -> str:
    """The one-line reason of a failed task (the stage's or input's own message where Ray wraps one)."""
    cause = getattr(e, "cause", None)
    if cause is not None and not isinstance(cause, type):
        e = cause
    said = " ".join(str(e).split()) or type(e).__name__
    return said if isinstance(e, InputError) or "failed on frame" in said else f"{type(e).__name__}: {said}"


def run_batch(seqs: list[Sequence], *, chunk: int = DEFAULT_CHUNK, address: str | None = None,
              cpus: int | None = None, retries: int = 3, progress: bool = True) -> list[Sequence]:
    """Run the pending sequences on Ray, chunk tasks chained per sequence; fills each
    sequence's status, times and error."""
    try:
        import ray
        import ray.exceptions
    except ImportError:
        raise InputError("twin batch runs on Ray, which is not installed: pip install 'twin[cluster]'") from None
    if chunk < 1:
        raise InputError(f"--chunk must be at least 1 frame, got {chunk}")
    todo = [s for s in seqs if s.status == "pending"]
    if not todo:
        return seqs
    started = not ray.is_initialized()
    if started:
        kwargs = {"address": address} if address else {"num_cpus": cpus or os.cpu_count() or 1,
                                                       "include_dashboard": False}
        try:
            ray.init(logging_level=logging.WARNING, configure_logging=True, **kwargs)
        except (ConnectionError, ValueError, RuntimeError) as e:
            raise InputError(f"cannot start or reach Ray{f' at {address}' if address else ''}: "
                             f"{' '.join(str(e).split())}") from None
    # one CPU a task; a worker that dies (killed, out of memory) is replaced and its task
    # retried; a task's own error (bad input, a stage's) is not: it would fail again
    task = ray.remote(num_cpus=1, max_retries=retries, retry_exceptions=False)(run_chunk)
    owner: dict = {}
    for seq in todo:
        before = None
        for a in range(0, seq.frames, chunk):
            before = task.remote(seq.job, a, min(a + chunk, seq.frames), before)
            owner[before] = seq
    total = sum(s.frames for s in todo)
    bar = tqdm(total=total, unit="frame", disable=None if progress else True, desc="batch", dynamic_ncols=True)
    pending = list(owner)
    try:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            ref = ready[0]
            seq = owner[ref]
            try:
                part: Chunk = ray.get(ref)
            except (ray.exceptions.RayError, InputError) as e:
                if seq.status != "failed":  # the chunks after a failed one fail with it
                    seq.status, seq.error = "failed", _error_line(e)
                    bar.write(f"twin: {seq.name}: {seq.error}")
                continue
            seq.computed += part.computed
            seq.seconds += part.seconds
            for name, v in part.ms.items():
                seq.ms.setdefault(name, []).extend(v)
            if part.stop == seq.frames and seq.status != "failed":
                seq.status = "done"
            bar.update(part.stop - part.start)
    finally:
        bar.close()
        if started:
            ray.shutdown()
    return seqs


def objects_per_class(run_dir: Path) -> dict[str, int]:
    """Distinct tracked objects by class in a run's frames (boxes where there is no track id)."""
    ids: set[tuple[str, int]] = set()
    boxes: Counter = Counter()
    for p in sorted((run_dir / "frames").glob("*.json")):
        try:
            doc = json.loads(p.read_bytes())
        except (OSError, ValueError):
            continue
        for o in doc.get("objects", []):
            if o.get("track_id") is None:
                boxes[o["cls"]] += 1
            else:
                ids.add((o["cls"], o["track_id"]))
    counts = Counter(c for c, _ in ids) + boxes
    return dict(sorted(counts.items()))


def summary(seqs: list[Sequence]) -> dict:
    """The batch's JSON summary: per sequence, frames, frames/s, objects per class and
    per-stage ms."""
    rows = []
    for s in seqs:
        t = Timings(s.ms).summary()
        fps = s.computed / s.seconds if s.seconds > 0 and s.computed else None
        rows.append({"name": s.name, "source": s.job.source, "out": s.job.out, "status": s.status,
                     "frames": s.frames, "computed": s.computed, "seconds": round(s.seconds, 3),
                     "fps": round(fps, 3) if fps else None,
                     "objects": objects_per_class(Path(s.job.out)) if s.status in ("done", "skipped") else {},
                     "stage_ms": {k: v["mean_ms"] for k, v in t.items()}}
                    | ({"error": s.error} if s.error else {}))
    return {"sequences": rows, "done": sum(s.status == "done" for s in seqs),
            "skipped": sum(s.status == "skipped" for s in seqs), "failed": sum(s.status == "failed" for s in seqs)}


def write_summary(doc: dict, out: Path) -> Path:
    path = out / "batch.json"
    atomic_write_text(path, json.dumps(doc, indent=2) + "\n")
    return path


def table(doc: dict) -> str:
    """The summary as a text table: one line per sequence, then the stages' mean ms."""
    rows = doc["sequences"]
    stages = sorted({k for r in rows for k in r["stage_ms"]}, key=lambda k: -np.mean(
        [r["stage_ms"][k] for r in rows if k in r["stage_ms"]]))
    lines = [f"{'sequence':<24} {'status':<8} {'frames':>6} {'frames/s':>8}  objects"]
    for r in rows:
        objs = ", ".join(f"{v} {k}" for k, v in r["objects"].items()) or "-"
        fps = f"{r['fps']:.2f}" if r["fps"] else "-"
        lines.append(f"{r['name'][:24]:<24} {r['status']:<8} {r['frames']:>6} {fps:>8}  {objs}")
    if stages:
        lines.append("mean ms/frame by stage: " + ", ".join(
            f"{k} " + "/".join(f"{r['stage_ms'][k]:.0f}" if k in r["stage_ms"] else "-" for r in rows)
            for k in stages))
    return "\n".join(lines)
