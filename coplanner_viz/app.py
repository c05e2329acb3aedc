"""The debugger's commands: ``run`` (closed loop + Rerun + viser panel), ``open`` (a saved .rrd), ``inspect``.

    python -m coplanner_viz scenarios/merge.json               # = run: viewer (native or web) + panel
    python -m coplanner_viz run scenarios/merge.json --headless --ticks 20 --save runs/merge.rrd
    python -m coplanner_viz open runs/merge.rrd [--screenshot out.png]
    python -m coplanner_viz inspect scenarios/merge.json [--headless]

Servers bind to 127.0.0.1 unless --host says otherwise. Without DISPLAY / WAYLAND_DISPLAY the web
viewer is served (its URL is printed); with one the native viewer opens. Ctrl-C ends serving;
the recording is flushed and finalised in a ``finally``, so an interrupted run stays readable.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import rerun as rr

from core.checkpoint_integrity import checkpoint_digest
from core.planners import make_planner
from core.scenario import ScenarioError, load_scene

from . import entities as E
from .blueprint import debugger_blueprint, focus_points, inspector_blueprint
from .cli_knobs import (
    HelpFormatter,
    add_knob_options,
    add_planner_option,
    add_threads_option,
    apply_threads,
    knobs_from_args,
)
from .compare import cmd_compare
from .episode import jump_viewer, load_spec, spec_from_split
from .errors import UserError
from .inspector import log_inspection, scene_warnings
from .logging import DEFAULT_DENOISE_EGO_STRIDE, DEFAULT_DENOISE_STRIDE, make_recording, prepare_save
from .panel import Panel
from .progress import TickProgress
from .session import Knobs, Session
from .startup import paused_gc
from .viewer import check_port_free, has_display, screenshot, start_viewer, url_at, url_host

DEFAULT_VIEWER_PORT = 9876
DEFAULT_WEB_PORT = 9090
DEFAULT_PANEL_PORT = 8080
RUNS_DIR = Path("runs")


# ------------------------------------------------------------------ argument parsing
def _bounded(kind, name: str, lo, hi=None, what: str = "a number"):
    """argparse type: a ``kind`` (int or float) in [lo, hi] (hi None: no upper bound), one-line errors."""

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be {what}, got {text!r}") from None
        if v < lo or (hi is not None and v > hi):
            rng = f">= {lo}" if hi is None else f"in [{lo:g}, {hi:g}]" if kind is float else f"in {lo}..{hi}"
            raise argparse.ArgumentTypeError(f"{name} must be {rng}, got {v}")
        return v

    return parse


def _positive_int(name: str):
    return _bounded(int, name, 1, what="an integer")


_port = _bounded(int, "port", 0, 65535, what="an integer")


def _add_server_options(p: argparse.ArgumentParser, panel: bool = True) -> None:
    g = p.add_argument_group("servers (all bind to --host, 127.0.0.1 by default)")
    g.add_argument(
        "--host",
        default="127.0.0.1",
        help="address the viewer and panel bind to; an all-interfaces address exposes them to the network",
    )
    g.add_argument("--viewer-port", type=_port, default=DEFAULT_VIEWER_PORT, help="gRPC port of the Rerun viewer")
    g.add_argument(
        "--web-port", type=_port, default=DEFAULT_WEB_PORT, help="HTTP port of the Rerun web viewer (headless machines)"
    )
    g.add_argument("--web", action="store_true", help="serve the web viewer even when a display is available")
    if panel:
        g.add_argument("--panel-port", type=_port, default=DEFAULT_PANEL_PORT, help="HTTP port of the viser panel")
        g.add_argument("--no-panel", action="store_true", help="do not start the viser panel")


def add_parser(subparsers) -> None:
    fmt = HelpFormatter
    run = subparsers.add_parser(
        "run",
        help="run a planner closed-loop on a scenario and show it (Rerun + viser panel)",
        description="Run a planner closed-loop on a scenario. Logs every tick (and every denoising step) to Rerun, "
        "opens the viewer (native with a display, web otherwise; URL printed) and the viser panel, and keeps serving "
        "until Ctrl-C. --headless only writes the recording and exits.",
        formatter_class=fmt,
    )
    run.add_argument(
        "scenario",
        nargs="?",
        help="scenario JSON file (e.g. scenarios/merge.json), or an episode file written by 'benchmark' "
        "(its episodes/*.json: replayed with its own planner, mode and knobs)",
    )
    run.add_argument("--split", default=None, help="with --scene: take the scene from this benchmark split")
    run.add_argument(
        "--scene",
        default=None,
        help="with --split: FAMILY:SEED (train / val / test-hard / hard) or a file name of the split",
    )
    run.add_argument(
        "--compare",
        default=None,
        metavar="KNOB=V1,V2[,V3]",
        help="run two or three values of one knob in lockstep from the same seed, bird's-eye views side by side "
        "(e.g. strategy=pivot,direct)",
    )
    run.add_argument(
        "--summary", type=Path, default=None, help="with --compare: also write what differs per tick as markdown"
    )
    g = run.add_argument_group("planner")
    add_planner_option(run, g)
    g.add_argument("--mode", default="nr", choices=("nr", "r"), help="agents: nr = log replay, r = reactive IDM")
    g.add_argument(
        "--ticks", type=_positive_int("ticks"), default=None, help="closed-loop ticks (default: the whole log, <= 150)"
    )
    add_threads_option(run, g)
    add_knob_options(run)
    g = run.add_argument_group("recording")
    g.add_argument(
        "--save", type=Path, default=None, help="write the recording to this .rrd (panel re-runs: PATH.runN.rrd)"
    )
    g.add_argument(
        "--headless", action="store_true", help="only write the recording (default runs/<scenario>.rrd) and exit"
    )
    g.add_argument("--no-denoise", action="store_true", help="do not log the denoising steps (smaller, faster)")
    g.add_argument(
        "--denoise-stride",
        type=_positive_int("denoise-stride"),
        default=DEFAULT_DENOISE_STRIDE,
        help="keep every n-th frame (and the last) of each agent's logged denoising state; every step of every "
        "sample is logged. 1 = full resolution (about 240 MB for 15 s of merge); the default keeps 15 s < 50 MB",
    )
    g.add_argument(
        "--denoise-ego-stride",
        type=_positive_int("denoise-ego-stride"),
        default=DEFAULT_DENOISE_EGO_STRIDE,
        help="the same for the ego's denoising states",
    )
    _add_server_options(run)
    run.set_defaults(func=cmd_run)

    op = subparsers.add_parser(
        "open",
        help="open a saved .rrd recording in the Rerun viewer",
        description="Open a saved recording: the native viewer with a display, the web viewer (URL printed) without. "
        "--screenshot renders it headless to a PNG and exits.",
        formatter_class=fmt,
    )
    op.add_argument("path", type=Path, help="a .rrd file written by 'run'")
    op.add_argument(
        "--screenshot", type=Path, default=None, help="render headless to this PNG and exit (needs a Vulkan driver)"
    )
    op.add_argument("--window-size", default="1600x900", help="window size for --screenshot")
    op.add_argument("--tick", type=int, default=None, help="show this tick (default: the end of the recording)")
    _add_server_options(op, panel=False)
    op.set_defaults(func=cmd_open)

    ins = subparsers.add_parser(
        "inspect",
        help="show a scenario without planning (map, logged tracks, metadata, warnings)",
        description="Log a scenario without planning: map, every logged track over the 'frame' timeline, metadata "
        "(family, recorded agent decisions) and validation warnings. The panel lists the scenarios of the file's "
        "folder; switching loads the chosen one.",
        formatter_class=fmt,
    )
    ins.add_argument("scenario", help="scenario JSON file")
    ins.add_argument("--save", type=Path, default=None, help="write the recording to this .rrd")
    ins.add_argument(
        "--headless",
        action="store_true",
        help="only write the recording (default runs/<scenario>.inspect.rrd) and exit",
    )
    _add_server_options(ins)
    ins.set_defaults(func=cmd_inspect)


# ------------------------------------------------------------------ shared pieces
def load(path: str | Path):
    """Load a scenario; a missing or invalid file raises ScenarioError (one line, exit 2)."""
    p = Path(path)
    if not p.is_file():
        raise ScenarioError(f"{path}: no such scenario file")
    return load_scene(p)


def run_knobs(args) -> Knobs:
    """The run's Knobs: planner, mode, ticks and the knobs given on the command line (checked)."""
    return Knobs(
        planner=args.planner,
        mode=args.mode,
        ticks=args.ticks,
        record_denoising=not args.no_denoise,
        **knobs_from_args(args),
    )


