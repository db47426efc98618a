"""The stage runner: streams a source's frames through the stages into a run folder.

Run folder::

    RUN_DIR/run.json                    configuration, source, per-stage timings
    RUN_DIR/frames/NNNNNN.json          merged scene (twin.schema.Frame), one per frame
    RUN_DIR/stages/STAGE/NNNNNN.json    each stage's fragment of that frame
    RUN_DIR/state/NNNNNN.json           state of stateful stages after the frame (resume; data, no code)
    RUN_DIR/inputs/NNNNNN.json          name, size and mtime of the files the frame was made from
    RUN_DIR/debug/STAGE/NAME/NNNNNN.jpg debug images (with debug on; masks .png)
    RUN_DIR/files/STAGE/NAME/NNNNNN.*   side files for the viewers (e.g. stereo point clouds)
    RUN_DIR/images/NNNNNN.jpg           frames of video sources (image sources are referenced)

Every file is written atomically. A run resumes where it stopped: finished frames are
kept, missing merged frames are rebuilt from their fragments, missing fragments are
recomputed, stateful stages restart from their checkpoint. Same input and config give
byte-identical frame files.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import socket
import sys
import time
import traceback
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError
from tqdm import tqdm

from . import __version__
from .errors import InputError
from .io import atomic_write_bytes, atomic_write_text, dumps, read_json_object, write_image, write_json
from .schema import SCHEMA_VERSION, Frame
from .sources import Continuity, Source
from .state import decode, encode
from .plan import merge_fragment, order_stages, providers, scene_document
from .products import PRODUCTS
from .stage import Context, FrameInput, MissingProduct, Stage

DEBUG_JPEG_QUALITY = 88  # debug images are for looking at: a 1280x960 frame is ~0.2 MB, not ~1.5 as PNG


class StageError(Exception):
    """A stage raised on a frame; the message names both."""


class RunLock:
    """An exclusive lock on a run folder for one ``twin run`` at a time: two runs writing
    one folder would mix their frames. The lock is the kernel's (flock), so it goes away
    with its process, however that ends; the file says who holds it."""

    NAME = ".lock"

    def __init__(self, folder: Path) -> None:
        path = folder / self.NAME
        self._file = open(path, "a+")
        try:
            fcntl.flock(self._file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._file.seek(0)
            holder = self._file.read().strip() or "another process"
            self._file.close()
            raise InputError(f"{folder} is in use by another twin run ({holder}); wait for it to end "
                             "or choose another --out") from None
        self._file.seek(0)
        self._file.truncate()
        self._file.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
        self._file.flush()

    def release(self) -> None:
        self._file.close()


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
    dropped: int = 0  # frames skipped to keep up with the source (--realtime)
    ms: dict[str, list[float]] = field(default_factory=dict)  # per-frame times by stage (what timings sums up)


FrameHook = Callable[[int, Path], None]
"""Called with a frame's index and file once it is on disk (live viewers)."""


