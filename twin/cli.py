"""The ``twin`` command line. Bad input ends in one line on stderr and a non-zero exit."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from . import __version__
from .batch import DEFAULT_CHUNK
from .errors import InputError
from .runner import StageError
from .units import DEFAULT_UNITS, SPEED_UNITS

def _stage_registry():
    from twin.stages import STAGES

    return STAGES


def _stages_epilog() -> str:
    from .stage import option_range

    stages = _stage_registry()
    if not stages:
        return "stages: none installed yet (frames then carry camera and ego motion only)"
    lines = ["stages and their options (set with --set STAGE.OPTION=VALUE), default and valid values:"]
    for name, cls in stages.items():
        needed = sorted(needed_stages(cls, stages))
        req = f" (needs {', '.join(needed)})" if needed else ""
        summary = " ".join((cls.__doc__ or "").strip().split("\n\n")[0].split())  # first paragraph, one line
        lines.append(f"  {name}{req}: {summary}")
        for f in dataclasses.fields(cls.Config):
            rng = option_range(f)
            lines.append(f"      {f.name} = {f.default!r}" + (f"  {rng}" if rng is not None and str(rng) else ""))
    return "\n".join(lines)


def needed_stages(cls, registry) -> set[str]:
    """Names of the registered stages that provide what stage class ``cls`` consumes."""
    return {name for name, other in registry.items() if other is not cls
            for item in cls.consumes if item in other.provides}


def build_stages(names: str | None, sets: list[str]):
    """Stage instances for ``--stages a,b`` (dependencies added) with ``--set`` overrides."""
    from .stage import make_config

    registry = _stage_registry()
    wanted = list(registry) if names in (None, "all") else [n.strip() for n in names.split(",") if n.strip()]
    if not wanted:
        raise InputError(f"--stages names no stage (available: {', '.join(registry)})")
    for n in wanted:
        if n not in registry:
            raise InputError(f"unknown stage '{n}' (available: {', '.join(registry) or 'none'})")
    i = 0
    while i < len(wanted):  # add the providers of what the selected stages consume
        for r in sorted(needed_stages(registry[wanted[i]], registry)):
            if r not in wanted:
                wanted.append(r)
        i += 1
    overrides: dict[str, dict[str, str]] = {}
    for s in sets:
        key, sep, value = s.partition("=")
        stage, dot, opt = key.partition(".")
        if not sep or not dot:
            raise InputError(f"--set takes STAGE.OPTION=VALUE, got '{s}'")
        if stage not in wanted:
            raise InputError(f"--set names stage '{stage}', which is not selected")
        overrides.setdefault(stage, {})[opt] = value
    stages = []
    for n in wanted:
        try:
            cfg = make_config(registry[n].Config, overrides.get(n, {}))
        except ValueError as e:
            raise InputError(f"stage '{n}': {e}") from None
        stages.append(registry[n](cfg))
    return stages


def _job(args: argparse.Namespace, source: str, out: str):
    from .batch import Job

    return Job(source=source, out=out, calib=args.calib, kind=args.kind, fps=args.fps, ego=args.ego,
               stills=args.stills, stages=args.stages, sets=tuple(args.set), debug=args.debug, force=args.force,
               realtime=getattr(args, "realtime", False))


def cmd_run(args: argparse.Namespace) -> int:
    if args.limit is not None and args.limit < 1:
        raise InputError(f"--limit must be at least 1, got {args.limit}")
    runner = _job(args, args.source, args.out).runner()
    source = runner.source
    live = None
    if args.view:
        from .viewer.live import live_viewer

        live = live_viewer(args.view, runner.out, host=args.host, port=args.port)
    try:
        summary = runner.run(progress=not args.quiet, limit=args.limit,
                             on_frame=live.add if live is not None else None)
        _print_summary(summary)
        if args.realtime:
            print(f"  kept {summary.computed} of {summary.frames} frames at the source's rate, "
                  f"dropped {summary.dropped}")
        if source.timing == "assumed":  # said once, after the run: an error stays the one line on stderr
            print(f"twin: warning: {source.path} has no frame times: the run assumed {source.fps:g} fps "
                  "(pass --fps to set the rate; run.json records it)", file=sys.stderr)
        if live is not None:
            live.wait()  # the viewer stays up until Ctrl-C
    finally:
        if live is not None:
            live.close()
    return 0


def cmd_batch(args: argparse.Namespace) -> int:
    from . import batch

    seqs = batch.plan(args.sources, args.out, **{k: v for k, v in vars(_job(args, "", "")).items()
                                                 if k not in ("source", "out", "realtime")})
    skipped = [s.name for s in seqs if s.status == "skipped"]
    if skipped:
        print(f"skipping {len(skipped)} finished: {', '.join(skipped)}")
    batch.run_batch(seqs, chunk=args.chunk, address=args.address, cpus=args.cpus, retries=args.retries,
                    progress=not args.quiet)
    doc = batch.summary(seqs)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    path = batch.write_summary(doc, Path(args.out))
    print(batch.table(doc))
    print(f"summary: {path}")
    if doc["failed"]:
        raise StageError(f"{doc['failed']} of {len(seqs)} sequences failed: " + "; ".join(
            f"{r['name']}: {r['error']}" for r in doc["sequences"] if r["status"] == "failed"))
    return 0


def _print_summary(summary) -> None:
    print(f"wrote {summary.frames} frames to {summary.out}/frames "
          f"({summary.computed} computed, {summary.reused} kept) in {summary.seconds:.1f} s")
    for name, t in summary.timings.items():
        print(f"  {name:<12} {t['mean_ms']:8.2f} ms/frame (p90 {t['p90_ms']:.2f})")


def cmd_synth(args: argparse.Namespace) -> int:
    from .synth import synthesize

    if args.frames < 1:
        raise InputError("--frames must be at least 1")
    out = synthesize(Path(args.out), frames=args.frames, seed=args.seed, preset=args.preset,
                     progress=not args.quiet, cones=args.cones, markings=args.markings)
    print(f"wrote {args.frames} synthetic frames ({args.preset}, seed {args.seed}) to {out}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from .runner import Runner
    from .sources import open_source
    from .synth import synthesize
    from .validate import validate_run

    out = Path(args.out)
    data = synthesize(out / "synth", frames=args.frames, seed=args.seed, preset=args.preset,
                      progress=not args.quiet)
    source = open_source(data)
    source.choose_ego("images")  # as a run of real footage would: the twin's own ego motion
    summary = Runner(source, out / "run", build_stages(None, []), force=True).run(progress=not args.quiet)
    _print_summary(summary)
    errors, count = validate_run(summary.out)
    if errors:
        raise StageError(f"{len(errors)} invalid frame(s) in {summary.out}: {errors[0]}")
    print(f"run folder: {summary.out} ({count} frames, all valid)")
    from .viewer.rerun_view import write_recording_and_print

    write_recording_and_print(summary.out, Path(args.rrd) if args.rrd else out / "demo.rrd")
    return 0


def cmd_validate(args: argparse.Namespace) -> int:
    from .validate import validate_run

    errors, count = validate_run(Path(args.run_dir))
    for e in errors:
        print(e, file=sys.stderr)
    if errors:
        print(f"{len(errors)} problem(s) in {args.run_dir}", file=sys.stderr)
        return 1
    print(f"{count} frames valid in {args.run_dir}")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from .calibrate import calibrate_chessboard

    if args.road is not None and args.pitch is not None:
        raise InputError("give --pitch or --road, not both: --road measures the pitch")
    # the road plane comes from the ego stage (mono), each frame's own: the median smooths
    ego = build_stages("ego", ["ego.method=mono", "ego.ground_smoothing=1"])[0] if args.road else None
    calibrate_chessboard(args.images, args.board, args.square, Path(args.out), height=args.height,
                         pitch=args.pitch or 0.0, road=Path(args.road) if args.road else None, road_stage=ego)
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    metrics = args.eval_module.run(args)
    print(json.dumps(metrics, sort_keys=True))  # the contract: metrics on the last stdout line
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    if args.port is not None and not 1 <= args.port <= 65535:
        raise InputError(f"--port must be a port between 1 and 65535, got {args.port}")
    if args.viser:
        if args.save or args.serve:
            raise InputError("--save and --serve go with --rerun; --viser serves the run itself")
        from .viewer.viser_view import serve

        serve(args.run_dir, host=args.host, port=args.port if args.port is not None else 8080,
              frames_dir=args.frames_dir, play=args.play, units=args.units)
        return 0
    if args.save and args.serve:
        raise InputError("choose one of --save FILE.rrd and --serve")
    from .viewer.rerun_view import view

    return view(args.run_dir, save=args.save, serve=args.serve, host=args.host, port=args.port,
                frames_dir=args.frames_dir, image_format=args.image_format, units=args.units)


def cmd_render(args: argparse.Namespace) -> int:
    from .viewer.video import render_run

    stats = render_run(args.run_dir, args.out, fps=args.fps, width=args.width, units=args.units,
                       frames_dir=args.frames_dir, progress=not args.quiet)
    w, h = stats.size
    print(f"wrote {stats.path}: {stats.frames} frames, {w}x{h} at {stats.fps:g} fps, "
          f"{stats.ms_per_frame:.1f} ms/frame")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from .export import export

    print(export(args.run_dir, args.format, args.out, progress=not args.quiet))
    return 0


def cmd_schema(args: argparse.Namespace) -> int:
    from .schema import schema_text

    sys.stdout.write(schema_text())
    return 0


def _source_options(r: argparse.ArgumentParser) -> None:
    """The options of ``twin run`` and ``twin batch`` that open sources and build stages."""
    r.add_argument("--calib", help="calibration file (twin YAML/JSON or KITTI .txt); needed where the layout has none")
    r.add_argument("--kind", help="source kind instead of auto-detection: video, images, stereo, synthetic, "
                                  "kitti-raw, kitti-tracking, kitti-odometry, kitti-object")
    r.add_argument("--stages", help="comma-separated stages (default: all); required stages are added")
    r.add_argument("--set", action="append", default=[], metavar="STAGE.OPTION=VALUE", help="stage option")
    r.add_argument("--debug", action="store_true", help="write per-stage debug images")
    r.add_argument("--fps", type=float, help="frame rate of the source, for image folders without frame times "
                                             "(overrides any timing the source has)")
    r.add_argument("--stills", action="store_true",
                   help="the frames are unrelated pictures, not a video: no tracks, speeds or motion across them "
                        "(gaps in a folder's numbering and scene cuts in the images are found without it)")
    r.add_argument("--ego", choices=("images", "gps", "poses", "synthetic"), default="images",
                   help="where the ego motion comes from: estimated from the images by the ego stage (default; "
                        "stereo odometry with a right camera, else the road's motion), or the source's own GPS "
                        "(KITTI raw/tracking oxts), poses (KITTI odometry) or synthetic truth")
    r.add_argument("--force", action="store_true", help="replace a run made with another configuration")


def parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    p = argparse.ArgumentParser(
        prog="twin", formatter_class=fmt,
        description="Driving video (mono or stereo, calibrated) to a per-frame 3D digital twin.\n"
                    "Stages write per-frame scene JSON; viewers and evaluations read it.",
        epilog="start with:  twin demo        (a synthetic sequence through every stage)")
    p.add_argument("--version", action="version", version=f"twin {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    d = sub.add_parser("demo", help="synthesise a sequence, run every stage on it and write a Rerun recording",
                       formatter_class=fmt)
    d.add_argument("--out", default="twin-demo", help="folder for the synthetic data and the run (default: %(default)s)")
    d.add_argument("--frames", type=int, default=60, help="number of frames (default: %(default)s)")
    d.add_argument("--seed", type=int, default=0, help="scene seed (default: %(default)s)")
    d.add_argument("--preset", choices=("small", "kitti"), default="small", help="image size preset (default: %(default)s)")
    d.add_argument("--rrd", help="Rerun recording to write at the end (default: OUT/demo.rrd)")
    d.add_argument("--quiet", action="store_true", help="no progress bars")
    d.set_defaults(func=cmd_demo)

    r = sub.add_parser("run", help="run stages on a video, image folder, stereo folders or a KITTI layout",
                       formatter_class=fmt, epilog=_stages_epilog())
    r.add_argument("source", help="video file, image folder, stereo folder (left/ right/), KITTI raw/tracking/"
                                  "odometry/object folder, or a 'twin synth' folder")
    r.add_argument("--out", required=True, help="run folder to write (resumed if it holds the same run)")
    _source_options(r)
    r.add_argument("--limit", type=int, help="process only the first N frames")
    r.add_argument("--realtime", action="store_true",
                   help="keep up with the source's own rate, as with a live camera: frames that come while one "
                        "is made are dropped (and counted); such a run starts afresh")
    r.add_argument("--view", choices=("rerun", "viser"),
                   help="show each frame as soon as it is made: Rerun (native viewer with a display, else its web "
                        "viewer) or Viser in the browser; served on after the run until Ctrl-C")
    r.add_argument("--host", default="127.0.0.1", help="address the --view server listens on (default: %(default)s)")
    r.add_argument("--port", type=int, help="port of the --view server (default: Viser 8080, Rerun web 9090)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=cmd_run)

    b = sub.add_parser("batch", help="run many sequences on Ray: one run folder per source, chunks in parallel",
                       formatter_class=fmt,
                       epilog="examples:\n  twin batch logs/drive1 logs/drive2 --out runs\n"
                              "  twin batch logs/* --out runs --address ray://head:10001 --chunk 200\n"
                              "A sequence whose run under --out is done with the same options is skipped; "
                              "runs/batch.json holds the summary.")
    b.add_argument("sources", nargs="+", help="sources as for 'twin run', each to --out/NAME (NAME: its folder's name)")
    b.add_argument("--out", required=True, help="folder of the run folders")
    _source_options(b)
    b.add_argument("--chunk", type=int, default=DEFAULT_CHUNK,
                   help="frames per task; a sequence's chunks run one after another, handing the trackers' "
                        "state on (default: %(default)s)")
    b.add_argument("--address", help="an existing Ray cluster (default: start a local one)")
    b.add_argument("--cpus", type=int, help="CPUs of the local Ray (default: all)")
    b.add_argument("--retries", type=int, default=3, help="retries of a task whose worker died (default: %(default)s)")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.set_defaults(func=cmd_batch)

    s = sub.add_parser("synth", help="render a synthetic stereo sequence with exact ground-truth scenes")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--frames", type=int, default=60, help="number of frames (default: %(default)s)")
    s.add_argument("--seed", type=int, default=0, help="scene seed (default: %(default)s)")
    s.add_argument("--preset", choices=("small", "kitti"), default="small",
                   help="small = 640x360 for tests, kitti = 1242x375 for benchmarks (default: %(default)s)")
    s.add_argument("--cones", action="store_true",
                   help="add a row of traffic cones at the ego lane's edge every block (the rest is unchanged)")
    s.add_argument("--markings", action="store_true",
                   help="paint stop lines, crosswalks and lane arrows on the road every block (the rest is unchanged)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_synth)

    c = sub.add_parser("calibrate", help="intrinsics and distortion from chessboard images")
    c.add_argument("images", nargs="+", help="chessboard images or folders of them")
    c.add_argument("--board", default="9x6", help="inner corners per row x per column (default: %(default)s)")
    c.add_argument("--square", type=float, default=0.025, help="square size in metres (default: %(default)s)")
    c.add_argument("--out", required=True, help="calibration file to write (.yaml or .json)")
    c.add_argument("--height", type=float, default=1.5, help="camera height above the road, m (default: %(default)s)")
    c.add_argument("--pitch", type=float, help="downward camera pitch, rad (default: 0, or measured with --road)")
    c.add_argument("--road", metavar="DIR", help="frames of a drive with this camera (video or image folder): "
                                                 "measure the camera's pitch and roll to the road from them")
    c.set_defaults(func=cmd_calibrate)

    v = sub.add_parser("validate", help="check every frame of a run folder against the scene schema")
    v.add_argument("run_dir", help="run folder written by 'twin run' or 'twin demo'")
    v.set_defaults(func=cmd_validate)

    w = sub.add_parser("view", help="show a run's 3D twin: a Rerun recording (native or web viewer) or Viser",
                       formatter_class=fmt,
                       epilog="examples:\n  twin view RUN --rerun --save twin.rrd   then: rerun twin.rrd\n"
                              "  twin view RUN --rerun --serve          Rerun web viewer at http://127.0.0.1:9090\n"
                              "  twin view RUN --viser                  Viser at http://127.0.0.1:8080")
    w.add_argument("run_dir", help="run folder (frames/), or a 'twin synth' folder (truth/)")
    which = w.add_mutually_exclusive_group()
    which.add_argument("--rerun", action="store_true", help="Rerun recording (the default)")
    which.add_argument("--viser", action="store_true", help="serve a Viser browser scene")
    w.add_argument("--save", metavar="FILE.rrd", help="write the recording there and stop")
    w.add_argument("--serve", action="store_true", help="serve the recording in the Rerun web viewer")
    w.add_argument("--host", default="127.0.0.1", help="address to bind the servers to (default: %(default)s)")
    w.add_argument("--port", type=int, help="port of the Viser server (default 8080) or of the Rerun web viewer "
                                            "(default 9090); a busy one is replaced by a free one")
    w.add_argument("--frames-dir", help="frame folder inside RUN_DIR (default: frames/, else truth/)")
    w.add_argument("--image-format", choices=("jpeg", "keep", "none"), default="jpeg",
                   help="camera images in the recording: JPEG, lossless PNG of the decoded pixels (keep), "
                        "or none (default: %(default)s)")
    w.add_argument("--play", action="store_true", help="Viser: start playing at once")
    w.add_argument("--units", choices=tuple(SPEED_UNITS), default=DEFAULT_UNITS,
                   help="speeds in labels and panels: m/s, km/h or mph (the scene keeps m/s; default: %(default)s)")
    w.set_defaults(func=cmd_view)

    from .export import help_lines

    x = sub.add_parser("export", help="write a run's scene as CSV, KITTI tracking results, OpenLABEL or MCAP",
                       formatter_class=fmt,
                       description="Write a run folder's scene (frames/*.json) in another tool's format, to one file.",
                       epilog="formats:\n" + help_lines() + "\n\nexamples:\n"
                              "  twin export RUN --format csv --out RUN.csv              a table for Blender, pandas\n"
                              "  twin export RUN --format kitti --out results/0000.txt   KITTI's tracking devkit\n"
                              "  twin export RUN --format openlabel --out RUN.json       ASAM OpenLABEL 1.0\n"
                              "  twin export RUN --format mcap --out RUN.mcap            Foxglove, Lichtblick "
                              "(pip install \"twin[export]\")")
    x.add_argument("run_dir", help="run folder written by 'twin run' or 'twin demo' (or a 'twin synth' folder)")
    x.add_argument("--format", required=True, metavar="FORMAT", help="csv, kitti, openlabel or mcap (see below)")
    x.add_argument("--out", required=True, metavar="FILE", help="file to write (replaced whole once the export is done)")
    x.add_argument("--quiet", action="store_true", help="no progress bar")
    x.set_defaults(func=cmd_export)

    rd = sub.add_parser("render", help="write a run as an annotated video: the camera beside a bird's-eye view",
                        formatter_class=fmt,
                        epilog="example:\n  twin render RUN --out RUN.mp4 --units kmh --width 1280")
    rd.add_argument("run_dir", help="run folder (frames/), or a 'twin synth' folder (truth/)")
    rd.add_argument("--out", required=True, metavar="VIDEO.mp4", help="video to write (MPEG-4, mp4v)")
    rd.add_argument("--fps", type=float, help="frame rate of the video (default: the run's)")
    rd.add_argument("--width", type=int, help="width of the video in px, camera and bird's-eye view together "
                                              "(default: the camera image at its own size)")
    rd.add_argument("--units", choices=tuple(SPEED_UNITS), default=DEFAULT_UNITS,
                    help="speeds shown: m/s, km/h or mph (default: %(default)s)")
    rd.add_argument("--frames-dir", help="frame folder inside RUN_DIR (default: frames/, else truth/)")
    rd.add_argument("--quiet", action="store_true", help="no progress bar")
    rd.set_defaults(func=cmd_render)

    sc = sub.add_parser("schema", help="print the scene JSON Schema")
    sc.set_defaults(func=cmd_schema)

    e = sub.add_parser("eval", help="accuracy evaluations on real or synthetic data (last stdout line: JSON metrics)")
    esub = e.add_subparsers(dest="evaluation", required=True, metavar="EVALUATION")
    from .eval import EVALUATIONS, load

    for name in EVALUATIONS:
        module = load(name)
        ep = esub.add_parser(name, help=module.HELP, description=module.HELP, formatter_class=fmt)
        module.add_arguments(ep)
        ep.set_defaults(func=cmd_eval, eval_module=module)
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        return args.func(args)
    except (InputError, StageError) as e:
        print(f"twin: error: {e}", file=sys.stderr)
        return 2 if isinstance(e, InputError) else 1
    except KeyboardInterrupt:
        print("twin: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 141
    except OSError as e:  # the file system said no: read-only, full, not a folder, ...
        where = f": {e.filename}" if e.filename else ""
        print(f"twin: error: {e.strerror or e}{where}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
