"""Import time per real-data fixture: median over 5 runs (budget: <= 5 s per fixture).

Usage: python bench/bench_import.py [--runs 5]. Reads ../shared/data (see shared/data/NOTICE.md);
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
BUDGET_S = 5.0  # [s] per fixture


def fixtures() -> list[tuple[str, Path, object]]:
    out = [(f"av2/{p.name}", p, import_av2) for p in sorted((DATA / "av2").glob("*")) if p.is_dir()]
    out += [(f"scenarionet/{p.stem}", p, import_scenarionet) for p in sorted((DATA / "scenarionet").glob("*.pkl"))]
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    args = parser.parse_args()
    if not DATA.exists():
        print(f"skipped: no fixtures at {DATA}")
        return 0
    worst = 0.0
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
            f"{name:48s} median {med:6.3f} s  frames {scene.num_frames:3d}  ticks {scene.num_ticks:3d}  "
            f"agents {len(scene.agents):3d}  lanes {len(scene.map.lanes):3d}  route {len(scene.route):2d}  "
            f"ego-inside {m['ego_inside_drivable_fraction']:.3f}  route-cover {m['route_coverage']:.3f}  "
            f"overlaps@t0 {len(m['overlaps_at_start'])}  overlapping-in-log {len(m['overlaps_in_log'])}"
        )
    print(f"worst median {worst:.3f} s (budget {BUDGET_S} s): {'ok' if worst <= BUDGET_S else 'OVER BUDGET'}")
    return 0 if worst <= BUDGET_S else 1


if __name__ == "__main__":
    raise SystemExit(main())
