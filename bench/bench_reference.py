"""Speed as same-run ratios to one sample of the public Diffusion Planner's network (``dp_reference.py``).

    .venv/bin/python bench/bench_reference.py [--rounds 15] [--ticks 4] [--threads 1,2] [--scenario scenarios/merge.json]
                                              [--ops]

Machines and their loads differ from day to day and from thread count to thread count, so no figure
here is scaled to another machine: every contender is timed interleaved with the reference in one
process (round-robin, each round at every thread count in turn, a 50 ms pause before each timed call so that
one contender's spinning OpenMP workers do not slow the next), each round's time is divided by that
round's reference sample, and the script prints the median and the min-max of those ratios. The
contenders, on the scenario (merge by default), per thread count:

- the reference, one sample, at full occupancy (every agent, static, lane and route slot valid) and at
  the scenario's own (its valid context agents, lanes and route lanes as our feature builder finds them,
  no static objects; the published encoders skip padded slots);
- our sampling round: build_features + encode + K = 3 anchors + K x N = 9 branches, 10 steps each, as a tick
  samples it (``core.runtime.GraphRuntime``: numpy around the ONNX Runtime graphs); the same round through the torch
  Generator's graph path (the same samples, torch's dispatch around the graphs); and with the network on torch
  instead of ONNX Runtime (``core.graph_denoiser``);
- a CoPlanner tick (``Simulation.step``, closed loop, log-replay agents) without and with refine; each
  round times ``--ticks`` consecutive ticks and keeps their median. Its scoring part (pre-filter +
  Stage 2, from the tick's own ``timings_ms``) is printed in ms.

Our contenders run torch on one thread whatever the thread count set (``core.generator.one_thread``: a
tick's tensors are too small for a second thread, whose parallel regions wait on a busy core), and ONNX
Runtime on the calling thread, and numpy's BLAS on one thread (as every command); so at 2 threads only the
reference uses both.

``--ops`` then profiles the round's 22 graph calls with ONNX Runtime's profiler (``graph_ops``): the time per
operator type; the MatMul nodes' FLOPs, time and rate beside one large MatMul in the same process (this core's
rate, for comparison), and their time and the other nodes' as ratios to the reference sample. Profiled times
include the profiler's few microseconds a node.

Targets (issue 38, 1 thread): tick w/o refine <= 0.25, w/ refine <= 0.30, round <= 0.12 of one
reference sample at full occupancy.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from dp_reference import Occupancy, build, one_sample  # noqa: E402

from coplanner_viz.cli_knobs import one_blas_thread  # noqa: E402
from core import graph_denoiser  # noqa: E402
from core.coplanner import CoPlanner, CoPlannerConfig  # noqa: E402
from core.generator import Generator  # noqa: E402
from core.noise import Noise  # noqa: E402
from core.observation import observation_from_log  # noqa: E402
from core.scenario import load_scene  # noqa: E402
from core.simulator import SimConfig, Simulation  # noqa: E402

TARGETS = {"round": 0.12, "tick": 0.25, "tick_refine": 0.30}  # ratio to one reference sample, full occupancy


def busy_cpus(seconds: float = 1.0) -> float:
    """CPUs' worth of work other processes did over ``seconds`` (Linux /proc/stat). NaN where missing."""

    def sample():
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
        return sum(v), v[3] + v[4]  # total, idle + iowait

    try:
        (t0, i0), _, (t1, i1) = sample(), time.sleep(seconds), sample()
    except OSError:
        return float("nan")
    return (os.cpu_count() or 1) * (1.0 - (i1 - i0) / max(t1 - t0, 1))


SETTLE_S = 0.05  # pause before each timed call (``ms``)


def ms(fn) -> float:
    """fn's wall time [ms], after a ``SETTLE_S`` pause: torch's OpenMP workers spin for a while after a parallel
    region (libgomp's default wait policy), and after the reference at 2 threads they took a core from the
    contender timed next (our round 119 ms after a reference sample against 53 ms without; 64 against 66 ms
    with a 50 ms pause)."""
    time.sleep(SETTLE_S)
    t0 = time.perf_counter()
    fn()
    return (time.perf_counter() - t0) * 1e3