def run_path(save: Path, index: int) -> Path:
    """The file of a session's index-th run: PATH for the first, PATH.runN.rrd after it."""
    return save if index == 0 else save.with_name(f"{save.stem}.run{index}{save.suffix or '.rrd'}")


def recording_factory(grpc_url: str | None, save: Path | None, ticks: int | None = None):
    """factory(name, index, scene) -> RecordingStream streaming to the viewer and/or a file."""

    def make(name: str, index: int, scene) -> rr.RecordingStream:
        rec = make_recording(name, file_only=not grpc_url)
        sinks = []
        if grpc_url:
            sinks.append(rr.GrpcSink(grpc_url))
        if save is not None:
            sinks.append(rr.FileSink(str(run_path(save, index))))
        if not sinks:
            raise ValueError("recording_factory: needs a viewer URL or a file")
        try:
            rec.set_sinks(*sinks, default_blueprint=debugger_blueprint(focus_points(scene, ticks)))
        except RuntimeError as err:  # the file cannot be created or written (e.g. a full disk)
            raise UserError(f"{run_path(save, index) if save else grpc_url}: cannot record: {err}") from None
        return rec

    return make


def _make_planner(name: str, **kw):
    """core.planners.make_planner whose reset() (where CoPlanner loads its checkpoint) reports user errors."""
    try:
        planner = make_planner(name, **kw)
    except (ImportError, FileNotFoundError) as err:  # e.g. a planner module not in this build
        raise UserError(f"planner {name!r} is not available: {err}") from None
    reset = planner.reset

    def checked_reset(scene):
        try:
            reset(scene)
        except RuntimeError as err:
            if type(err).__name__ == "CheckpointError":  # core.generator: missing / corrupt checkpoint
                raise UserError(f"planner {name!r}: {err}") from None
            raise

    planner.reset = checked_reset
    return planner


