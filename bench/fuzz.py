"""Fuzz the scenario loader and the closed loop behind it: N seeded mutations of the 8 curated scenarios.

Each case is loaded, then run for a few ticks (NR or R, PDM-Closed or IDM) and scored, in this process with a
per-case time limit. Prints the counts accepted / rejected-cleanly / tracebacks / hangs, the slowest case and
the peak RSS; exits 1 if any case ended in a traceback or a hang.

    python bench/fuzz.py --cases 5000 --seed 0
    python bench/fuzz.py --cases 5000 --shard 0/2 & python bench/fuzz.py --cases 5000 --shard 1/2   # in parallel

Case i is drawn from its own generator (seed, i), so shards split one run exactly.
"""

from __future__ import annotations

import argparse
import random
import resource
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.fuzz_mutator import curated, mutate, run_case  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=5000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ticks", type=int, default=3)
    ap.add_argument("--limit-s", type=float, default=10.0, help="a case past this is a hang")
    ap.add_argument("--keep", help="folder to copy the files of failing cases into")
    ap.add_argument("--shard", default="0/1", help="K/N: run only the cases i with i %% N == K")
    args = ap.parse_args()

    shard, shards = (int(v) for v in args.shard.split("/"))
    bases = curated()
    counts, kinds, failures = Counter(), Counter(), []
    slowest = (0.0, -1, "")
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(shard, args.cases, shards):
            rng = random.Random(f"{args.seed}-{i}")
            text, kind = mutate(rng, rng.choice(bases))
            path = Path(tmp) / f"case{i:05d}.json"
            path.write_text(text)
            t0 = time.perf_counter()
            mode, planner = rng.choice(("nr", "r")), rng.choice(("pdm-closed", "idm"))
            outcome, detail = run_case(path, args.ticks, mode, planner, args.limit_s)
            dt = time.perf_counter() - t0
            counts[outcome] += 1
            kinds[kind, outcome] += 1
            if dt > slowest[0] and i > shard:  # the first case pays the JIT compile
                slowest = (dt, i, kind)
            if outcome in ("traceback", "hang"):
                failures.append((i, kind, mode, planner, detail))
                if args.keep:
                    Path(args.keep).mkdir(parents=True, exist_ok=True)
                    (Path(args.keep) / path.name).write_text(text)
            path.unlink()
            if sum(counts.values()) % 250 == 0:
                print(f"  {sum(counts.values())} cases (up to case {i}): {dict(counts)}", flush=True)
    wall = time.perf_counter() - t_all
    rss_gib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # ru_maxrss is KiB on Linux
    n = sum(counts.values())
    print(f"fuzz: {n} cases (seed {args.seed}, shard {args.shard}, {args.ticks} ticks each) in {wall:.0f} s")
    print(
        f"  accepted {counts['accepted']} / rejected cleanly {counts['rejected']} / "
        f"tracebacks {counts['traceback']} / hangs {counts['hang']}"
    )
    print(f"  slowest case {slowest[1]} ({slowest[2]}): {slowest[0]:.2f} s; peak RSS {rss_gib:.2f} GiB")
    print("  by mutation: " + ", ".join(f"{k}/{o} {n}" for (k, o), n in sorted(kinds.items())))
    for i, kind, mode, planner, detail in failures[:10]:
        print(f"  case {i} ({kind}, {mode}, {planner}): {detail.strip().splitlines()[-1] if detail else ''}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
