"""The stage runner: streams a source's frames through the stages into a run folder.

Run folder::

    RUN_DIR/run.json                    configuration, source, per-stage timings
    RUN_DIR/frames/NNNNNN.json          merged scene (twin.schema.Frame), one per frame
    RUN_DIR/stages/STAGE/NNNNNN.json    each stage's fragment of that frame
    RUN_DIR/state/NNNNNN.pkl            state of stateful stages after the frame (resume)
    RUN_DIR/debug/STAGE/NAME/NNNNNN.png debug images (with debug on)
    RUN_DIR/files/STAGE/NAME/NNNNNN.*   side files for the viewers (e.g. stereo point clouds)
    RUN_DIR/images/NNNNNN.jpg           frames of video sources (image sources are referenced)

Every file is written atomically. A run resumes where it stopped: finished frames are
kept, missing merged frames are rebuilt from their fragments, missing fragments are
recomputed, stateful stages restart from their checkpoint. Same input and config give
byte-identical frame files.
"""

from __future__ import annotations

import hashlib
import json
import pickle
import shutil
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import ValidationError
from tqdm import tqdm

from . import __version__
from .errors import InputError
from .io import atomic_write_bytes, atomic_write_text, dumps, write_image, write_json
from .schema import SCHEMA_VERSION, Frame
from .sources import Source
from .stage import Context, FrameInput, Stage


class StageError(Exception):
    """A stage raised on a frame; the message names both."""


def order_stages(stages: list[Stage]) -> list[Stage]:
    """Stages sorted so each comes after those it requires (stable for independent ones)."""
    by_name = {s.name: s for s in stages}
    done: list[Stage] = []
    visiting: set[str] = set()

    def visit(s: Stage) -> None:
        if s in done:
            return
        if s.name in visiting:
            raise InputError(f"stage dependency cycle through '{s.name}'")
        visiting.add(s.name)
        for r in s.requires:
            if r not in by_name:
                raise InputError(f"stage '{s.name}' requires stage '{r}', which is not selected")
            visit(by_name[r])
        for r in s.after:
            if r in by_name:
                visit(by_name[r])
        visiting.discard(s.name)
        done.append(s)

    for s in stages:
        visit(s)
    return done


def frame_name(i: int) -> str:
    return f"{i:06d}"


def base_frame(f: FrameInput, image: str | None) -> dict:
    """The scene fields a source knows before any stage runs."""
    cam = f.calib.camera
    k = cam.intrinsics
    return {
        "schema_version": SCHEMA_VERSION, "index": f.index, "timestamp": f.timestamp,
        "image": image,
        "camera": {"intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy,
                                  "width": k.width, "height": k.height, "dist": list(k.dist)},
                   "T_ego_cam": np.round(cam.T_ego_cam, 12).tolist(), "baseline": f.calib.baseline},
        "ego": f.ego or {},
    }


def merge(base: dict, fragments: dict[str, dict]) -> Frame:
    scene = dict(base)
    listed: dict[str, dict[str, str]] = {"debug": {}, "files": {}}  # merged across stages
    for frag in fragments.values():
        for key, value in frag.items():
            if key in listed:
                listed[key].update(value)
            else:
                scene[key] = value
    for key, value in listed.items():
        scene[key] = dict(sorted(value.items()))
    scene["stages"] = list(fragments)
    return Frame.model_validate(scene)


@dataclass
class Timings:
    ms: dict[str, list[float]] = field(default_factory=dict)

    def add(self, name: str, ms: float) -> None:
        self.ms.setdefault(name, []).append(ms)

    def summary(self) -> dict[str, dict]:
        return {name: {"frames": len(v), "mean_ms": round(float(np.mean(v)), 3),
                       "p50_ms": round(float(np.median(v)), 3),
                       "p90_ms": round(float(np.percentile(v, 90)), 3)}
                for name, v in self.ms.items() if v}


@dataclass
class RunSummary:
    out: Path
    frames: int
    computed: int
    reused: int
    seconds: float
    timings: dict[str, dict]