def spread(xs: list[float], fmt: str = ".3f") -> str:
    """'median [min-max]'."""
    return f"{statistics.median(xs):{fmt}} [{min(xs):{fmt}}-{max(xs):{fmt}}]"


@dataclass
class Series:
    """Per-round times [ms] of every contender at one thread count."""

    times: dict[str, list[float]] = field(default_factory=dict)

    def add(self, name: str, value: float) -> None:
        self.times.setdefault(name, []).append(value)

    def ratios(self, name: str, ref: str = "ref_full") -> list[float]:
        return [x / r for x, r in zip(self.times[name], self.times[ref])]


def scene_occupancy(feats, cfg):
    """The scenario's own valid slots as the reference's Occupancy (our feature builder's counts, capped)."""
    agents = int(feats.agents_mask[0, 1:].sum())  # context agents without the ego
    return Occupancy(
        min(agents, cfg.agents),
        0,
        min(int(feats.lanes_mask.sum()), cfg.lanes),
        min(int(feats.route_mask.sum()), cfg.route_lanes),
    )


def measure(scenario: Path, rounds: int, ticks: int, threads: list[int], K: int = 3, N: int = 3) -> dict[int, Series]:
    """Interleaved timings; returns {threads: Series}."""
    one_blas_thread()  # numpy's BLAS as every command runs it (coplanner_viz.cli_knobs.apply_threads)
    ref = build()
    gen = Generator.load()
    scene = load_scene(scenario)
    obs = observation_from_log(scene, scene.start_frame)
    occ = {"ref_full": Occupancy.full(ref.cfg), "ref_scene": scene_occupancy(gen.build_features(obs), ref.cfg)}
    ref_in = {k: ref.inputs(1, torch.Generator().manual_seed(0), o) for k, o in occ.items()}
    tb = CoPlannerConfig().tb_frames
    rt = gen.runtime()

    def round_(sampler=rt):
        g = Noise(0)
        ctx = sampler.encode(sampler.build_features(obs))
        anchors = sampler.sample_shared(ctx, K, tb, 10, generator=g)
        sampler.sample_full(ctx, anchors, N, tb, 10, generator=g)

    calls = []  # (session, feed, graph bytes) of one round's 22 ONNX Runtime calls, replayed by ``graph_calls``

    class Spy:  # a session that records every call's inputs
        def __init__(self, sess, graph):
            self.sess, self.graph = sess, graph

        def run(self, names, feed):
            calls.append((self.sess, {k: np.array(v) for k, v in feed.items()}, self.graph))
            return self.sess.run(names, feed)

    models = dict(zip(rt.models, (gen.shared, gen.full)))  # runtime name -> the torch model its graphs come from
    parts = [(m, part) for m in rt.models.values() for part in ("encoder", "net")]
    for m, part in parts:
        setattr(m, part, Spy(getattr(m, part), gen._graph(models[m.name])._bytes[part]))
    round_()
    for m, part in parts:
        setattr(m, part, getattr(m, part).sess)
    assert len(calls) == 22, len(calls)

    def graph_calls():  # the floor: the round's graph calls alone, without anything around them
        for sess, feed, _ in calls:
            sess.run(None, feed)

    def round_graph():  # the torch Generator's graph path: the same samples, torch around the graphs
        round_(gen)

    def round_torch():  # the same round with the network on torch (core.graph_denoiser.GRAPH off)
        graph, graph_denoiser.GRAPH = graph_denoiser.GRAPH, False
        try:
            round_(gen)
        finally:
            graph_denoiser.GRAPH = graph

    sims = {
        name: Simulation(scene, CoPlanner(CoPlannerConfig(K=K, N=N, refine=refine), gen), SimConfig(mode="nr"))
        for name, refine in (("tick", False), ("tick_refine", True))
    }

    def tick(sim, series, name):
        t, s = [], []
        for _ in range(ticks):
            if sim.done:
                sim.reset()
            t.append(ms(sim.step))
            timing = sim.planner._history[-1].timings_ms
            s.append(timing.get("prefilter", 0.0) + timing.get("score", 0.0))
        series.add(name, statistics.median(t))
        series.add(f"{name}_scoring", statistics.median(s))

    out = {n: Series() for n in threads}
    with torch.inference_mode():
        for n in threads:  # warm-up at every thread count
            torch.set_num_threads(n)
            for inp in ref_in.values():
                one_sample(ref, inp)
            round_()
            graph_calls()
            round_graph()
            round_torch()
            for sim in sims.values():
                sim.step()
        for _ in range(rounds):
            for n in threads:
                torch.set_num_threads(n)
                s = out[n]
                for name, inp in ref_in.items():
                    s.add(name, ms(lambda inp=inp: one_sample(ref, inp)))
                s.add("round", ms(round_))
                s.add("graph_calls", ms(graph_calls))
                s.add("round_graph", ms(round_graph))
                s.add("round_torch", ms(round_torch))
                for name, sim in sims.items():
                    tick(sim, s, name)
    out["occupancy"] = occ
    out["calls"] = calls
    return out


