"""Figure: how far the generated ego drifts sideways in closed loop, per scene, beside a second checkpoint.

    .venv/bin/python experiments/lateral_drift.py [--family cut_in] [--per-family 13] [--planner diffusion]
        [--checkpoints shipped,OTHER_CHECKPOINT_DIR] [--mode nr] [--at 4]

The model report scores samples at start frames; in closed loop the ego's own history comes from the
tracker and the agents move on past the decision, and a small sideways bias of the generated ego then
matters: the single-stage baseline has no pre-filter and no emergency brake, so when all its samples
leave the road it still executes the best of them. For each val scene of the family this runs one
closed-loop episode per checkpoint and prints, over the ticks from 1 s on:

* the signed lateral offset of the generated ego at ``--at`` seconds from the logged expert's path
  (left positive; the median over the tick's samples, then min / median / max over ticks);
* the share of the ticks' candidates whose PDM drivable sub-score is 1;
* the episode's drivable-area compliance and CLS, and the executed ego's offset at the last tick.

A bias shows as one sign across the scenes of a family; the last line per checkpoint sums that up.
``--shadow`` drives the ego by log replay instead (the planner only watches, its plans are not
executed), which separates the model's bias on the logged states from the closed loop's feedback.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.families import FAMILIES, generate_scene, split_items
from core.metrics import compute_metrics
from core.planners import make_planner
from core.simulator import SimConfig, simulate

DENSE = 20  # points per logged frame interval of the reference path


class PathFrame:
    """Signed lateral offset (left positive) from a polyline, by its nearest densified point."""

    def __init__(self, xy: np.ndarray):
        seg = np.linspace(0.0, 1.0, DENSE, endpoint=False)[None, :, None]
        self.points = (xy[:-1, None] * (1 - seg) + xy[1:, None] * seg).reshape(-1, 2)
        d = np.diff(xy, axis=0)
        self.heading = np.repeat(np.arctan2(d[:, 1], d[:, 0]), DENSE)

    def offset(self, p: np.ndarray) -> np.ndarray:
        """p (M, 2) -> (M,) m."""
        d = p[:, None] - self.points[None]
        i = np.argmin(np.einsum("mpk,mpk->mp", d, d), axis=1)
        r = p - self.points[i]
        h = self.heading[i]
        return -np.sin(h) * r[:, 0] + np.cos(h) * r[:, 1]


def ego_samples(record) -> np.ndarray:
    """The tick's generated ego futures (M, T+1, 3), whatever the planner's grouping."""
    br = np.asarray(record.branches)  # (G, N, A, T+1, 3)
    ego = br[:, :, 0].reshape(-1, *br.shape[-2:])
    return ego[np.isfinite(ego).all(axis=(1, 2))]


def drivable_share(record) -> float:
    vals = [np.asarray(s.drivable).reshape(-1) for s in record.scores if s is not None]
    return float(np.mean(np.concatenate(vals) > 0)) if vals else float("nan")


class Recorder:
    """Runs the model planner each tick and keeps its TickRecord; executes its plan, or with
    ``shadow`` the logged expert's."""

    def __init__(self, planner, shadow: bool):
        self.planner, self.records = planner, []
        self.expert = make_planner("expert") if shadow else None
        self.name = planner.name

    def reset(self, scene) -> None:
        self.planner.reset(scene)
        if self.expert is not None:
            self.expert.reset(scene)

    def plan(self, obs):
        result = self.planner.plan(obs)
        self.records.append(result.info["record"])
        return result if self.expert is None else self.expert.plan(obs)


def run(family: str, seed: int, planner_name: str, checkpoint: str | None, mode: str, at: int, shadow: bool):
    scene = generate_scene(family, seed)
    planner = Recorder(make_planner(planner_name, checkpoint=checkpoint), shadow)
    log = simulate(scene, planner, SimConfig(mode=mode, ticks=None))
    records = planner.records
    frame = PathFrame(scene.ego.track.xy[scene.ego.track.valid])
    dev = np.array([np.median(frame.offset(ego_samples(r)[:, at, :2])) for r in records[10:]])
    ok = np.array([drivable_share(r) for r in records])
    res = compute_metrics(log)
    return dev, ok, res, float(frame.offset(log.ego_states[-1:, :2])[0])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--family", default="cut_in", choices=FAMILIES)
    ap.add_argument("--per-family", type=int, default=13, help="val scenes (the benchmark's split has 13)")
    ap.add_argument("--planner", default="diffusion", choices=("diffusion", "coplanner", "coplanner-refine"))
    ap.add_argument("--checkpoints", default="shipped", help="comma-separated: shipped and/or checkpoint folders")
    ap.add_argument("--mode", default="nr", choices=("nr", "r"))
    ap.add_argument("--at", type=float, default=4.0, help="[s] horizon of the sample offset")
    ap.add_argument("--shadow", action="store_true", help="the ego replays the log; the planner only watches")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    for ck in args.checkpoints.split(","):
        if ck != "shipped" and not (Path(ck) / "G_full.safetensors").is_file():
            ap.error(f"--checkpoints: {ck} has no G_full.safetensors (give checkpoint folders, or 'shipped')")
    items = [seed for family, seed in split_items("val") if family == args.family][: args.per_family]
    at = int(round(args.at * 10))
    for ck in args.checkpoints.split(","):
        t0 = time.perf_counter()
        medians, left, drivable = [], 0, []
        how = "shadowing the log replay" if args.shadow else "closed loop"
        print(f"# {ck} ({args.planner}, {args.mode}, {how}), offset at {args.at:g} s [m], left +")
        for seed in items:
            dev, ok, res, final = run(
                args.family, seed, args.planner, None if ck == "shipped" else ck, args.mode, at, args.shadow
            )
            med = float(np.median(dev))
            medians.append(med)
            left += med > 0
            drivable.append(res.metrics["drivable_area_compliance"])
            print(
                f"{args.family}:{seed}  offset min / median / max {dev.min():+.2f} {med:+.2f} {dev.max():+.2f}"
                f"  candidates drivable {ok.mean():.2f}  episode drivable {drivable[-1]:.0f}"
                f"  CLS {res.score:.2f}  ego offset at the end {final:+.2f}",
                flush=True,
            )
        print(
            f"  mean of the scene medians {np.mean(medians):+.2f} m, {left} of {len(items)} to the left;"
            f" episodes drivable {np.mean(drivable):.2f}  ({time.perf_counter() - t0:.0f} s)\n"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
