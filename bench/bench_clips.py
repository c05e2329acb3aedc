"""Figure: training clips generated per minute (scene generation + feature extraction).

    .venv/bin/python bench/bench_clips.py [--clips 10000] [--workers 2]

Target: 10,000 clips in <= 5 minutes on the 2-core CPU. Nothing is cached.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.train import DataSpec, generate_clips


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--clips", type=int, default=10000)
    p.add_argument("--clips-per-scene", type=int, default=DataSpec().clips_per_scene)
    p.add_argument("--workers", type=int, default=2)
    a = p.parse_args()
    spec = DataSpec(num_scenes=-(-a.clips // a.clips_per_scene), clips_per_scene=a.clips_per_scene)
    t0 = time.perf_counter()
    data = generate_clips(spec, workers=a.workers)
    dt = time.perf_counter() - t0
    n = len(data["target"])
    print(
        f"{n} clips from {spec.num_scenes} scenes in {dt:.1f} s ({dt / 60:.2f} min, {n / dt:.0f} clips/s, {a.workers} workers)"
    )
    print(f"target <= 300 s for 10,000 clips: {'PASS' if dt * 10000 / n <= 300 else 'FAIL'}")


if __name__ == "__main__":
    main()