def run_headless(
    scene,
    knobs,
    path: Path,
    denoise: bool = True,
    stride: int = DEFAULT_DENOISE_STRIDE,
    observers=(),
    ego_stride: int = DEFAULT_DENOISE_EGO_STRIDE,
    make_planner=None,
    on_done=None,
) -> tuple[int, float]:
    """Closed loop straight into a file; returns (ticks, seconds). The file is finalised even on Ctrl-C.

    make_planner: instead of ``_make_planner`` (an episode's exact knobs); on_done(session) runs after the run.
    """
    with paused_gc():  # start-up: the planner's imports (torch), its checkpoint, numba's start
        session = Session(
            scene,
            knobs,
            recording_factory(None, path, knobs.ticks),
            make_planner=make_planner or _make_planner,
            denoise=denoise,
            denoise_stride=stride,
            denoise_ego_stride=ego_stride,
        )
    session.sim.observers.extend(observers)
    t0 = time.perf_counter()
    try:
        session.run_to_end()
    finally:
        try:
            session.close()  # flush + footer: an interrupted run still reads back
        except RuntimeError as err:  # the file writer failed (a full disk): no truncated recording is left
            path.unlink(missing_ok=True)
            raise UserError(f"{path}: cannot write the recording (disk full or unwritable?): {err}") from None
    if on_done is not None:
        on_done(session)
    return session.sim.tick, time.perf_counter() - t0


