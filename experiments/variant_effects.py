"""Paired effects of benchmark variants on CLS and the per-episode metrics a table reports without intervals.

    python experiments/variant_effects.py RUN/results.csv --base coplanner --variants carry,reference

For every mode and variant: the mean of (variant - base) over the scenes both ran, its 95 % bootstrap interval,
the scenes that differ and the paired sign-flip p (``coplanner_viz.stats.paired``), for CLS, comfort, progress,
no at-fault collision, the chosen-group switch rate (beside its chance level) and the plan shift over [0, t_b].
Answered issue 34's "carry-over and plan output: effect on CLS, comfort and switching, with intervals".
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from coplanner_viz.stats import paired  # noqa: E402

METRICS = {  # column -> (label, scale)
    "score": ("CLS x100", 100.0),
    "ego_is_comfortable": ("comfort x100", 100.0),
    "ego_progress_along_expert_route": ("progress x100", 100.0),
    "no_ego_at_fault_collisions": ("no collision x100", 100.0),
    "consistency_switch_rate": ("switch rate", 1.0),
    "consistency_shift_m": ("shift over [0, t_b] [m]", 1.0),
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", type=Path)
    ap.add_argument("--base", default="coplanner")
    ap.add_argument("--variants", default="carry,reference")
    args = ap.parse_args()
    rows: dict = defaultdict(dict)  # (planner, mode) -> scenario -> row
    with open(args.results, newline="") as f:
        for r in csv.DictReader(f):
            rows[r["planner"], r["mode"]][r["scenario"]] = r
    for variant in args.variants.split(","):
        for mode in sorted({m for _, m in rows}):
            base, var = rows.get((args.base, mode), {}), rows.get((variant, mode), {})
            scenes = sorted(set(base) & set(var))
            if not scenes:
                continue
            print(f"{variant} - {args.base}, {mode.upper()}, {len(scenes)} scenes:")
            for col, (label, scale) in METRICS.items():
                a = np.array([float(var[s][col] or "nan") for s in scenes])
                b = np.array([float(base[s][col] or "nan") for s in scenes])
                if not (np.isfinite(a).all() and np.isfinite(b).all()):
                    print(f"  {label:26s} not recorded for both")
                    continue
                p = paired(a, b)
                verdict = "separated" if p.separated else "not separated"
                extra = ""
                if col == "consistency_switch_rate":
                    ca = np.mean([float(var[s]["consistency_switch_chance"]) for s in scenes])
                    cb = np.mean([float(base[s]["consistency_switch_chance"]) for s in scenes])
                    extra = f" (chance {cb:.3f} -> {ca:.3f})"
                print(  # raw values into the test (its tie threshold is the table's), scaled for printing
                    f"  {label:26s} {b.mean() * scale:8.3f} -> {a.mean() * scale:8.3f}: {p.mean * scale:+.3f} "
                    f"[{p.lo * scale:+.3f}, {p.hi * scale:+.3f}], "
                    f"{p.differ} / {p.n} differ, p {p.p:.3g}, {verdict}{extra}"
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
