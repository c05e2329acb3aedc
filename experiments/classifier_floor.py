"""Figure: the mode-coverage MAE a *perfect* timing-blind model would score under each outcome classifier.

    .venv/bin/python experiments/classifier_floor.py [--per-family 50] [--draws 12] [--frame start]

The model report counts a sample as showing an outcome when ``classify_outcome`` says so, comparing it with
the logged scene's two reference futures. Some of a scene's parameters are hidden at the observed frame:
changing them leaves everything observable (every track's history, the lights, the map, the route, the
outcome's probability) exactly as it is, but moves the future (lead_brake: when the lead brakes and how
hard). A perfect model draws them from the family's own distribution, so its samples are *other
realisations* of the same observation. This script builds those realisations and asks the classifier:

* per family, the hidden fields are the ``Params`` fields whose fresh draw leaves the observation of the
  first 5 scenes unchanged (found, not listed by hand);
* per held-out val scene, ``--draws`` joint fresh draws of the hidden fields, each under both outcomes
  (a draw that changes the observation after all is dropped), are classified against the scene;
* a perfect model's share is p * P(first | first's realisation) + (1 - p) * P(first | second's), and its
  MAE against p is the classifier's floor for an exact model (the sampling noise comes on top of that).

Prints one row per family: hidden fields, floor MAE and signed bias under the ``peak`` rule (the report's)
and the earlier ``median`` rule.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import fields
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.evaluate import EVAL_FRAMES, eval_frame
from core.families import FAMILIES, MODULES, _build, classify_outcome, generate_scene, split_items
from core.families.outcomes import VOTES, first_difference

TOL = 1e-6  # [m] map points closer than this count as the same


def same_observation(a, b, frame: int) -> bool:
    """a and b look identical up to ``frame``: tracks (and sizes), lights, map (centre lines, speed limits),
    route and the outcome's p."""
    if a.route != b.route or len(a.agents) != len(b.agents) or a.map.lanes.keys() != b.map.lanes.keys():
        return False
    tracks = [(a.ego, b.ego)] + list(zip(a.agents, b.agents))
    for x, y in tracks:
        if x.id != y.id or (x.length, x.width) != (y.length, y.width):
            return False
        if first_difference(x.track, y.track) <= frame:
            return False
    for k, la in a.map.lanes.items():
        lb = b.map.lanes[k]
        if la.speed_limit != lb.speed_limit or la.centerline.shape != lb.centerline.shape:
            return False
        if not np.allclose(la.centerline, lb.centerline, atol=TOL):
            return False
    if a.traffic_lights.keys() != b.traffic_lights.keys():
        return False
    if any(list(a.traffic_lights[k][: frame + 1]) != list(b.traffic_lights[k][: frame + 1]) for k in a.traffic_lights):
        return False
    da, db = a.metadata["decisions"][0], b.metadata["decisions"][0]
    return da["probability"] == db["probability"]


def realisation(family: str, scene, outcome: str, override: dict):
    """The scene's parameters with ``override`` under ``outcome`` (same attempt, unchecked)."""
    meta = scene.metadata
    return _build(family, meta["seed"], meta["attempt"], scene.num_frames, outcome, override)[0]


def hidden_fields(family: str, scenes: list, where: str) -> list[str]:
    mod = MODULES[family]
    rng = np.random.default_rng(12345)
    hidden = []
    for f in fields(mod.Params):
        ok = True
        for sc in scenes:
            frame = eval_frame(sc, where)
            for _ in range(2):
                val = getattr(mod.sample(rng), f.name)
                if val == sc.metadata["params"][f.name]:
                    continue
                alt = realisation(family, sc, sc.metadata["decisions"][0]["outcome"], {f.name: val})
                if not same_observation(sc, alt, frame):
                    ok = False
                    break
            if not ok:
                break
        if ok:
            hidden.append(f.name)
    return hidden


def floor(family: str, items, draws: int, where: str) -> dict:
    mod = MODULES[family]
    scenes = [generate_scene(f, s) for f, s in items if f == family]
    hidden = hidden_fields(family, scenes[:5], where)
    rng = np.random.default_rng(0)
    err = {v: [] for v in VOTES}
    kept = []
    for sc in scenes:
        dec = sc.metadata["decisions"][0]
        frame = eval_frame(sc, where)
        first = dec["outcomes"][0]
        p = dec["probability"][first]
        hits = {v: {o: [] for o in dec["outcomes"]} for v in VOTES}
        for _ in range(draws if hidden else 1):
            fresh = mod.sample(rng)
            override = {h: getattr(fresh, h) for h in hidden}
            for o in dec["outcomes"]:
                alt = realisation(family, sc, o, override)
                same = same_observation(sc, alt, frame)
                kept.append(same)
                if not same:
                    continue
                track = alt.agents[alt.agent_index[dec["agent_id"]]].track
                for v in VOTES:
                    lab = classify_outcome(sc, dec, track.xy[frame + 1 : frame + 81], frame, vote=v)
                    if lab is not None:
                        hits[v][o].append(lab == first)
        for v in VOTES:
            if all(hits[v][o] for o in dec["outcomes"]):
                a, b = (float(np.mean(hits[v][o])) for o in dec["outcomes"])
                err[v].append(p * a + (1.0 - p) * b - p)
    row = {"hidden": hidden, "scenes": len(scenes), "kept": float(np.mean(kept)) if kept else float("nan")}
    for v in VOTES:
        e = np.array(err[v])
        row[v] = (float(np.abs(e).mean()), float(e.mean()), len(e)) if len(e) else (float("nan"),) * 2 + (0,)
    return row


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--per-family", type=int, default=50, help="val scenes per family (the model report's 50)")
    ap.add_argument("--draws", type=int, default=12, help="joint draws of the hidden fields per scene")
    ap.add_argument("--frame", choices=EVAL_FRAMES, default="start")
    ap.add_argument("--families", default=",".join(FAMILIES))
    args = ap.parse_args(argv)
    items = split_items("val", args.per_family * len(FAMILIES))
    print(f"perfect timing-blind model: floor MAE / bias vs p, {args.draws} draws per scene, {args.frame} frame\n")
    print("| family | hidden fields | draws kept | peak rule (report) | median rule (until 2026-12-18) | n |")
    print("|---|---|---|---|---|---|")
    for fam in args.families.split(","):
        t = time.time()
        r = floor(fam, items, args.draws, args.frame)
        cells = [f"{r[v][0]:.3f} / {r[v][1]:+.3f}" for v in VOTES]
        hidden = ", ".join(r["hidden"]) or "none"
        print(f"| {fam} | {hidden} | {r['kept']:.2f} | {' | '.join(cells)} | {r['peak'][2]} |")
        print(f"{fam}: {time.time() - t:.0f} s", file=sys.stderr)
        sys.stdout.flush()


if __name__ == "__main__":
    main()
