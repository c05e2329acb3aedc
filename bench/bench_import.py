"""Import time per real-data fixture: median over 5 runs (budget: <= 3 s for a 20 s log).

Usage: python bench/bench_import.py [--runs 5]. Reads every log under ../shared/data, extra/ included
(see shared/data/NOTICE.md, and coplanner_viz/real_logs.py for the discovery);
prints one line per fixture with frames, agents, lanes, route length, the ego-inside-drivable
fraction and the import time.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.importers import import_av2, import_scenarionet  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
BUDGET_S = 3.0  # [s] per 20 s log (issue 35)


def fixtures() -> list[tuple[str, Path, object]]:
    from coplanner_viz.real_logs import find_sources

    fns = {"av2": import_av2, "scenarionet": import_scenarionet}
    return [(str(p.relative_to(DATA)), p, fns[kind]) for kind, p in find_sources(DATA)]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    args = parser.parse_args()
    if not DATA.exists():
        print(f"skipped: no fixtures at {DATA}")
        return 0
    worst = 0.0
    fixtures()[0][2](fixtures()[0][1])  # warm-up: numba's compiled-cache load is once per process
    for name, path, fn in fixtures():
        times = []
        for _ in range(args.runs):
            t = time.perf_counter()
            scene = fn(path)
            times.append(time.perf_counter() - t)
        med = statistics.median(times)
        worst = max(worst, med)
        m = scene.metadata
        print(
            f"{name[-48:]:48s} median {med:6.3f} s  frames {scene.num_frames:3d}  ticks {scene.num_ticks:3d}  "
            f"agents {len(scene.agents):3d}  lanes {len(scene.map.lanes):3d}  route {len(scene.route):2d}  "
            f"ego-inside {m['ego_inside_drivable_fraction']:.3f}  route-cover {m['route_coverage']:.3f}  "
            f"overlaps@t0 {len(m['overlaps_at_start'])}  overlapping-in-log {len(m['overlaps_in_log'])}"
        )
    print(f"worst median {worst:.3f} s (budget {BUDGET_S} s): {'ok' if worst <= BUDGET_S else 'OVER BUDGET'}")
    return 0 if worst <= BUDGET_S else 1


if __name__ == "__main__":
    raise SystemExit(main())
