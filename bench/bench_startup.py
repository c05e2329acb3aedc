"""Start-up to the first tick and a whole CoPlanner episode, as fresh processes (wall and CPU seconds).

    .venv/bin/python bench/bench_startup.py [--runs 5] [--scenario scenarios/merge.json] [--episode]
        [--compare OTHER_CHECKOUT] [--cold] [--breakdown]

Each run starts ``python -m coplanner_viz simulate SCENARIO --ticks 1`` (``--planner idm``, then
``--planner coplanner``) and, with ``--episode``, the whole 150-tick CoPlanner episode, the commands
interleaved run by run (with ``--compare``, each also in the other checkout, alternating). Wall time depends on
what else the machine runs; the children's CPU time (user + sys) is printed beside it. Targets (issue 38): first
tick <= 2 s; a 150-tick CoPlanner episode <= 8 s wall, start-up included. ``--cold``: each run with empty numba
and ONNX graph caches (a fresh clone without tools/warm.sh). ``--breakdown``: where one CoPlanner first tick
goes, stage by stage in one child (the steps of ``simulate``, stamped), and the floor: the imports and numba's
start that any first tick pays. ``python -X importtime -m coplanner_viz simulate ...`` shows the imports in
detail. COPLANNER_GRAPH=0 in the environment times the torch path (core.graph_denoiser) for comparison.
"""

from __future__ import annotations

import argparse
import gc
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# the floor: what every CoPlanner first tick imports and starts, without this project's code (with the garbage
# collector off, as the CLI's start-up has it: coplanner_viz.startup); torch for comparison: a tick on the CPU
# does not load it (core.runtime)
FLOOR = {
    "python": "pass",
    "import numpy": "import numpy",
    "import torch (not loaded by a CPU tick)": "import torch",
    "import numba": "import numba",
    "import onnxruntime": "import onnxruntime",
    "numba + onnxruntime + shapely, numba's first dispatch": (
        "import onnxruntime, shapely, numba\n"
        "from numba.core.registry import cpu_target\n"
        "cpu_target.target_context.refresh()  # numba's start at its first dispatch (imports scipy.linalg)"
    ),
}


