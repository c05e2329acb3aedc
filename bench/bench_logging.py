"""Cost of the visual debugger's logging on the merge scenario (medians over repeats).

    .venv/bin/python bench/bench_logging.py [--ticks 150] [--overhead-ticks 30] [--repeats 3] [--checkpoint DIR]

Measures, for CoPlanner closed-loop on scenarios/merge.json:
  1. one fully logged run of --ticks (150 = 15 s): the size of its .rrd, and the logging share
     measured inside it (time spent in the observer / planner wall time; robust to machine load);
  2. wall time of --overhead-ticks without any logging (record_denoising off, no observer) vs
     logging everything (every denoising step of every tick, the TickRecord, metrics) into an .rrd,
     interleaved A B A B ... so load from other processes hits both alike (medians); both for the whole run
     and for its ticks alone (first tick's start to last tick's state: no recording set-up, end-of-run
     metrics or final flush), the figure the target is about;
  3. the time the native viewer needs to open the 15 s recording and render it (headless screenshot).
Targets (issues 6, 38): the ticks' overhead <= 30 %, .rrd <= 50 MB for 15 s, open <= 5 s.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from coplanner_viz.app import recording_factory  # noqa: E402
from coplanner_viz.cli_knobs import one_blas_thread  # noqa: E402
from coplanner_viz.logging import DEFAULT_DENOISE_EGO_STRIDE, DEFAULT_DENOISE_STRIDE, RerunObserver  # noqa: E402
from coplanner_viz.viewer import free_port, viewer_binary  # noqa: E402
from core.planners import make_planner  # noqa: E402
from core.scenario import load_scene  # noqa: E402
from core.simulator import SimConfig, SimObserver, Simulation  # noqa: E402


class TimedObserver(RerunObserver):
    """RerunObserver that adds up its own time."""

    spent = 0.0

    def on_plan(self, *a, **k):
        t0 = time.perf_counter()
        super().on_plan(*a, **k)
        self.spent += time.perf_counter() - t0

    def on_end(self, *a, **k):
        t0 = time.perf_counter()
        super().on_end(*a, **k)
        self.spent += time.perf_counter() - t0


class TickClock(SimObserver):
    """Wall time from the first tick's start to the last tick's new state: the ticks alone, without the
    recording's set-up (map), the end-of-run metrics and the final flush. Listed last, so it includes the
    logger's work of each tick."""

    start = end = None

    def on_tick_start(self, sim, tick, obs):
        if self.start is None:
            self.start = time.perf_counter()

    def on_state(self, sim, tick):
        self.end = time.perf_counter()


def run(scene, ticks: int, checkpoint, log_to: Path | None, stride: int, ego_stride: int, record=None) -> dict:
    """One closed loop; record: the planner's record_denoising (default: on when logging)."""
    knobs = {"checkpoint": checkpoint} if checkpoint else {}
    record = log_to is not None if record is None else record
    planner = make_planner("coplanner", record_denoising=record, **knobs)
    observers, rec = [], None
    if log_to is not None:
        rec = recording_factory(None, log_to, ticks)("bench", 0, scene)
        observers.append(
            TimedObserver(rec, info={"run": "bench"}, denoise_stride=stride, denoise_ego_stride=ego_stride)
        )
    clock = TickClock()
    sim = Simulation(scene, planner, SimConfig(ticks=ticks), observers=[*observers, clock])
    t0, c0 = time.perf_counter(), time.process_time()
    sim.run()
    if rec is not None:
        rec.flush()
        rec.disconnect()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0  # cpu: all threads of this process
    out = {"wall_s": wall, "cpu_s": cpu, "planner_s": float(sum(sim.wall)), "ticks_s": clock.end - clock.start}
    if observers:
        out["observer_s"] = observers[0].spent
        out["rrd_mb"] = log_to.stat().st_size / 1e6
    return out