def matmul_rate(n: int = 512, reps: int = 20) -> float:
    """GFLOP/s of one (n x n) @ (n x n) float32 MatMul on an ONNX Runtime session like the tick's (one thread,
    prepacked weight): this core's matmul rate now, best of ``reps``."""
    from onnx import TensorProto, helper, numpy_helper

    from core.runtime import ort_session

    w = numpy_helper.from_array(np.random.default_rng(0).standard_normal((n, n)).astype(np.float32), "w")
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [n, n])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [n, n])
    graph = helper.make_graph([helper.make_node("MatMul", ["x", "w"], ["y"])], "mm", [x], [y], [w])
    sess = ort_session(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString())
    feed = {"x": np.ones((n, n), np.float32)}
    best = min(ms(lambda: sess.run(None, feed)) for _ in range(reps))
    return 2 * n**3 / (best * 1e6)


def graph_ops(calls, reps: int = 10) -> dict:
    """The round's graph calls under ONNX Runtime's profiler, ``reps`` times: per operator type its time per round
    [ms] (profiled: each node pays the profiler's few us) and node count per round; the MatMul nodes' FLOPs per
    round (2 x the input's elements x the output's last dimension)."""
    import json

    import onnxruntime as ort

    profiled = {}  # graph bytes -> a profiling session like core.runtime.ort_session's
    ops: dict[str, list[float]] = {}  # op type -> [microseconds, nodes]
    flops = 0.0
    for _, _, graph in calls:
        if graph not in profiled:
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = opts.inter_op_num_threads = 1
            opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
            opts.enable_profiling, opts.log_severity_level = True, 3
            opts.profile_file_prefix = str(Path(os.environ.get("TMPDIR", "/tmp")) / f"bench_reference_{os.getpid()}")
            profiled[graph] = ort.InferenceSession(graph, opts, providers=["CPUExecutionProvider"])
    for _ in range(reps):
        for _, feed, graph in calls:
            profiled[graph].run(None, feed)
    for sess in profiled.values():
        file = Path(sess.end_profiling())
        try:
            events = json.loads(file.read_text())
        finally:
            file.unlink(missing_ok=True)
        for e in events:
            if e.get("cat") != "Node" or not e["name"].endswith("_kernel_time"):
                continue
            op, args = e["args"]["op_name"], e["args"]
            acc = ops.setdefault(op, [0.0, 0])
            acc[0] += e["dur"] / reps
            acc[1] += 1 / reps
            if op == "MatMul":
                (x,) = args["input_type_shape"][0].values()
                (y,) = args["output_type_shape"][0].values()
                flops += 2.0 * np.prod(x) * y[-1] / reps
    return {"ops": {k: (v[0] / 1e3, round(v[1])) for k, v in ops.items()}, "matmul_flops": flops}