def run(cmd: list[str], cwd: Path = ROOT, env: dict | None = None) -> tuple[float, float]:
    """(wall, CPU) seconds of one child process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(cwd), **(env or {})}
    subprocess.run(cmd, cwd=cwd, check=True, stdout=subprocess.DEVNULL, env=env)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def cold_env(tmp: str, i: int) -> dict:
    """Empty numba and ONNX graph caches for one run."""
    return {"NUMBA_CACHE_DIR": f"{tmp}/numba{i}", "XDG_CACHE_HOME": f"{tmp}/xdg{i}"}


def report(name: str, xs: list[tuple[float, float]]) -> None:
    wall, cpu = [w for w, _ in xs], [c for _, c in xs]
    print(
        f"  {name:45s} wall {statistics.median(wall):6.2f} s [{min(wall):.2f}-{max(wall):.2f}]   "
        f"CPU {statistics.median(cpu):6.2f} s [{min(cpu):.2f}-{max(cpu):.2f}]"
    )


def child(scenario: str) -> None:
    """One CoPlanner first tick, the steps of ``cli_sim.run_episode`` stamped (ms since the parent's spawn)."""
    t0 = float(os.environ.get("STARTUP_T0", time.perf_counter()))
    rows, last = [], [t0]

    def stamp(name: str) -> None:
        now = time.perf_counter()
        rows.append((name, now - last[0]))
        last[0] = now

    stamp("interpreter start")
    gc.disable()  # as coplanner_viz.startup.paused_gc has it in `simulate`: from the imports to the reset
    import coplanner_viz.cli_sim  # noqa: F401  (what `simulate` imports before it runs: metrics, numba, shapely)

    stamp("import coplanner_viz.cli_sim")
    import core.coplanner  # noqa: F401  (the runtime, the scorer stack; torch only where the runtime does not serve)

    stamp("import core.coplanner")
    import numba.core.base
    import numba.core.dispatcher

    import core.runtime
    from core.metrics import compute_metrics
    from core.planners import make_planner
    from core.scenario import load_scene
    from core.simulator import SimConfig, Simulation

    inner: dict[str, list[float]] = {}

    def timed(owner, attr: str, label: str) -> None:
        raw = owner.__dict__[attr] if isinstance(owner, type) else getattr(owner, attr)
        fn = raw.__func__ if isinstance(raw, staticmethod) else raw

        def wrapper(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                inner.setdefault(label, []).append(time.perf_counter() - t)

        setattr(owner, attr, staticmethod(wrapper) if isinstance(raw, staticmethod) else wrapper)

    timed(core.runtime, "read_info", "checkpoint sha256 check")
    timed(core.runtime, "open_runtime", "the runtime file (graphs, sessions, step tables)")
    timed(core.runtime, "ort_session", "ONNX Runtime session")
    timed(core.runtime, "_torch_generator", "the torch Generator (no runtime file: torch, export)")
    timed(numba.core.dispatcher.Dispatcher, "compile", "numba dispatch: cache load or compile, with its start")
    timed(numba.core.base.BaseContext, "refresh", "numba target start (registries, scipy.linalg)")
    scene = load_scene(scenario)
    stamp("load_scene")
    planner = make_planner("coplanner")
    planner.generator  # noqa: B018  (loaded here rather than in reset, to be stamped apart)
    stamp("load_generator (the runtime file)")
    sim = Simulation(scene, planner, SimConfig(mode="nr", ticks=1))
    stamp("planner reset (route; numba's start)")
    gc.freeze()
    gc.enable()
    log = sim.run()
    stamp("first tick")
    compute_metrics(log)
    stamp("compute_metrics")
    total = time.perf_counter() - t0
    r = resource.getrusage(resource.RUSAGE_SELF)
    for name, s in rows:
        print(f"  {name:58s} {s * 1e3:6.0f} ms")
    print("  inside them:")
    for name, xs in inner.items():
        print(f"    {name:56s} {sum(xs) * 1e3:6.0f} ms  ({len(xs)} calls)")
    print(f"  {'total, spawn to exit':58s} {total * 1e3:6.0f} ms   CPU {r.ru_utime + r.ru_stime:.2f} s")


def breakdown(args) -> None:
    for i in range(args.runs):
        print(f"CoPlanner first tick, stamped (run {i + 1} of {args.runs}):")
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT), "STARTUP_T0": repr(time.perf_counter())}
        subprocess.run([sys.executable, __file__, "--child", args.scenario], cwd=ROOT, check=True, env=env)
    print(f"floor, {args.runs} runs each, interleaved (median):")
    out: dict[str, list[tuple[float, float]]] = {k: [] for k in FLOOR}
    for _ in range(args.runs):
        for name, code in FLOOR.items():
            out[name].append(run([sys.executable, "-c", "import gc\ngc.disable()\n" + code]))
    for name, xs in out.items():
        report(name, xs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--scenario", default="scenarios/merge.json")
    ap.add_argument("--episode", action="store_true", help="also the whole 150-tick CoPlanner episode")
    ap.add_argument("--compare", type=Path, help="another checkout (e.g. main's) timed alternately with this one")
    ap.add_argument("--cold", action="store_true", help="empty numba and ONNX graph caches in every run")
    ap.add_argument("--breakdown", action="store_true", help="where one first tick goes, and the floor")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args.child)
    if args.breakdown:
        return breakdown(args)
    base = [sys.executable, "-m", "coplanner_viz", "simulate", args.scenario]
    cmds = {
        "first tick, idm": base + ["--ticks", "1", "--planner", "idm"],
        "first tick, coplanner": base + ["--ticks", "1", "--planner", "coplanner"],
    }
    if args.episode:
        cmds["150-tick episode, coplanner"] = base + ["--ticks", "150", "--planner", "coplanner"]
    roots = {"": ROOT} if args.compare is None else {"this ": ROOT, f"{args.compare.name} ": args.compare.resolve()}
    for root in roots.values():
        run(cmds["first tick, coplanner"], root)  # warm the file cache, numba's on-disk cache and the ONNX graphs
    out: dict[str, list[tuple[float, float]]] = {f"{r}{k}": [] for r in roots for k in cmds}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.runs):
            for name, cmd in cmds.items():
                for label, root in roots.items():
                    env = cold_env(tmp, len(out[f"{label}{name}"]) + 1000 * i) if args.cold else None
                    out[f"{label}{name}"].append(run(cmd, root, env))
    print(f"{args.runs} runs each, interleaved; {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    for name, xs in out.items():
        report(name, xs)


if __name__ == "__main__":
    main()