def resolve_run(args):
    """(scene, knobs, make_planner, spec) of ``run``: a scenario file, an episode file, or --split + --scene.

    An episode (coplanner_viz.episode) brings its own planner, mode, ticks and every knob; its planner
    is rebuilt with exactly those (the panel's changed knobs still apply on top after a reset).
    """
    if args.split or args.scene:
        if args.scenario is not None:
            raise UserError("run: give a scenario or episode file, or --split with --scene, not both")
        if not (args.split and args.scene):
            raise UserError("run: --split and --scene go together (e.g. --split val --scene merge:1000000)")
        knobs = run_knobs(args)
        spec = spec_from_split(args.split, args.scene, knobs.planner, knobs.mode, {}, knobs.ticks)
        return spec.load_scene(), knobs, _make_planner, spec
    if args.scenario is None:
        raise UserError("run: give a scenario file, an episode file, or --split and --scene")
    spec = load_spec(args.scenario) if Path(args.scenario).is_file() else None
    if spec is None:
        return load(args.scenario), run_knobs(args), _make_planner, None
    base = spec.planner_kwargs()
    shown = ("K", "N", "tb", "steps", "strategy", "continuity", "guidance", "aggregator", "seed", "checkpoint")
    shown += ("refine_centerline", "refine_observed")
    knobs = Knobs(
        planner=spec.planner,
        mode=spec.mode,
        ticks=args.ticks or spec.ticks,
        record_denoising=not args.no_denoise,
        **{k: base[k] for k in shown if k in base},
    )
    _check_weights(spec)

    def make(name: str, **kw):
        own = base if name == spec.planner else {k: v for k, v in base.items() if k not in ("refine", "two_stage")}
        return _make_planner(name, **{**own, **kw})

    return spec.load_scene(), knobs, make, spec


def _check_weights(spec) -> None:
    """Warn (one line) when the checkpoint's weights are not the ones the episode ran with."""
    if not spec.weights:
        return
    try:
        now = checkpoint_digest(spec.knobs.get("checkpoint"))
    except Exception as err:
        raise UserError(f"episode checkpoint: {err}") from None
    if now != spec.weights:
        print(f"warning: the episode ran with weights {spec.weights}, the checkpoint has {now}", file=sys.stderr)


def _report_outcome(obs, spec, path: Path | None = None) -> None:
    """After a run (its RerunObserver): its CLS (and the episode's recorded one), the first failure, and for a
    recording file the command that opens it there."""
    if obs.result is None:
        return
    line = f"CLS {obs.result.score:.4f}"
    if spec is not None and spec.score is not None:
        line += f" (episode recorded {spec.score:.4f})"
    if obs.failure is not None:
        line += f"; first failure at tick {obs.failure.tick}: {obs.failure.text}"
        if path is not None:
            line += f"\nopen it there: python -m coplanner_viz open {path} --tick {obs.failure.tick}"
    print(line, flush=True)


# ------------------------------------------------------------------ commands
def cmd_run(args) -> int:
    if getattr(args, "summary", None) is not None and not args.compare:
        raise UserError("--summary: goes with --compare (the summary of what differs between the variants)")
    viewer = None
    if not (args.headless or args.compare):  # the viewer comes up while torch, the scene and the planner load
        if not args.no_panel:
            check_port_free(args.host, args.panel_port, "--panel-port")  # before starting anything
        web = args.web or not has_display()
        viewer = start_viewer(args.host, args.viewer_port, args.web_port, web=web, wait=False)
    try:
        return _cmd_run(args, viewer)
    finally:
        if viewer is not None:
            viewer.stop()


