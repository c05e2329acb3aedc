"""Whether a benchmark re-run reproduces another's episodes: every score column of the episodes both hold.

    python experiments/same_episodes.py OLD/results.csv NEW/results.csv [--planners coplanner,coplanner-refine]

A change that should not move a decision (issue 38's torch-free tick, a kernel rewrite) is checked by re-running
the affected planners and comparing here: the CLS score, every nuPlan sub-score and the consistency figures, as
``benchmark`` writes them (4 decimals). Timing and provenance columns are ignored. Exit 1 where any differs.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

IGNORED = {"planner", "mode", "scenario", "item", "planner_ms_median", "wall_s", "cls_lo", "cls_hi", "weights"}


def load(path: Path) -> dict[tuple[str, str, str], dict[str, str]]:
    with open(path, newline="") as f:
        return {(r["planner"], r["mode"], r["scenario"]): r for r in csv.DictReader(f)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old", type=Path)
    ap.add_argument("new", type=Path)
    ap.add_argument("--planners", default="", help="comma-separated planner labels (default: every one in NEW)")
    args = ap.parse_args(argv)
    old, new = load(args.old), load(args.new)
    want = set(filter(None, args.planners.split(",")))
    keys = sorted(k for k in new if k in old and (not want or k[0] in want))
    if not keys:
        print("no episode in both files")
        return 1
    columns = [c for c in new[keys[0]] if c not in IGNORED and c in old[keys[0]]]
    differ = [(k, c, old[k][c], new[k][c]) for k in keys for c in columns if old[k][c] != new[k][c]]
    by_planner: dict[tuple[str, str], int] = {}
    for k in keys:
        by_planner[k[:2]] = by_planner.get(k[:2], 0) + 1
    print(f"{len(keys)} episodes in both ({', '.join(f'{p} {m}: {n}' for (p, m), n in sorted(by_planner.items()))})")
    print(f"{len(columns)} columns compared: {', '.join(columns)}")
    if not differ:
        print("every value identical")
        return 0
    print(f"{len(differ)} values differ, in {len({d[0] for d in differ})} episodes; the first:")
    for k, c, a, b in differ[:20]:
        print(f"  {'/'.join(k)} {c}: {a} -> {b}")
    return 1


if __name__ == "__main__":
    sys.exit(main())
