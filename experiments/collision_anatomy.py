"""Where a family's sample collisions come from: the joint of the ego and the deciding agent.

For the first ``--scenes`` val scenes of ``--family`` (start frame, ``regular`` sampling, as the model
report samples them), each sample is read twice:

* the deciding agent's outcome, by the report's rule (``classify_outcome``, peak frame);
* the ego's outcome: which of the scene's two logged ego futures (the expert's, one per outcome, from
  ``generate_scene_outcomes``) the sampled ego future is nearer to (mean distance over the 8 s).

A joint sample is consistent when the two agree. The deciding agent's position between its two outcomes
(``outcome_position``: 0 and 1 on the two reference tracks at the peak frame) tells a clean outcome
from a blend of both; at the first overlap, the distance of each of the two from its logged track
(under the outcome it shows) says whose deviation closes the gap. The script prints the collision rate within consistent
and inconsistent samples, which agent each collision is with (the deciding agent or another), and when
it starts. If the collisions sit in the inconsistent samples, they are mode mixing between the ego and
the agent (e.g. the pedestrian crosses while the ego drives on as if it waited), not geometric slop.

    python experiments/collision_anatomy.py --family pedestrian_crossing --scenes 100
    python experiments/collision_anatomy.py --family signalised_intersection --checkpoint runs/X/export
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.evaluate import eval_frame, evaluation_items, first_overlap_frames  # noqa: E402
from core.families import classify_outcome, generate_scene_outcomes, outcome_position  # noqa: E402
from core.features import build_training_clip  # noqa: E402
from core.generator import Generator  # noqa: E402
from core.observation import ego_states_from_log  # noqa: E402


def anatomy(gen: Generator, family: str, scenes: int, samples: int, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    rows = []  # one per sample of a scene whose deciding agent is generated
    outcomes: list[str] = []
    for fam, sd in evaluation_items("val", scenes, (family,)):
        worlds = generate_scene_outcomes(fam, sd)
        outcomes = list(worlds)
        if len(outcomes) != 2:
            continue
        scene = worlds[outcomes[0]]
        dec = scene.metadata["decisions"][0]
        frame = eval_frame(scene)
        clips = {
            o: build_training_clip(sc, frame, gen.feature_config, ego_states_from_log(sc)) for o, sc in worlds.items()
        }
        # outcome -> logged futures (A, T, 2) and valid (A, T) of the generated agents
        logs = {o: (gen.to_world(c.target, c.features)[..., :2], c.valid.numpy()) for o, c in clips.items()}
        feats = clips[outcomes[0]].features  # the observation, the same under both outcomes
        if dec["agent_id"] not in feats.gen_ids[0]:
            continue
        j_dec = feats.gen_ids[0].index(dec["agent_id"])
        x = gen.sample_full(gen.encode(feats), None, samples, 40, 10, "regular", generator=g)[0]
        poses = gen.to_world(x, feats)  # (S, A, T, 3)
        first = first_overlap_frames(poses, feats, feats.gen_mask[0].numpy(), scene)  # (S, A)
        for s in range(samples):
            agent_out = classify_outcome(scene, dec, poses[s, j_dec, :, :2], frame)
            position = outcome_position(dec, poses[s, j_dec, :, :2], frame)
            dist = {}
            for o, (xy, ok) in logs.items():
                dist[o] = float(np.linalg.norm(poses[s, 0, ok[0], :2] - xy[0, ok[0]], axis=-1).mean())
            ego_out = min(dist, key=dist.get)
            hits = [(int(first[s, j]), int(j)) for j in np.nonzero(first[s] >= 0)[0]]  # (frame, agent)
            errors = (np.nan, np.nan)
            if hits and agent_out is not None:  # at the first overlap, each one's distance from its own log
                k, j = min(hits)
                xy_e, _ = logs[ego_out]
                xy_a, _ = logs[agent_out]
                errors = (
                    float(np.linalg.norm(poses[s, 0, k, :2] - xy_e[0, k])),
                    float(np.linalg.norm(poses[s, j, k, :2] - xy_a[j, k])),
                )
            rows.append(
                {
                    "seed": sd,
                    "agent": agent_out,
                    "position": position,
                    "ego": ego_out,
                    "collision": bool(hits),
                    "with_decider": any(j == j_dec for _, j in hits),
                    "first_frame": min(hits)[0] if hits else -1,
                    "ego_error_m": errors[0],
                    "agent_error_m": errors[1],
                }
            )
    return {"family": family, "outcomes": outcomes, "rows": rows}


BETWEEN = (0.2, 0.8)  # a deciding agent's position between its two outcomes that reads as a blend of both


def _share_between(rows: list[dict]) -> float:
    pos = [r["position"] for r in rows if r["position"] is not None]
    return float(np.mean([BETWEEN[0] < v < BETWEEN[1] for v in pos])) if pos else float("nan")


def summary(result: dict) -> str:
    rows = result["rows"]
    n = len(rows)
    if n == 0:
        return f"{result['family']}: no scene with its deciding agent generated"
    lines = [f"{result['family']}: {n} samples of {len({r['seed'] for r in rows})} scenes, regular sampling"]
    coll = [r for r in rows if r["collision"]]
    lines.append(f"  collision rate {100 * len(coll) / n:.1f} % ({len(coll)} samples)")
    classified = [r for r in rows if r["agent"] is not None]
    cons = [r for r in classified if r["agent"] == r["ego"]]
    inc = [r for r in classified if r["agent"] != r["ego"]]
    for name, group in (("consistent (ego and agent show one outcome)", cons), ("inconsistent", inc)):
        c = sum(r["collision"] for r in group)
        rate = 100 * c / len(group) if group else float("nan")
        lines.append(f"  {name}: {100 * len(group) / n:.1f} % of samples, collision rate {rate:.1f} % ({c})")
    joint = Counter((r["agent"], r["ego"]) for r in coll)
    lines.append("  collisions by (agent's outcome, ego's outcome): " + ", ".join(
        f"({a}, ego as if {e}) {k}" for (a, e), k in joint.most_common()))  # fmt: skip
    if coll:
        dec = sum(r["with_decider"] for r in coll)
        t = np.array([r["first_frame"] for r in coll]) / 10 + 0.1
        lines.append(f"  with the deciding agent: {dec} of {len(coll)}; first overlap at {np.median(t):.1f} s "
                     f"median ({np.percentile(t, 10):.1f}-{np.percentile(t, 90):.1f} s, 10-90 %)")  # fmt: skip
        lines.append(
            f"  the deciding agent between its outcomes (position {BETWEEN[0]}-{BETWEEN[1]}, 0 and 1 = the two "
            f"reference tracks): {100 * _share_between(coll):.0f} % of the colliding samples, "
            f"{100 * _share_between(rows):.0f} % of all"
        )
        ee = np.array([r["ego_error_m"] for r in coll])
        ae = np.array([r["agent_error_m"] for r in coll])
        ok = np.isfinite(ee) & np.isfinite(ae)
        if ok.any():
            lines.append(
                f"  at the first overlap, distance from the log of the outcome each shows: ego {np.median(ee[ok]):.2f} m, "
                f"the other agent {np.median(ae[ok]):.2f} m (medians; the ego's is the larger in "
                f"{100 * np.mean(ee[ok] > ae[ok]):.0f} %)"
            )
        per_scene = Counter(r["seed"] for r in coll)
        top = per_scene.most_common(5)
        lines.append(f"  scenes with collisions: {len(per_scene)}; most: " + ", ".join(f"{s} ({k})" for s, k in top))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--family", default="pedestrian_crossing")
    ap.add_argument("--scenes", type=int, default=100)
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--checkpoint", default=None, help="exported checkpoint folder (default: the shipped one)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    gen = Generator.load(args.checkpoint) if args.checkpoint else Generator.load()
    print(summary(anatomy(gen, args.family, args.scenes, args.samples)))


if __name__ == "__main__":
    main()