def open_time(rrd: Path, png: Path) -> float:
    cmd = [viewer_binary(), str(rrd), "--headless", "--screenshot-to", str(png), "--window-size", "1600x900"]
    cmd += ["--bind", "127.0.0.1", "--port", str(free_port())]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", type=Path, default=REPO / "scenarios" / "merge.json")
    ap.add_argument(
        "--ticks", type=int, default=150, help="ticks of the logged run for size and open time (150 = 15 s)"
    )
    ap.add_argument("--overhead-ticks", type=int, default=30, help="ticks of each run of the wall-time comparison")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--stride", type=int, default=DEFAULT_DENOISE_STRIDE, help="--denoise-stride")
    ap.add_argument("--ego-stride", type=int, default=DEFAULT_DENOISE_EGO_STRIDE, help="--denoise-ego-stride")
    ap.add_argument("--checkpoint", default=None, help="generator checkpoint folder (default: shipped)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    ap.add_argument(
        "--threads", type=int, default=0, help="torch threads (1 keeps CPU times stable on a loaded machine)"
    )
    ap.add_argument("--skip-full", action="store_true", help="only the wall/CPU comparison (no 15 s run, no open time)")
    args = ap.parse_args()
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    one_blas_thread()  # numpy's BLAS as `run` has it (coplanner_viz.cli_knobs.apply_threads)
    os.environ.setdefault("XDG_CONFIG_HOME", tempfile.mkdtemp())
    scene = load_scene(args.scenario)
    base, recorded, logged = [], [], []
    with tempfile.TemporaryDirectory() as d:
        full_rrd, rrd = Path(d) / "full.rrd", Path(d) / "bench.rrd"
        full, opens = {"rrd_mb": float("nan"), "observer_s": float("nan"), "planner_s": 1.0}, [float("nan")]
        if not args.skip_full:
            full = run(scene, args.ticks, args.checkpoint, full_rrd, args.stride, args.ego_stride)
            print(f"logged {args.ticks} ticks: {full['wall_s']:.1f} s, {full['rrd_mb']:.1f} MB", flush=True)
            opens = [open_time(full_rrd, Path(d) / f"open{i}.png") for i in range(args.repeats)]
        for i in range(args.repeats):
            base.append(run(scene, args.overhead_ticks, args.checkpoint, None, args.stride, args.ego_stride))
            recorded.append(run(scene, args.overhead_ticks, args.checkpoint, None, args.stride, args.ego_stride, True))
            logged.append(run(scene, args.overhead_ticks, args.checkpoint, rrd, args.stride, args.ego_stride))
            b, lg = base[-1], logged[-1]
            print(
                f"repeat {i}: plain {b['wall_s']:.1f} s wall / {b['cpu_s']:.1f} s cpu, "
                f"core recording the denoising only {recorded[-1]['wall_s']:.1f} s wall, "
                f"logged {lg['wall_s']:.1f} s wall / {lg['cpu_s']:.1f} s cpu; ticks alone {b['ticks_s']:.2f} -> "
                f"{lg['ticks_s']:.2f} s",
                flush=True,
            )
    med = lambda rows, key: statistics.median(r[key] for r in rows)  # noqa: E731
    figures = {
        "ticks": args.ticks,
        "overhead_ticks": args.overhead_ticks,
        "repeats": args.repeats,
        "torch_threads": args.threads or "default",
        "denoise_stride": args.stride,
        "denoise_ego_stride": args.ego_stride,
        "rrd_mb": full["rrd_mb"],
        "observer_share_of_planner": full["observer_s"] / full["planner_s"],
        "wall_plain_s": med(base, "wall_s"),
        "wall_logged_s": med(logged, "wall_s"),
        "overhead_wall": med(logged, "wall_s") / med(base, "wall_s") - 1.0,
        "ticks_plain_s": med(base, "ticks_s"),
        "ticks_logged_s": med(logged, "ticks_s"),
        "overhead_ticks_wall": med(logged, "ticks_s") / med(base, "ticks_s") - 1.0,
        "planner_plain_s": med(base, "planner_s"),  # the planner's own time in those runs
        "planner_logged_s": med(logged, "planner_s"),
        "wall_record_only_s": med(recorded, "wall_s"),
        "overhead_wall_core_record_only": med(recorded, "wall_s") / med(base, "wall_s") - 1.0,
        "cpu_plain_s": med(base, "cpu_s"),
        "cpu_logged_s": med(logged, "cpu_s"),
        "overhead_cpu": med(logged, "cpu_s") / med(base, "cpu_s") - 1.0,
        "open_screenshot_s": statistics.median(opens),
    }
    share = figures["observer_share_of_planner"]
    print(json.dumps(figures, indent=2))
    print(
        f"ticks alone {figures['overhead_ticks_wall'] * 100:+.1f} % wall (target <= 30 %), observer {share * 100:.1f} % "
        f"of planner time; the whole run (set-up, metrics, flush) {figures['overhead_wall'] * 100:+.1f} % wall, "
        f"{figures['overhead_cpu'] * 100:+.1f} % cpu; "
        f".rrd {figures['rrd_mb']:.1f} MB (<= 50), open + render {figures['open_screenshot_s']:.1f} s (<= 5)"
    )
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
