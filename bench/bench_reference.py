"""Speed figures relative to a same-run yardstick, so that figures from different days compare.

    .venv/bin/python bench/bench_reference.py [--rounds 20] [--ticks 60] [--threads 1] [--guidance 1]

The VMs this project is measured on differ by up to ~2.5x in speed from day to day (the same code's
sampling round took 29-37 ms on 2026-12-15 and 63-87 ms on 2026-12-17). Issue 4 states its target
against the public Diffusion Planner on the machine it was filed on: ~115 ms for one sample end to
end (encoder ~31 ms). This script times that network's layout (``dp_reference.py``, random weights)
interleaved with our sampling round and our CoPlanner tick, all in one process and one thread, and
prints each of ours at the reference machine's speed. The yardstick is the reference's decoder part
(one sample minus its encoder: 115 - 31 = 84 ms there): the DiT's cost does not depend on the scene,
whereas the published encoder skips padded agents and lanes, so its 31 ms depends on how many the
scene had (ours times all 107 valid and is slower). Targets there: round <= 60 ms, tick <= 100 ms.
``--guidance S`` also times the round and the tick with the sampler's collision guidance at strength S,
interleaved with the rest.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from bench_sampling import _scene  # noqa: E402
from dp_reference import build, one_sample  # noqa: E402

from core.coplanner import CoPlanner, CoPlannerConfig  # noqa: E402
from core.generator import Generator  # noqa: E402
from core.observation import observation_from_log  # noqa: E402
from core.plausibility import Guidance  # noqa: E402
from core.scenario import load_scene  # noqa: E402
from core.simulator import SimConfig, Simulation  # noqa: E402

REF_SAMPLE_MS, REF_ENCODER_MS = 115.0, 31.0  # issue 4's figures for the public Diffusion Planner "here"
ROUND_TARGET_MS, TICK_TARGET_MS = 60.0, 100.0


def _busy_cpus(seconds: float = 1.0) -> float:
    """CPUs' worth of work other processes did over ``seconds`` (Linux /proc/stat; the load average would
    count this script's own earlier runs). NaN where /proc/stat is missing."""

    def sample():
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
        return sum(v), v[3] + v[4]  # total, idle + iowait

    try:
        (t0, i0), _, (t1, i1) = sample(), time.sleep(seconds), sample()
    except OSError:
        return float("nan")
    return (os.cpu_count() or 1) * (1.0 - (i1 - i0) / max(t1 - t0, 1))


def _ms(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return (time.perf_counter() - t0) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=20, help="interleaved rounds (reference, sampling round, ticks)")
    ap.add_argument("--ticks", type=int, default=60, help="CoPlanner ticks on merge.json (0: skip)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: what each benchmark worker uses)")
    ap.add_argument("--family", default="unprotected_left", help="scene of the sampling round (as bench_sampling)")
    ap.add_argument("--guidance", type=float, default=0.0, help="also time the round and tick with guidance S")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    busy = _busy_cpus()
    print(
        f"{os.cpu_count()} CPUs, {busy:.2f} busy before the start"
        + (" (other work is running: the figures below are not idle figures)" if busy > 0.2 else "")
    )

    ref = build()
    ref_in = ref.inputs(1, torch.Generator().manual_seed(0))
    gen = Generator.load()
    scene = _scene(args.family)  # the scene of bench_sampling.py
    obs = observation_from_log(scene, scene.start_frame)
    g = torch.Generator().manual_seed(0)

    guide = Guidance(strength=args.guidance) if args.guidance > 0 else None

    def round_(guidance=None):
        ctx = gen.encode(gen.build_features(obs))
        anchors = gen.sample_shared(ctx, 3, 40, 10, generator=g, guidance=guidance)
        gen.sample_full(ctx, anchors, 3, 40, 10, generator=g, guidance=guidance)

    sims = {}
    if args.ticks:
        for name, strength in (("", 0.0), ("guided", args.guidance)) if guide else (("", 0.0),):
            sims[name] = Simulation(
                load_scene(ROOT / "scenarios" / "merge.json"),
                CoPlanner(CoPlannerConfig(guidance=strength), gen),
                SimConfig(mode="nr"),
            )
    per_round = -(-args.ticks // args.rounds) if args.ticks else 0
    enc, sample, rnd, rnd_g = [], [], [], []
    tick = {name: [] for name in sims}
    with torch.inference_mode():
        for _ in range(2):  # warm-up
            one_sample(ref, ref_in)
            round_()
        for _ in range(args.rounds):
            enc.append(_ms(lambda: ref.encode(ref_in)))
            sample.append(_ms(lambda: one_sample(ref, ref_in)))
            rnd.append(_ms(round_))
            if guide:
                rnd_g.append(_ms(lambda: round_(guide)))
            for name, sim in sims.items():
                ticks = []
                for _ in range(per_round):
                    if sim.done:
                        sim.reset()
                    ticks.append(_ms(sim.step))
                tick[name].append(statistics.median(ticks))
    # The machine's speed drifts within minutes: each round's figures are scaled by that round's yardstick.
    ref_dec = REF_SAMPLE_MS - REF_ENCODER_MS
    factors = [(s - e) / ref_dec for s, e in zip(sample, enc)]
    med = {k: statistics.median(v) for k, v in (("enc", enc), ("sample", sample), ("round", rnd))}
    dec, factor = statistics.median([s - e for s, e in zip(sample, enc)]), statistics.median(factors)
    print(
        f"reference (Diffusion Planner layout, {ref.num_params() / 1e6:.2f} M parameters, {ref.cfg.context_tokens} "
        f"context tokens, {ref.cfg.steps} steps): one sample {med['sample']:.1f} ms = encoder {med['enc']:.1f} + "
        f"decoder {dec:.1f} ms (issue 4's machine: {REF_SAMPLE_MS:.0f} = {REF_ENCODER_MS:.0f} + "
        f"{REF_SAMPLE_MS - REF_ENCODER_MS:.0f} ms) -> speed factor {factor:.2f} (decoder / 84 ms; > 1: slower)"
    )
    for label, times in (("", rnd), (f", guidance {args.guidance:g}", rnd_g)):
        if not times:
            continue
        r = statistics.median([x / f for x, f in zip(times, factors)])
        print(
            f"sampling round (K=3, N=3, 10 steps{label}): {statistics.median(times):.1f} ms here -> {r:.1f} ms at the "
            f"reference machine's speed (target {ROUND_TARGET_MS:.0f} ms): {'PASS' if r <= ROUND_TARGET_MS else 'FAIL'}"
        )
    for name, times in tick.items():
        t = statistics.median([x / f for x, f in zip(times, factors)])
        label = f", guidance {args.guidance:g}" if name else ""
        print(
            f"CoPlanner tick (merge.json, w/o refine{label}, {per_round * len(times)} ticks): "
            f"{statistics.median(times):.1f} ms here -> {t:.1f} ms at the reference machine's speed "
            f"(target {TICK_TARGET_MS:.0f} ms): {'PASS' if t <= TICK_TARGET_MS else 'FAIL'}"
        )


if __name__ == "__main__":
    main()