class Runner:
    def __init__(self, source: Source, out: str | Path, stages: list[Stage], *,
                 debug: bool = False, force: bool = False) -> None:
        self.source = source
        self.out = Path(out)
        self.stages = order_stages(stages)
        self.debug = debug
        self.force = force
        self.timings = Timings()
        self._state_at: dict[str, int] = {}
        self._last: FrameInput | None = None
        self._stage_ms = 0.0

    # -- configuration -------------------------------------------------------------------
    def config(self) -> dict:
        return {"schema_version": SCHEMA_VERSION, "source": self.source.describe(),
                "stages": [{"name": s.name, "config": s.config_dict()} for s in self.stages],
                "debug": self.debug}

    def _prepare(self) -> str:
        cfg = self.config()
        digest = hashlib.sha256(dumps(cfg).encode()).hexdigest()
        run_json = self.out / "run.json"
        if self.out.exists() and not self.out.is_dir():
            raise InputError(f"output path exists and is not a folder: {self.out}")
        if run_json.is_file():
            try:
                old = json.loads(run_json.read_text()).get("config_hash")
            except json.JSONDecodeError:
                old = None
            if old != digest:
                if not self.force:
                    raise InputError(f"{self.out} holds a run with another source or configuration; "
                                     "pass --force to replace it or choose another --out")
                for sub in ("frames", "stages", "state", "debug", "files", "images"):
                    shutil.rmtree(self.out / sub, ignore_errors=True)
        elif self.out.is_dir() and any(self.out.iterdir()) and not self.force:
            raise InputError(f"{self.out} is not empty and holds no twin run; choose another --out or pass --force")
        self.out.mkdir(parents=True, exist_ok=True)
        self._write_run_json(digest, status="running")
        return digest

    def _write_run_json(self, digest: str, status: str, extra: dict | None = None) -> None:
        doc = {"twin_version": __version__, "config_hash": digest, "config": self.config(),
               "status": status, "frames": len(self.source)} | (extra or {})
        atomic_write_text(self.out / "run.json", json.dumps(doc, indent=2) + "\n")

    # -- per frame ------------------------------------------------------------------------
    def _frame(self, i: int) -> FrameInput:
        if self._last is not None and self._last.index == i:
            return self._last
        return self.source.frame(i)

    def _fragment_path(self, stage: Stage, i: int) -> Path:
        return self.out / "stages" / stage.name / f"{frame_name(i)}.json"

    def _checkpoint(self, i: int) -> Path:
        return self.out / "state" / f"{frame_name(i)}.pkl"

    def _load_checkpoint(self, i: int) -> dict:
        p = self._checkpoint(i)
        return pickle.loads(p.read_bytes()) if p.is_file() else {}

    def _ensure_state(self, stage: Stage, i: int) -> None:
        """Bring a stateful stage's memory to "after frame i-1"."""
        if self._state_at.get(stage.name) == i - 1:
            return
        if i == 0:
            stage.load_state(None)
        else:
            ck = self._load_checkpoint(i - 1)
            if stage.name in ck:
                stage.load_state(ck[stage.name])
            else:  # no checkpoint: replay the stage from the start
                stage.load_state(None)
                self._state_at[stage.name] = -1
                for j in range(i):
                    self._process(j, advance={stage.name}, write=False)
        self._state_at[stage.name] = i - 1

    def _debug_sink(self, stage: Stage, i: int, frag_debug: dict[str, str]):
        def sink(name: str, image) -> None:
            if not self.debug:
                return
            rel = Path("debug") / stage.name / name / f"{frame_name(i)}.png"
            write_image(self.out / rel, image() if callable(image) else image)
            frag_debug[f"{stage.name}/{name}"] = rel.as_posix()
        return sink

    def _file_sink(self, stage: Stage, i: int, frag_files: dict[str, str]):
        def sink(name: str, suffix: str, data: bytes) -> None:
            rel = Path("files") / stage.name / name / f"{frame_name(i)}{suffix}"
            atomic_write_bytes(self.out / rel, data)
            frag_files[f"{stage.name}/{name}"] = rel.as_posix()
        return sink

    def _run_stage(self, stage: Stage, f: FrameInput, prev: FrameInput | None,
                   outputs: dict[str, dict]) -> dict:
        frag_debug: dict[str, str] = {}
        frag_files: dict[str, str] = {}
        ctx = Context(f, prev, outputs, self._debug_sink(stage, f.index, frag_debug),
                      self._file_sink(stage, f.index, frag_files))
        if stage.needs_image and f.load_image is not None:
            f.image  # noqa: B018 - decode outside the stage's timing (it is I/O)
            if stage.needs_right and f.load_right is not None:
                f.right  # noqa: B018
        t0 = time.perf_counter()
        try:
            frag = stage.process(ctx)
        except InputError:
            raise
        except Exception as e:  # noqa: BLE001 - reported with frame and stage, run kept
            atomic_write_text(self.out / "error.log", traceback.format_exc())
            raise StageError(f"stage '{stage.name}' failed on frame {f.index}: {type(e).__name__}: {e} "
                             f"(traceback in {self.out / 'error.log'})") from None
        ms = (time.perf_counter() - t0) * 1e3
        self.timings.add(stage.name, ms)
        self._stage_ms += ms
        frag = dict(frag)
        if frag_debug:
            frag["debug"] = frag_debug
        if frag_files:
            frag["files"] = frag_files
        return frag

    def _process(self, i: int, advance: set[str] | None = None, write: bool = True) -> bool:
        """Produce frame ``i``; returns whether anything was computed. Stages in ``advance``
        run even if their fragment exists (replaying state); with ``write`` False only
        their state moves."""
        frame_path = self.out / "frames" / f"{frame_name(i)}.json"
        if write and frame_path.is_file():
            return False
        f = self._frame(i)
        prev = None
        outputs: dict[str, dict] = {}
        computed: dict[str, object] = {}
        for stage in self.stages:
            fp = self._fragment_path(stage, i)
            must_run = advance is not None and stage.name in advance
            if fp.is_file() and not must_run:
                outputs[stage.name] = json.loads(fp.read_bytes())
                continue
            if advance is not None and not must_run and not fp.is_file():
                raise StageError(f"cannot resume: fragment of stage '{stage.name}' for frame {i} is missing")
            if stage.stateful and not must_run:
                self._ensure_state(stage, i)
            if stage.needs_previous and prev is None and i > 0:
                prev = self._frame(i - 1)
            frag = self._run_stage(stage, f, prev, outputs)
            outputs[stage.name] = frag
            if stage.stateful:
                self._state_at[stage.name] = i
                computed[stage.name] = stage.state_dict()
            if write:
                write_json(fp, frag)
        if computed:
            ck = self._load_checkpoint(i) | computed
            atomic_write_bytes(self._checkpoint(i), pickle.dumps(ck, protocol=4))
        if not write:
            return True
        image = f.image_path
        if image is None and f.load_image is not None:  # video: keep the frame for the viewers
            rel = Path("images") / f"{frame_name(i)}.jpg"
            if not (self.out / rel).is_file():
                write_image(self.out / rel, f.image)
            image = rel.as_posix()
        try:
            scene = merge(base_frame(f, image), outputs)
        except ValidationError as e:
            first = e.errors()[0]
            where = ".".join(str(x) for x in first["loc"])
            raise StageError(f"frame {i}: the stages' output breaks the scene schema at '{where}': "
                             f"{first['msg']} (stages: {', '.join(outputs)})") from None
        write_json(frame_path, scene.model_dump(mode="json"))
        self._last = f
        return True

    def run(self, progress: bool = True, limit: int | None = None) -> RunSummary:
        digest = self._prepare()
        n = len(self.source) if limit is None else min(limit, len(self.source))
        computed = reused = 0
        t0 = time.perf_counter()
        # disable=None: tqdm stays silent when stderr is not a terminal (logs, CI)
        bar = tqdm(total=n, unit="frame", disable=None if progress else True, desc=self.out.name, dynamic_ncols=True)
        try:
            for i in range(n):
                self._stage_ms = 0.0
                t_frame = time.perf_counter()
                if self._process(i):
                    computed += 1
                    # runner overhead: the frame's wall time less the time inside stages
                    self.timings.add("runner", (time.perf_counter() - t_frame) * 1e3 - self._stage_ms)
                else:
                    reused += 1
                bar.update(1)
        finally:
            bar.close()
            seconds = time.perf_counter() - t0
            done = sum(1 for _ in (self.out / "frames").glob("*.json")) if (self.out / "frames").is_dir() else 0
            self._write_run_json(digest, "done" if done >= len(self.source) else "incomplete",
                                 {"frames_done": done, "computed": computed, "reused": reused,
                                  "seconds": round(seconds, 3), "timings_ms": self.timings.summary()})
        return RunSummary(self.out, n, computed, reused, seconds, self.timings.summary())