def _cmd_run(args, viewer) -> int:
    apply_threads(args.threads)
    scene, knobs, make, spec = resolve_run(args)
    if args.compare:
        return cmd_compare(args, scene, knobs, make)
    denoise = not args.no_denoise
    if args.headless:
        stem = Path(args.scenario).stem if args.scenario else scene.name.replace(":", "-")
        path = prepare_save(args.save or RUNS_DIR / f"{stem}.rrd")
        ticks = 0
        try:
            with TickProgress(True, scene.name) as bar:  # a bar on a terminal only
                ticks, secs = run_headless(
                    scene,
                    knobs,
                    path,
                    denoise,
                    args.denoise_stride,
                    bar.observers(),
                    args.denoise_ego_stride,
                    make_planner=make,
                    on_done=lambda s: _report_outcome(s.observer, spec, path),
                )
        except KeyboardInterrupt:
            print(f"interrupted; partial recording: {path}", file=sys.stderr)
            return 130
        print(f"{ticks} ticks in {secs:.1f} s; recording: {path}")
        return 0
    return _serve_run(args, scene, knobs, denoise, make, spec, viewer.ready())


def _serve_run(args, scene, knobs, denoise: bool, make=None, spec=None, viewer=None) -> int:
    save = prepare_save(args.save) if args.save else None
    if viewer is None:
        if not args.no_panel:
            check_port_free(args.host, args.panel_port, "--panel-port")  # before starting anything
        viewer = start_viewer(args.host, args.viewer_port, args.web_port, web=args.web or not has_display())
    server = panel = session = None
    try:
        with paused_gc():  # start-up: the planner's imports (torch), its checkpoint, numba's start
            session = Session(
                scene,
                knobs,
                recording_factory(viewer.grpc_url, save, knobs.ticks),
                make_planner=make or _make_planner,
                denoise=denoise,
                denoise_stride=args.denoise_stride,
                denoise_ego_stride=args.denoise_ego_stride,
            )
        print(f"Rerun {'web ' if viewer.web else ''}viewer: {viewer.url}", flush=True)
        if not args.no_panel:
            server = _viser_server(args.host, args.panel_port)
            folder = Path(args.scenario).parent if args.scenario else Path("scenarios")
            panel = Panel(
                server,
                session,
                scenarios=sorted(folder.glob("*.json")),
                load_scene=load_scene,
                current=Path(args.scenario) if args.scenario else None,
            )
            print(f"viser panel: http://{url_host(args.host)}:{server.get_port()}", flush=True)
            panel.submit(panel.act, "run")
        else:
            session.run_to_end()
        if save is not None:
            print(f"recording: {save}", flush=True)
        print("serving; press Ctrl-C to quit", flush=True)
        first_run, reported = session.observer, False
        while viewer.proc.poll() is None:
            if not reported and first_run.result is not None:  # the first run ended: open it at its failure
                reported = True
                _report_outcome(first_run, spec)
                if first_run.failure is not None and not jump_viewer(viewer.grpc_url, first_run.failure.tick):
                    # the web viewer takes no remote commands (nor a #when= link): where to go (viewer.url_at)
                    print(f"at the failure: {url_at(viewer, E.TL_TICK, first_run.failure.tick)}", flush=True)
            time.sleep(0.3)
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        if panel is not None:
            panel.close()
        if session is not None:
            session.close()
        if server is not None:
            server.stop()
        viewer.stop()


def _viser_server(host: str, port: int):
    import viser  # lazy: viser (the panel's server, only with a panel)

    check_port_free(host, port, "--panel-port")  # viser would silently move to the next port
    return viser.ViserServer(host=host, port=port, verbose=False)