def print_ops(calls, ref_ms: float, threads: int) -> None:
    """``--ops``: where the round's graph time goes, and the MatMul floor as a ratio to the reference sample."""
    prof = graph_ops(calls)
    rate = matmul_rate()
    ops = sorted(prof["ops"].items(), key=lambda kv: -kv[1][0])
    total = sum(t for t, _ in prof["ops"].values())
    print(f"\nthe round's {len(calls)} graph calls by operator type (ONNX Runtime's profiler, 1 thread):")
    for op, (t, n) in ops:
        print(f"  {op:24s} {t:6.2f} ms  {100 * t / total:5.1f} %  {n:4d} nodes")
    mm = prof["ops"].get("MatMul", (0.0, 0))[0]
    gflop = prof["matmul_flops"] / 1e9
    print(f"  {'all nodes':24s} {total:6.2f} ms")
    print(
        f"MatMul nodes: {gflop:.3f} GFLOP a round in {mm:.2f} ms, {gflop / max(mm, 1e-9) * 1e3:.1f} GFLOP/s (one 512^3 "
        f"MatMul in this process: {rate:.1f} GFLOP/s) = {mm / ref_ms:.3f}x the reference sample; the other nodes "
        f"{total - mm:.2f} ms = {(total - mm) / ref_ms:.3f}x (its median at {threads} thread{'s' if threads > 1 else ''})"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=15, help="interleaved rounds")
    ap.add_argument("--ticks", type=int, default=4, help="consecutive ticks per round and planner (median kept)")
    ap.add_argument("--threads", default="1,2", help="torch thread counts, comma-separated")
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "merge.json"))
    ap.add_argument("--ops", action="store_true", help="then profile the round's graph calls by operator type")
    args = ap.parse_args()
    threads = [int(x) for x in args.threads.split(",")]
    busy = busy_cpus()
    print(
        f"{time.strftime('%Y-%m-%d %H:%M')}  {os.cpu_count()} CPUs, {busy:.2f} busy before the start"
        + (" (other work is running: ratios are noisier than on an idle machine)" if busy > 0.2 else "")
    )
    res = measure(Path(args.scenario), args.rounds, args.ticks, threads)
    occ, calls = res.pop("occupancy"), res.pop("calls")
    print(
        f"reference: the public Diffusion Planner network (dp_reference.py, 6.04 M parameters, 11 evaluations); "
        f"full occupancy {occ['ref_full']}, scenario occupancy {occ['ref_scene']}"
    )
    print(f"{args.rounds} rounds; median [min-max] over rounds; ratio = contender / the same round's reference sample")
    for n, s in res.items():
        print(f"\n{n} torch thread{'s' if n > 1 else ''}:")
        print(f"  {'contender':34s} {'ms (this machine, now)':>26s} {'/ ref full':>22s} {'/ ref scene':>22s}")
        for name, label in (
            ("ref_full", "reference sample, full occupancy"),
            ("ref_scene", "reference sample, scene occupancy"),
            ("round", "sampling round (3 + 9 samples)"),
            ("graph_calls", "its 22 graph calls alone (the floor)"),
            ("round_graph", "the round, torch Generator's graph path"),
            ("round_torch", "the round, network on torch"),
            ("tick", "CoPlanner tick w/o refine"),
            ("tick_refine", "CoPlanner tick w/ refine"),
        ):
            target = TARGETS.get(name)
            verdict = ""
            if target is not None and n == 1:
                verdict = (
                    f"  target <= {target:.2f}: {'PASS' if statistics.median(s.ratios(name)) <= target else 'FAIL'}"
                )
            print(
                f"  {label:34s} {spread(s.times[name], '.1f'):>26s} {spread(s.ratios(name)):>22s} "
                f"{spread(s.ratios(name, 'ref_scene')):>22s}{verdict}"
            )
        for name in ("tick", "tick_refine"):
            print(f"  scoring in the {name.replace('_', ' ')} (pre-filter + Stage 2, K = N = 3): "
                  f"{spread(s.times[name + '_scoring'], '.1f')} ms")  # fmt: skip
    if args.ops:
        torch.set_num_threads(1)
        print_ops(calls, statistics.median(res[min(res)].times["ref_full"]), min(res))


if __name__ == "__main__":
    main()