class Runner:
    def __init__(self, source: Source, out: str | Path, stages: list[Stage], *,
                 debug: bool = False, force: bool = False, realtime: bool = False) -> None:
        self.source = source
        self.out = Path(out)
        self.stages = order_stages(stages)
        self._product_owner = {name: s.name for name, s in providers(self.stages).items() if name in PRODUCTS}
        self.debug = debug
        self.force = force
        # keep up with the source's own rate: take the newest frame the camera has given
        # by now, dropping those in between (a live feed, not a log)
        self.realtime = realtime
        self._before: dict[int, int] = {}  # frame -> the frame processed before it, where not i-1 (realtime)
        self.timings = Timings()
        self._state_at: dict[str, int] = {}
        self._last: FrameInput | None = None
        self.continuity = Continuity(source)  # which frames follow the one before (cuts)
        self._lock: RunLock | None = None
        self._stage_ms = self._debug_ms = 0.0  # time in stages and in debug drawing, this frame
        # the second core: stages' prefetch() of a frame (the detector's network, stereo
        # matching) and its image decoding run in this thread while the frame before is made
        self._ahead_stages = {s.name for s in self.stages if type(s).prefetch is not Stage.prefetch}
        self._pool: ThreadPoolExecutor | None = None
        self._futures: dict[tuple[str, int], Future] = {}
        self._early: dict[int, FrameInput] = {}  # frames whose work went ahead (their images decode once)

    # -- configuration -------------------------------------------------------------------
    def config(self) -> dict:
        return {"schema_version": SCHEMA_VERSION, "source": self.source.describe(),
                "stages": [{"name": s.name, "config": s.config_dict()} for s in self.stages],
                "debug": self.debug} | ({"realtime": True} if self.realtime else {})

    def _prepare(self) -> str:
        cfg = self.config()
        digest = hashlib.sha256(dumps(cfg).encode()).hexdigest()
        run_json = self.out / "run.json"
        if self.out.exists() and not self.out.is_dir():
            raise InputError(f"output path exists and is not a folder: {self.out}")
        out, src = self.out.resolve(), Path(self.source.path).resolve()
        if out == src or out in src.parents:
            raise InputError(f"--out {self.out} holds the source {src}: a run there would write among its files "
                             "(and --force delete them); choose another folder")
        self.out.mkdir(parents=True, exist_ok=True)
        self._lock = RunLock(self.out)
        if self.realtime and run_json.is_file():
            # which frames a realtime run keeps depends on the host's speed: never resumed
            if not self.force:
                raise InputError(f"{self.out} holds a run; a --realtime run starts afresh: pass --force "
                                 "to replace it or choose another --out")
            run_json.unlink()
            for sub in ("frames", "stages", "state", "inputs", "debug", "files", "images"):
                shutil.rmtree(self.out / sub, ignore_errors=True)
        if run_json.is_file():
            try:
                old = json.loads(run_json.read_text()).get("config_hash")
            except json.JSONDecodeError:
                old = None
            if old != digest:
                if not self.force:
                    raise InputError(f"{self.out} holds a run with another source or configuration; "
                                     "pass --force to replace it or choose another --out")
                for sub in ("frames", "stages", "state", "inputs", "debug", "files", "images"):
                    shutil.rmtree(self.out / sub, ignore_errors=True)
        elif any(p.name != RunLock.NAME for p in self.out.iterdir()) and not self.force:
            raise InputError(f"{self.out} is not empty and holds no twin run; choose another --out or pass --force")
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
        return self._early.get(i) or self.source.frame(i)

    def _ahead(self, stage: Stage, f: FrameInput) -> Future:
        """``stage.prefetch(f)`` in the second thread (once per stage and frame). All of a
        stage's prefetch work goes through that one thread, so it never runs twice at once."""
        key = (stage.name, f.index)
        fut = self._futures.get(key)
        if fut is None:
            def work():
                t0 = time.perf_counter()
                out = stage.prefetch(f)
                self.timings.add(f"{stage.name} ahead", (time.perf_counter() - t0) * 1e3)
                return out
            fut = self._futures[key] = self._pool.submit(work)
        return fut

    def _prefetch(self, i: int, n: int) -> None:
        """Start the work of frame ``i`` that needs only its images, unless it is made already."""
        if self._pool is None or not self._ahead_stages or i >= n or i in self._early or \
                (self.out / "frames" / f"{frame_name(i)}.json").is_file():
            return
        self._early = {k: v for k, v in self._early.items() if k >= i - 1}
        f = self._early[i] = self._frame(i)
        self._pool.submit(lambda: (f.image, f.right))  # decoding, first in the thread's queue
        for stage in self.stages:
            if stage.name in self._ahead_stages:
                self._ahead(stage, f)

    # -- inputs ----------------------------------------------------------------------------
    def _inputs_path(self, i: int) -> Path:
        return self.out / "inputs" / f"{frame_name(i)}.json"

    def _inputs(self, i: int) -> list:
        """What frame ``i`` was made from: name, size and modification time of its image
        files (a video's frames: the video file's)."""
        files = [self.source.left[i]] + ([self.source.right[i]] if self.source.right else [])
        out = []
        for p in files:
            try:
                st = p.stat()
            except OSError:
                continue
            if p.is_file():
                out.append([p.name, st.st_size, st.st_mtime_ns])
        return out

    def _forget_changed(self, n: int) -> None:
        """Where the inputs of a frame made earlier have changed since (an image edited in
        place), that frame and every later one are made again: stateful stages carried
        it forward. Only files this run wrote are removed."""
        for i in range(n):
            p = self._inputs_path(i)
            made = p.is_file() or (self.out / "frames" / f"{frame_name(i)}.json").is_file()
            if not made:
                continue
            try:
                same = p.is_file() and json.loads(p.read_bytes()) == self._inputs(i)
            except ValueError:
                same = False
            if same:
                continue
            print(f"twin: the input of frame {i} differs from the one this run was made from; "
                  f"making frames {i}-{len(self.source) - 1} again", file=sys.stderr)
            for folder in [self.out / d for d in ("frames", "state", "inputs", "images")] + \
                    [d for top in ("stages", "debug", "files") for d in (self.out / top).glob("**/")]:
                for f in folder.glob("*.*") if folder.is_dir() else ():
                    if f.is_file() and f.stem.isdigit() and int(f.stem) >= i:
                        f.unlink()
            self._state_at.clear()
            return

    def _fragment_path(self, stage: Stage, i: int) -> Path:
        return self.out / "stages" / stage.name / f"{frame_name(i)}.json"

    def _checkpoint(self, i: int) -> Path:
        return self.out / "state" / f"{frame_name(i)}.json"

    def _load_checkpoint(self, i: int) -> dict:
        """The encoded states of frame ``i``'s checkpoint by stage ({} where none)."""
        p = self._checkpoint(i)
        if not p.is_file():
            return {}
        try:
            return read_json_object(p)
        except ValueError as e:
            raise InputError(f"not a twin checkpoint: {e}; delete it to recompute") from None

    def _restore(self, stage: Stage, i: int, encoded) -> None:
        try:
            state = decode(encoded, stage.state_types)
            stage.load_state(state)
        except (ValueError, TypeError, KeyError, AttributeError) as e:
            raise InputError(f"{self._checkpoint(i)}: stage '{stage.name}' state does not fit ({e}); "
                             "delete the file to recompute") from None

    def _previous(self, i: int) -> int:
        """The frame processed before frame ``i``: i-1, but for frames dropped in between (realtime)."""
        return self._before.get(i, i - 1)

    def checkpoint(self, i: int) -> dict:
        """The stateful stages' encoded state after frame ``i`` ({} where none): what a
        run of the frames after ``i`` elsewhere starts from (see :meth:`run`'s ``handover``)."""
        return self._load_checkpoint(i)

    def _ensure_state(self, stage: Stage, i: int) -> None:
        """Bring a stateful stage's memory to "after the frame before i"."""
        p = self._previous(i)
        if self._state_at.get(stage.name) == p:
            return
        if i == 0:
            stage.load_state(None)
        else:
            ck = self._load_checkpoint(p)
            if stage.name in ck:
                self._restore(stage, p, ck[stage.name])
            else:  # no checkpoint: replay the stage from the start
                stage.load_state(None)
                self._state_at[stage.name] = -1
                for j in range(i):
                    self._process(j, advance={stage.name}, write=False)
        self._state_at[stage.name] = p

    def _debug_sink(self, pending: list[tuple[str, Any]]):
        """Debug images are only noted while the stage runs: they are drawn and written after
        it, timed in their own row, so drawing never counts in the stage's ms."""
        def sink(name: str, image) -> None:
            if self.debug:
                pending.append((name, image))
        return sink

    def _write_debug(self, stage: Stage, i: int, pending: list[tuple[str, Any]]) -> dict[str, str]:
        """Draw and write a stage's debug images of frame ``i``: colour as JPEG (a debug run
        stays a few MB a frame), single-channel masks as PNG (lossless, and small)."""
        written: dict[str, str] = {}
        for name, image in pending:
            img = image() if callable(image) else image
            suffix = ".png" if img.ndim == 2 else ".jpg"
            rel = Path("debug") / stage.name / name / f"{frame_name(i)}{suffix}"
            write_image(self.out / rel, img, DEBUG_JPEG_QUALITY)
            written[f"{stage.name}/{name}"] = rel.as_posix()
        return written

    def _file_sink(self, stage: Stage, i: int, frag_files: dict[str, str]):
        def sink(name: str, suffix: str, data: bytes) -> None:
            rel = Path("files") / stage.name / name / f"{frame_name(i)}{suffix}"
            atomic_write_bytes(self.out / rel, data)
            frag_files[f"{stage.name}/{name}"] = rel.as_posix()
        return sink

    def _run_stage(self, stage: Stage, f: FrameInput, prev: FrameInput | None, scene: dict,
                   products: dict, sinks: bool = True) -> tuple[dict, dict]:
        """The stage's fragment of frame ``f`` and the products it handed over; with
        ``sinks`` False (a product recomputed on resume) debug images and side files are
        not written again."""
        pending: list[tuple[str, Any]] = []
        frag_files: dict[str, str] = {}
        ctx = Context(f, prev, scene, products, stage=stage.name, providers=self._product_owner)
        if sinks:
            ctx.debug = self._debug_sink(pending)
            ctx.save = self._file_sink(stage, f.index, frag_files)
        if stage.needs_image and f.load_image is not None:
            f.image  # noqa: B018 - decode outside the stage's timing (it is I/O)
            if stage.needs_right and f.load_right is not None:
                f.right  # noqa: B018
        fut = self._ahead(stage, f) if self._pool is not None and stage.name in self._ahead_stages else None

        def call() -> dict:
            if fut is not None:
                ctx.prefetched = fut.result()  # the stage's own error, if it raised there
                del self._futures[(stage.name, f.index)]
            return stage.process(ctx)

        t0 = time.perf_counter()
        frag = self._guarded(stage, f, call)
        ms = (time.perf_counter() - t0) * 1e3
        self.timings.add(stage.name, ms)
        self._stage_ms += ms
        undeclared = sorted(set(ctx.provided) - set(stage.provides))
        if undeclared:
            raise StageError(f"stage '{stage.name}' provided {', '.join(undeclared)}, which it does not declare")
        frag = dict(frag)
        if pending:
            t0 = time.perf_counter()
            frag["debug"] = self._guarded(stage, f, lambda: self._write_debug(stage, f.index, pending))
            ms = (time.perf_counter() - t0) * 1e3
            self._debug_ms += ms
            self._stage_ms += ms  # not the runner's overhead either
        if frag_files:
            frag["files"] = frag_files
        return frag, ctx.provided

    def _guarded(self, stage: Stage, f: FrameInput, call: Callable[[], Any]) -> Any:
        """``call()``, with a failure reported as the stage's on this frame (one line, the
        traceback in the run folder's error.log); bad input and missing products as such."""
        try:
            return call()
        except InputError:
            raise
        except MissingProduct as e:
            raise StageError(str(e)) from None
        except Exception as e:  # noqa: BLE001 - reported with frame and stage, run kept
            said = " ".join(str(e).split())  # one line, whatever the library's message looked like
            try:
                atomic_write_text(self.out / "error.log", traceback.format_exc())
                where = f"traceback in {self.out / 'error.log'}"
            except OSError:  # the disk that made the stage fail may not take the log either
                where = "no traceback: the run folder takes no more files"
            raise StageError(f"stage '{stage.name}' failed on frame {f.index}: {type(e).__name__}: {said} "
                             f"({where})") from None

    def _recompute(self, i: int, run: set[str]) -> set[str]:
        """Stages whose fragments of frame ``i`` exist but that must run again because a
        stage in ``run`` reads a product of theirs (products are not kept on disk)."""
        again: set[str] = set()
        for stage in reversed(self.stages):
            if stage.name not in run and stage.name not in again:
                continue
            for name in (*stage.consumes, *stage.uses):
                owner = self._product_owner.get(name)
                if owner is not None and owner not in run:
                    again.add(owner)
        return again

    def _process(self, i: int, advance: set[str] | None = None, write: bool = True) -> bool:
        """Produce frame ``i``; returns whether anything was computed. Stages in ``advance``
        run even if their fragment exists (replaying state); with ``write`` False only
        their state moves."""
        frame_path = self.out / "frames" / f"{frame_name(i)}.json"
        stored: dict[str, dict] = {}
        for stage in self.stages:
            fp = self._fragment_path(stage, i)
            if fp.is_file():
                stored[stage.name] = json.loads(fp.read_bytes())
        # a stage whose fragment or side files (a point cloud) are gone runs again
        lost = {name for name, frag in stored.items()
                if not all((self.out / p).is_file() for p in frag.get("files", {}).values())}
        run = {s.name for s in self.stages
               if s.name not in stored or s.name in lost or (advance is not None and s.name in advance)}
        f = self._frame(i)
        kept_image = f.image_path is not None or f.load_image is None or \
            (self.out / "images" / f"{frame_name(i)}.jpg").is_file()
        if write and frame_path.is_file() and not run and kept_image:
            return False
        if advance is not None and run - advance:
            missing = sorted(run - advance)
            raise StageError(f"cannot resume: fragment of stage '{missing[0]}' for frame {i} is missing")
        again = self._recompute(i, run)
        active = [s for s in self.stages if s.name in run | again]
        p = self._previous(i)
        follows = i > 0 and any(s.needs_previous or s.stateful for s in active) and \
            self.continuity.follows(self._frame(p), f)
        prev = self._frame(p) if follows and any(s.needs_previous for s in active) else None
        image = f.image_path
        if write and image is None and f.load_image is not None:  # video: keep the frame for the viewers
            image = (Path("images") / f"{frame_name(i)}.jpg").as_posix()
        scene = base_frame(f, image)
        products: dict = {}
        computed: dict[str, object] = {}
        for stage in self.stages:
            frag = stored.get(stage.name)
            if stage.name in run or stage.name in again:
                if stage.stateful and not (advance is not None and stage.name in advance):
                    self._ensure_state(stage, i)
                if stage.stateful and not follows:
                    stage.cut()
                new, provided = self._run_stage(stage, f, prev, scene, products, sinks=stage.name in run and write)
                products.update(provided)
                if stage.stateful:
                    self._state_at[stage.name] = i
                    try:
                        computed[stage.name] = encode(stage.state_dict())
                    except TypeError as e:
                        raise StageError(f"stage '{stage.name}': {e}") from None
                if stage.name in run:
                    frag = new
                    if write:
                        write_json(self._fragment_path(stage, i), frag)
            try:
                merge_fragment(scene, stage, frag)
            except ValueError as e:
                raise StageError(f"frame {i}: {e}") from None
        if computed:
            ck = self._load_checkpoint(i) | computed
            atomic_write_text(self._checkpoint(i), json.dumps(ck, separators=(",", ":")))
        if not write:
            return True
        atomic_write_text(self._inputs_path(i), json.dumps(self._inputs(i)))
        if f.image_path is None and f.load_image is not None and not (self.out / image).is_file():
            write_image(self.out / image, f.image)
        scene["stages"] = [s.name for s in self.stages]
        try:
            doc = Frame.model_validate(scene_document(scene))
        except ValidationError as e:
            first = e.errors()[0]
            where = ".".join(str(x) for x in first["loc"])
            raise StageError(f"frame {i}: the stages' output breaks the scene schema at '{where}': "
                             f"{first['msg']} (stages: {', '.join(scene['stages'])})") from None
        write_json(frame_path, doc.model_dump(mode="json"))
        self._last = f
        return True

    def run(self, progress: bool = True, limit: int | None = None, *, start: int = 0,
            handover: dict | None = None, on_frame: FrameHook | None = None) -> RunSummary:
        """Make frames ``start`` to ``limit`` (default: all). A run of a later part of a
        sequence elsewhere (``twin batch``'s chunks) starts from ``handover``, the
        :meth:`checkpoint` of frame ``start - 1``, and gives the frames a run from the
        start would. ``on_frame`` is called as each frame lands on disk."""
        try:
            return self._run(progress, limit, start, handover, on_frame)
        finally:
            if self._lock is not None:
                self._lock.release()
                self._lock = None

    def _run(self, progress: bool, limit: int | None, start: int, handover: dict | None,
             on_frame: FrameHook | None) -> RunSummary:
        digest = self._prepare()
        n = len(self.source) if limit is None else min(limit, len(self.source))
        if not 0 <= start < max(n, 1):
            raise InputError(f"no frame {start} to start at: the run has frames 0-{n - 1}")
        if handover and start > 0 and not self._checkpoint(start - 1).is_file():
            atomic_write_text(self._checkpoint(start - 1), json.dumps(handover, separators=(",", ":")))
        self._forget_changed(len(self.source))
        computed = reused = dropped = 0
        t0 = time.perf_counter()
        clock = RealtimeClock(self.source, start) if self.realtime else None
        if clock is None and self._ahead_stages:  # a realtime run does not know its next frame
            self._pool = ThreadPoolExecutor(1, thread_name_prefix="twin-ahead")
        # disable=None: tqdm stays silent when stderr is not a terminal (logs, CI)
        bar = tqdm(total=n - start, unit="frame", disable=None if progress else True, desc=self.out.name,
                   dynamic_ncols=True)
        i = start
        try:
            while i < n:
                self._stage_ms = self._debug_ms = 0.0
                t_frame = time.perf_counter()
                self._prefetch(i, n)  # (the first frame's; the others' went ahead with the frame before)
                self._prefetch(i + 1, n)
                if self._process(i):
                    computed += 1
                    # runner overhead: the frame's wall time less the time inside stages
                    self.timings.add("runner", (time.perf_counter() - t_frame) * 1e3 - self._stage_ms)
                    if self.debug:
                        self.timings.add("debug", self._debug_ms)  # all stages' drawing of the frame
                else:
                    reused += 1
                if on_frame is not None:
                    on_frame(i, self.out / "frames" / f"{frame_name(i)}.json")
                step = 1 if clock is None else clock.next(i, n) - i
                if step > 1:
                    self._before[i + step] = i
                    dropped += step - 1
                    bar.set_postfix(dropped=dropped, refresh=False)
                bar.update(step)
                i += step
        finally:
            bar.close()
            if self._pool is not None:
                self._pool.shutdown(wait=True, cancel_futures=True)
                self._pool, self._futures, self._early = None, {}, {}
            seconds = time.perf_counter() - t0
            done = sum(1 for _ in (self.out / "frames").glob("*.json")) if (self.out / "frames").is_dir() else 0
            finished = done >= len(self.source) or (clock is not None and i >= n)
            extra = {"frames_done": done, "computed": computed, "reused": reused,
                     "seconds": round(seconds, 3), "timings_ms": self.timings.summary()}
            if clock is not None:
                extra["dropped"] = dropped
            self._write_run_json(digest, "done" if finished else "incomplete", extra)
        return RunSummary(self.out, n - start, computed, reused, seconds, self.timings.summary(), dropped,
                          {k: list(v) for k, v in self.timings.ms.items()})


class RealtimeClock:
    """The source played at its own rate from the moment the run starts: frame ``j`` is
    there once ``timestamp[j] - timestamp[start]`` seconds have passed."""

    def __init__(self, source: Source, start: int) -> None:
        self.source = source
        self.t0 = time.perf_counter()
        self.ts0 = self._time(start)

    def _time(self, i: int) -> float:
        ts = self.source.timestamps
        return ts[i] if ts else i / self.source.fps

    def next(self, i: int, n: int) -> int:
        """The frame to make after frame ``i``: the newest one out by now, waiting for
        frame ``i + 1`` when the run is ahead of the source; ``n`` at the end."""
        if i + 1 >= n:
            return n
        due = self._time(i + 1) - self.ts0 - (time.perf_counter() - self.t0)
        if due > 0:
            time.sleep(due)
            return i + 1
        now = time.perf_counter() - self.t0 + self.ts0
        j = i + 1
        while j + 1 < n and self._time(j + 1) <= now:
            j += 1
        return j