def check_rrd(path: Path) -> None:
    """Raise UserError unless path is a readable Rerun recording."""
    if not path.is_file():
        raise UserError(f"{path}: no such recording")
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError as err:
        raise UserError(f"{path}: cannot read: {err.strerror}") from None
    if head != b"RRF2":
        raise UserError(f"{path}: not a Rerun recording (.rrd)")
    try:
        next(iter(rr.chunk.RrdReader(str(path)).stream().to_chunks()), None)
    except Exception as err:
        raise UserError(
            f"{path}: unreadable recording: {str(err).splitlines()[0] if str(err) else type(err).__name__}"
        ) from None


def cmd_open(args) -> int:
    check_rrd(args.path)
    if args.screenshot is not None:
        args.screenshot.parent.mkdir(parents=True, exist_ok=True)
        try:
            where = screenshot(args.path, args.screenshot, args.window_size, args.host, at=args.tick)
        except UserError as err:  # a viewer that cannot start headless says why; name the usual cause
            if "exited with code" in str(err):
                raise UserError(
                    f"screenshot failed (a Vulkan driver such as mesa-vulkan-drivers is needed): {err}"
                ) from None
            raise
        print(f"screenshot: {args.screenshot} ({where['timeline']} {where['time']})")
        return 0
    viewer = start_viewer(
        args.host, args.viewer_port, args.web_port, web=args.web or not has_display(), files=(str(args.path),)
    )
    try:
        print(f"Rerun {'web ' if viewer.web else ''}viewer: {viewer.url}", flush=True)
        if args.tick is not None:
            time.sleep(1.0)  # let the viewer load the file first
            if not jump_viewer(viewer.grpc_url, args.tick):  # the web viewer: a link that opens there
                print(f"at tick {args.tick}: {url_at(viewer, E.TL_TICK, args.tick)}", flush=True)
        print("serving; press Ctrl-C to quit", flush=True)
        while viewer.proc.poll() is None:
            time.sleep(0.3)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
    return 0


def inspect_recording(scene, grpc_url: str | None, save: Path | None) -> rr.RecordingStream:
    """Log one scenario for inspection into a new recording (viewer and/or file); returns it, finalised if file-only."""
    rec = make_recording(f"{scene.name} · inspect")
    sinks = ([rr.GrpcSink(grpc_url)] if grpc_url else []) + ([rr.FileSink(str(save))] if save else [])
    rec.set_sinks(*sinks, default_blueprint=inspector_blueprint(scene.ego.track.xy))
    log_inspection(rec, scene, scene_warnings(scene))
    rec.flush()
    return rec


def cmd_inspect(args) -> int:
    scene = load(args.scenario)
    if args.headless:
        path = prepare_save(args.save or RUNS_DIR / f"{Path(args.scenario).stem}.inspect.rrd")
        inspect_recording(scene, None, path).disconnect()
        print(f"recording: {path}")
        return 0

    save = prepare_save(args.save) if args.save else None
    if not args.no_panel:
        check_port_free(args.host, args.panel_port, "--panel-port")
    viewer = start_viewer(args.host, args.viewer_port, args.web_port, web=args.web or not has_display())
    server = panel = None
    recs = [inspect_recording(scene, viewer.grpc_url, save)]
    try:
        print(f"Rerun {'web ' if viewer.web else ''}viewer: {viewer.url}", flush=True)
        if not args.no_panel:
            server = _viser_server(args.host, args.panel_port)

            def switch(path: Path):
                s = load(path)
                recs.append(inspect_recording(s, viewer.grpc_url, None))
                return s

            folder = Path(args.scenario).parent if args.scenario else Path("scenarios")
            panel = Panel(
                server, None, scenarios=sorted(folder.glob("*.json")), inspect_fn=switch, current=Path(args.scenario)
            )
            panel.draw_scene(scene)
            print(f"viser panel: http://{url_host(args.host)}:{server.get_port()}", flush=True)
        print("serving; press Ctrl-C to quit", flush=True)
        while viewer.proc.poll() is None:
            time.sleep(0.3)
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        for r in recs:
            r.disconnect()
        if panel is not None:
            panel.close()
        if server is not None:
            server.stop()
        viewer.stop()
