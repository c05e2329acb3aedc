"""Figure: is the generated ego slow, and is it the mean of a scene's outcomes? (issue 34, item 6)

    .venv/bin/python experiments/ego_speed.py [--split train] [--per-family 4] [--ticks 0,20] [--horizon 4]

On the expert's own log (NR replay, so every observation is the logged state), at the given ticks, one
CoPlanner tick (no refine) is planned and the distance each plan covers in the next ``--horizon`` seconds
is compared with the logged expert's under each outcome of the scene's decision (the scene rebuilt with
the other outcome; the histories are equal up to the decision):

* ``gen``: the mean over the K x N generated ego branches; ``chosen``: the tracked candidate Stage 2 chose;
* ``exp[o]``: the expert of outcome o; ``mix``: the expert of each outcome weighted by its probability;
* ``pos``: where ``gen`` falls between the slower (0) and the faster (1) outcome's expert.

A generated ego near ``mix`` with ``pos`` inside (0, 1) fits the hypothesis that the mixture target
trains towards the mean of a scene's outcomes; one below both outcomes (pos < 0) is slow for another
reason. Ratios gen / expert of the scene's own outcome per family, mean over scenes and ticks.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.baselines import ExpertPlanner  # noqa: E402
from core.coplanner import CoPlanner, CoPlannerConfig  # noqa: E402
from core.datatypes import DT  # noqa: E402
from core.families import generate_scene_outcomes, split_items  # noqa: E402
from core.simulator import SimConfig, Simulation  # noqa: E402


def travelled(poses: np.ndarray, frames: int) -> np.ndarray:
    """Path length [m] of poses (..., T, >= 2) over their first ``frames`` steps."""
    seg = np.linalg.norm(np.diff(poses[..., : frames + 1, :2], axis=-2), axis=-1)
    return seg.sum(-1)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--split", default="train")
    ap.add_argument("--per-family", type=int, default=4)
    ap.add_argument("--ticks", default="0,20")
    ap.add_argument("--horizon", type=float, default=4.0)
    args = ap.parse_args()
    ticks = [int(t) for t in args.ticks.split(",")]
    h = int(round(args.horizon / DT))
    from core.families import FAMILIES

    pairs = split_items(args.split, len(FAMILIES) * args.per_family)
    planner = CoPlanner(CoPlannerConfig())
    rows: dict[str, list] = {}
    for family, seed in pairs:
        scenes = generate_scene_outcomes(family, seed)
        scene = scenes[next(o for o, s in scenes.items() if s.metadata["decisions"][0]["outcome"] == o)]
        d = scene.metadata["decisions"][0]
        own = d["outcome"]
        sim = Simulation(scene, ExpertPlanner(), SimConfig(mode="nr", ticks=max(ticks) + 1))
        planner.reset(scene)
        for tick in range(max(ticks) + 1):
            if tick in ticks:
                rec = planner.plan(sim.observation()).info["record"]
                f0 = scene.start_frame + tick
                exp = {o: travelled(s.ego.track.xy[f0:], h) for o, s in scenes.items()}
                if rec.chosen is None:
                    continue
                kept = rec.branches[np.flatnonzero(rec.kept)]  # (K', N, A, T + 1, 3)
                gen = float(travelled(kept[:, :, 0], h).mean())
                chosen = float(travelled(rec.candidates[rec.chosen][None], h)[0])
                mix = sum(d["probability"][o] * exp[o] for o in exp)
                lo, hi = min(exp.values()), max(exp.values())
                pos = (gen - lo) / (hi - lo) if hi - lo > 0.5 else np.nan  # outcomes equally fast: undefined
                rows.setdefault(family, []).append((gen, chosen, exp[own], mix, lo, hi, pos))
                print(
                    f"{family}:{seed} tick {tick:3d} ({own}): gen {gen:5.1f} m, chosen {chosen:5.1f}, "
                    + ", ".join(f"exp[{o}] {v:5.1f}" for o, v in exp.items())
                    + f", mix {mix:5.1f}, pos {pos:+.2f}",
                    flush=True,
                )
            sim.step()
    print(f"\ndistance over the first {args.horizon:g} s, mean over scenes and ticks {ticks}:")
    print(
        "| family | n | gen / own expert | chosen / own expert | gen / mix | gen below both outcomes | pos (median) |"
    )
    print("|---|---|---|---|---|---|---|")
    for family, r in rows.items():
        a = np.array(r, float)
        own = np.maximum(a[:, 2], 0.1)
        below = np.mean(a[:, 0] < a[:, 4] - 0.5)
        pos = np.nanmedian(a[:, 6]) if np.isfinite(a[:, 6]).any() else np.nan
        print(
            f"| {family} | {len(a)} | {np.mean(a[:, 0] / own):.3f} | {np.mean(a[:, 1] / own):.3f} | "
            f"{np.mean(a[:, 0] / np.maximum(a[:, 3], 0.1)):.3f} | {below:.2f} | {pos:+.2f} |"
        )


if __name__ == "__main__":
    main()
