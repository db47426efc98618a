"""Live viewing: ``twin run SOURCE --view rerun|viser`` shows each frame as soon as the
runner has written it.

The runner hands over only the frame file's path: the scene JSON stays the contract, and
a thread of the viewer's own loads and shows it, so drawing never holds the stages up.
Rerun streams to the native viewer (with a display) or to ``rerun --serve-web`` (without
one), and writes ``RUN/twin.rrd`` alongside; Viser starts at the first frame and follows
the newest one until the slider or Play takes over.
"""

from __future__ import annotations

import queue
import signal
import sys
import threading
import time
from pathlib import Path

from twin.errors import InputError
from twin.io import temp_beside
from twin.schema import load_frame
from twin.units import DEFAULT_UNITS

from .run_folder import RunFolder, bind_address, check_port, url_host

_END = None  # what close() queues: no more frames


class LiveViewer:
    """Frames queued by :meth:`add` (the runner's thread) are shown by a thread of the
    viewer. A viewer that fails says so once on stderr and lets the run go on."""

    serving = False  # whether the viewer lives in this process (then wait() keeps it up)
    url = ""
    _restore_sigint = False

    def __init__(self, run_dir: str | Path) -> None:
        # SIGTERM ends the run as Ctrl-C would, through close(): no server is left behind
        self._sigterm = signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
        self.run_dir = Path(run_dir)
        self._queue: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._loop, name="twin-live-view", daemon=True)
        self.failed: str | None = None
        self.shown = 0
        self._thread.start()

    def add(self, index: int, path: Path) -> None:
        if self.failed is None:
            self._queue.put(path)

    def _loop(self) -> None:
        while True:
            path = self._queue.get()
            try:
                if path is _END:
                    return
                if self.failed is None:
                    self.show(load_frame(path))
                    self.shown += 1
            except Exception as e:  # noqa: BLE001 - the run goes on without its viewer
                self.failed = " ".join(str(e).split()) or type(e).__name__
                print(f"twin: the live viewer stopped: {self.failed}; the run goes on", file=sys.stderr, flush=True)
            finally:
                self._queue.task_done()

    def show(self, frame) -> None:
        raise NotImplementedError

    def drain(self, timeout: float = 60.0) -> None:
        """Wait until every queued frame is shown."""
        end = time.monotonic() + timeout
        while self._queue.unfinished_tasks and time.monotonic() < end and self._thread.is_alive():
            time.sleep(0.05)

    def wait(self) -> None:
        """Keep serving after the run until Ctrl-C or SIGTERM (a viewer that needs this process)."""
        self.drain()
        if not self.serving:
            return
        print(f"the run is done; still serving at {self.url}  (Ctrl-C to stop)", flush=True)
        try:
            while True:
                time.sleep(0.5)
        except (KeyboardInterrupt, SystemExit):
            # one Ctrl-C stops the viewer; a second must not cut the recording's last write
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            self._restore_sigint = True

    def close(self) -> None:
        self._queue.put(_END)
        self._thread.join(timeout=60)

    def closed(self) -> None:
        """After :meth:`close`'s work: Ctrl-C and SIGTERM act as before."""
        signal.signal(signal.SIGTERM, self._sigterm)
        if self._restore_sigint:
            signal.signal(signal.SIGINT, signal.default_int_handler)


class LiveRerun(LiveViewer):
    """Streams frames to a Rerun viewer and into ``RUN/twin.rrd``."""

    def __init__(self, run_dir: str | Path, *, host: str = "127.0.0.1", port: int | None = None,
                 units: str = DEFAULT_UNITS, display: bool | None = None) -> None:
        from . import rerun_view as rv

        self.rv = rv
        self.units = units
        self.proc = None
        self.grpc_url = None
        if display is None:
            display = rv.has_display()
        if not display:  # the web viewer, up before the run starts so its address can be given now
            check_port(port)
            ip = bind_address(host)
            self.proc = rv.start_on_free_ports(None, ip, port if port is not None else rv.WEB_VIEWER_PORT)
            self.url = self.proc.url
            self.grpc_url = f"rerun+http://{url_host(ip)}:{self.proc.ports[1]}/proxy"
            self.serving = True
            print(f"live Rerun web viewer at {self.url}", flush=True)
        self.writer = None
        self.rec = None
        self.rrd = Path(run_dir) / "twin.rrd"
        self._tmp = None
        super().__init__(run_dir)

    def _start(self) -> None:
        rr = self.rv._rr()
        run = RunFolder(self.run_dir)
        self.rec = rr.RecordingStream(self.rv.APP_ID, recording_id=f"twin-{run.name}", send_properties=False)
        bp = self.rv.blueprint(self.rv.debug_names(run), play_state="following", fps=run.frame_rate())
        if self.proc is None:
            self.rec.spawn(connect=False)
            self.grpc_url = f"rerun+http://127.0.0.1:{self.rv.GRPC_PORT}/proxy"
        self._tmp = temp_beside(self.rrd, "the recording")
        self.rec.set_sinks(rr.GrpcSink(self.grpc_url), rr.FileSink(str(self._tmp)), default_blueprint=bp)
        self.writer = self.rv.RecordingWriter(self.rec, run, flush_every=1, units=self.units)
        self.writer.log_static()

    def show(self, frame) -> None:
        if self.writer is None:
            self._start()
        self.writer.log_frame(frame)

    def close(self) -> None:
        super().close()
        try:
            if self.writer is not None:
                self.writer.finish()
                try:
                    self.rec.flush()
                except RuntimeError:  # the web viewer went first (Ctrl-C reaches it too): the file is kept
                    pass
                self.rec.disconnect()
                self._tmp.replace(self.rrd)  # the recording of what was shown, as twin view would write it
        finally:
            if self._tmp is not None:
                self._tmp.unlink(missing_ok=True)
            if self.proc is not None:
                self.rv.stop_viewer(self.proc)
            self.closed()


class LiveViser(LiveViewer):
    """A Viser server that gains each frame as it is made."""

    def __init__(self, run_dir: str | Path, *, host: str = "127.0.0.1", port: int | None = None,
                 units: str = DEFAULT_UNITS) -> None:
        check_port(port)
        self.host, self.port, self.units = bind_address(host), port if port is not None else 8080, units
        self.twin = None
        self.serving = True
        super().__init__(run_dir)

    def show(self, frame) -> None:
        if self.twin is None:  # the server needs a first frame to set its scene up
            from .viser_view import ViserTwin

            self.twin = ViserTwin(self.run_dir, host=self.host, port=self.port, units=self.units, live=True)
            self.twin.show(len(self.twin.frames) - 1)
            self.url = self.twin.url
            print(f"live Viser at {self.url}", flush=True)
        elif frame.index > self.twin.frames[-1].index:  # the folder held it when the server started
            self.twin.append(frame)

    def close(self) -> None:
        super().close()
        if self.twin is not None:
            self.twin.stop()
        self.closed()


def live_viewer(kind: str, run_dir: str | Path, *, host: str = "127.0.0.1", port: int | None = None,
                units: str = DEFAULT_UNITS) -> LiveViewer:
    """The live viewer ``kind`` ("rerun" or "viser") of the run folder ``run_dir``."""
    if kind == "rerun":
        return LiveRerun(run_dir, host=host, port=port, units=units)
    if kind == "viser":
        return LiveViser(run_dir, host=host, port=port, units=units)
    raise InputError(f"--view is rerun or viser, got '{kind}'")
