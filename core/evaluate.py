"""Model report on held-out generated scenes: accuracy, sample plausibility and mode coverage.

Per val scene, at its start frame (or, ``--frame pre-decision``, 0.5 s before its first decision):
``samples`` full futures with the regular strategy (independent G_full samples) and, when
``--two-stage``, the CoPlanner pipeline (K anchors x N branches, pivot).

* minADE / minFDE [m] over the samples, ego (rear axle) and agents (box centres, per agent then mean);
* collision rate: share of samples in which the ego box overlaps a generated agent's box at any frame;
* off-road rate: share of samples whose ego box centre leaves the drivable area at any frame
  (beside the same rate of the logged future);
* mode coverage: for scenes with a binary decision whose agent is generated, the share of samples
  that ``classify_outcome`` assigns to the first outcome (``--outcome-vote``: at the frame where the two
  outcomes are furthest apart, the default since 2026-12-18, or the earlier median over frames; see
  ``core/families/outcomes.py`` and ``experiments/classifier_floor.py``) vs its true probability: MAE and Pearson
  correlation per family, beside a scene-blind 50/50 answer and the sampling-noise floor of a perfect
  model (binomial draws with the true probabilities and the same number of classified samples);
* leak check: Pearson r of the sampled share with the outcome the log took, beside r of the true
  probability with it. A model that knows only what the observation can tell (the probability)
  cannot beat the latter by more than noise; a clearly higher r means the t = 0 observation reveals
  the outcome (the families-1 routes did: lane_change 0.74 against 0.28).
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import shapely
import torch
from tqdm import tqdm

from .collision import obb_intersect
from .datatypes import StateIndex
from .errors import ConfigError
from .families import FAMILIES, classify_outcome, generate_scene, split_items
from .features import build_training_clip
from .generator import Generator
from .geometry import rear_axle_to_center
from .observation import ego_states_from_log
from .plausibility import Guidance

REPO = Path(__file__).resolve().parent.parent


def _pearson(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) < 3 or a.std() < 1e-9 or b.std() < 1e-9:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


def _errors(pred: np.ndarray, true: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """pred (S, A, T, 3), true (A, T, 3), valid (A, T) -> minADE (A,), minFDE (A,) over S (NaN: no valid frame)."""
    d = np.linalg.norm(pred[..., :2] - true[None, ..., :2], axis=-1)  # (S, A, T)
    n = valid.sum(-1)  # (A,)
    ade = (d * valid[None]).sum(-1) / np.maximum(n, 1)  # (S, A)
    last = np.where(n > 0, valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1), 0)  # (A,)
    fde = d[:, np.arange(d.shape[1]), last]  # (S, A)
    bad = n == 0
    mina, minf = ade.min(0), fde.min(0)
    mina[bad], minf[bad] = np.nan, np.nan
    return mina, minf


def _collisions(poses: np.ndarray, feats, gen_mask: np.ndarray, scene, valid: np.ndarray | None = None) -> np.ndarray:
    """(S,) bool: ego box overlaps any generated agent's box at any frame. poses (S, A, T, 3) world;
    valid (A, T) restricts the check to frames where both boxes exist (logged futures)."""
    return (first_overlap_frames(poses, feats, gen_mask, scene, valid) >= 0).any(-1)


def first_overlap_frames(
    poses: np.ndarray, feats, gen_mask: np.ndarray, scene, valid: np.ndarray | None = None
) -> np.ndarray:
    """(S, A) int: the first future frame index at which the ego box overlaps generated agent j's box in
    sample s, -1 where it never does (and for the ego's own column and agents not generated)."""
    spec = scene.ego_spec
    sizes = feats.gen_sizes[0].numpy()
    ego_c = rear_axle_to_center(poses[:, 0, :, :2], poses[:, 0, :, 2], spec.rear_axle_to_center)  # (S, T, 2)
    first = np.full(poses.shape[:2], -1, int)
    for j in np.nonzero(gen_mask)[0][1:]:
        ov = obb_intersect(
            ego_c,
            poses[:, 0, :, 2],
            spec.length / 2,
            spec.width / 2,
            poses[:, j, :, :2],
            poses[:, j, :, 2],
            sizes[j, 0] / 2,
            sizes[j, 1] / 2,
        )  # (S, T)  fmt: skip
        if valid is not None:
            ov &= valid[0] & valid[j]
        first[:, j] = np.where(ov.any(-1), np.argmax(ov, axis=-1), -1)
    return first


def _offroad(ego_poses: np.ndarray, scene) -> np.ndarray:
    """(S,) bool: ego box centre outside the drivable area at any frame. ego_poses (S, T, 3) rear axle."""
    c = rear_axle_to_center(ego_poses[..., :2], ego_poses[..., 2], scene.ego_spec.rear_axle_to_center)
    inside = shapely.contains_xy(scene.map.drivable_union, c[..., 0].ravel(), c[..., 1].ravel())
    return ~inside.reshape(c.shape[:-1]).all(-1)


def _mode_shares(
    scene, feats, poses: np.ndarray, frame: int, logged: np.ndarray | None = None, vote: str = "peak"
) -> list[dict]:
    """Per binary decision whose agent is generated: share of samples showing the first outcome (and,
    given the logged future poses (A, T, 3), whether the log shows it: 1.0 / 0.0, None if unclassified)."""
    out = []
    for dec in scene.metadata.get("decisions", []):
        if len(dec.get("outcomes", [])) != 2 or dec.get("agent_id") not in feats.gen_ids[0]:
            continue
        j = feats.gen_ids[0].index(dec["agent_id"])
        labels = [classify_outcome(scene, dec, poses[s, j, :, :2], frame, vote) for s in range(poses.shape[0])]
        first = sum(lab == dec["outcomes"][0] for lab in labels)
        known = sum(lab is not None for lab in labels)
        if known == 0:
            continue
        rec = {"p_true": float(dec["probability"][dec["outcomes"][0]]), "share": first / known, "classified": known}
        if logged is not None:
            lab = classify_outcome(scene, dec, logged[j, :, :2], frame, vote)
            rec["logged_first"] = None if lab is None else float(lab == dec["outcomes"][0])
        out.append(rec)
    return out


def _binary_decisions(scene) -> list[dict]:
    """The scene's decisions with two outcomes (the ones the report can score)."""
    return [d for d in scene.metadata.get("decisions", []) if len(d.get("outcomes", [])) == 2]


def _unscored_decision(scene, feats, frame: int, ego_xy: np.ndarray, radius: float) -> str | None:
    """Why a binary decision cannot be scored at ``frame``: "beyond_radius" when its agent is not
    observed within the feature radius of the ego (so the model cannot know it exists),
    "not_generated" when it is observed but not among the generated agents; None when it is."""
    for dec in _binary_decisions(scene):
        if dec.get("agent_id") in feats.gen_ids[0]:
            continue
        agent = scene.agent_index.get(dec.get("agent_id"))
        track = scene.agents[agent].track if agent is not None else None
        if track is None or not track.valid[frame]:
            return "beyond_radius"
        dist = float(np.hypot(*(track.xy[frame] - ego_xy)))
        return "beyond_radius" if dist > radius else "not_generated"
    return None


PRE_DECISION_FRAMES = 5  # [frames] --frame pre-decision evaluates 0.5 s before the scene's first decision
EVAL_FRAMES = ("start", "pre-decision")


def eval_frame(scene, where: str = "start") -> int:
    """The frame a scene is evaluated at: its start frame, or (``pre-decision``) PRE_DECISION_FRAMES
    before its first binary decision (never before the start frame). Both outcomes' observations are
    identical up to there (tests/test_families.py), so the true probability is still the scene's."""
    if where == "start":
        return scene.start_frame
    if where not in EVAL_FRAMES:
        raise ValueError(f"unknown evaluation frame {where!r} ({' | '.join(EVAL_FRAMES)})")
    decs = _binary_decisions(scene)
    if not decs:
        return scene.start_frame
    return max(scene.start_frame, min(d["decision_frame"] for d in decs) - PRE_DECISION_FRAMES)


def evaluate(gen: Generator, items, samples: int = 64, steps: int = 10, tb_frames: int = 40, two_stage: bool = True,
             seed: int = 0, progress: bool = True, where: str = "start", guidance: Guidance | None = None,
             vote: str = "peak") -> dict:  # fmt: skip

    g = torch.Generator().manual_seed(seed)
    strategies = ["regular"] + (["two_stage"] if two_stage else [])
    acc = {s: defaultdict(list) for s in strategies}
    modes = {s: defaultdict(list) for s in strategies}
    by_family = {s: defaultdict(lambda: defaultdict(list)) for s in strategies}  # family -> rate -> per scene
    log_offroad, log_collision = [], []
    unscored = defaultdict(lambda: {"decisions": 0, "beyond_radius": 0, "not_generated": 0})
    k = int(round(samples**0.5))
    for family, sd in tqdm(items, desc="evaluate", disable=not progress):
        scene = generate_scene(family, sd)
        es = ego_states_from_log(scene)
        frame = eval_frame(scene, where)
        clip = build_training_clip(scene, frame, gen.feature_config, es)
        feats, valid = clip.features, clip.valid.numpy()
        true = gen.to_world(clip.target, feats)  # (A, T, 3)
        gm = feats.gen_mask[0].numpy()
        log_offroad.append(bool(_offroad(true[None, 0], scene)[0]))
        log_collision.append(bool(_collisions(true[None], feats, gm, scene, valid)[0]))
        if _binary_decisions(scene):
            unscored[family]["decisions"] += 1
            ego_xy = es[frame, [StateIndex.X, StateIndex.Y]]
            why = _unscored_decision(scene, feats, frame, ego_xy, gen.feature_config.radius)
            if why is not None:
                unscored[family][why] += 1
        ctx = gen.encode(feats)
        for strat in strategies:
            if strat == "regular":
                x = gen.sample_full(ctx, None, samples, tb_frames, steps, "regular", generator=g, guidance=guidance)[0]
            else:
                anchors = gen.sample_shared(ctx, k, tb_frames, steps, generator=g, guidance=guidance)
                x = gen.sample_full(ctx, anchors, k, tb_frames, steps, "pivot", generator=g, guidance=guidance)
                x = x.flatten(0, 1)
            poses = gen.to_world(x, feats)  # (S, A, T, 3)
            ade, fde = _errors(poses, true, valid & gm[:, None])
            a = acc[strat]
            a["ego_minADE"].append(ade[0])
            a["ego_minFDE"].append(fde[0])
            if np.isfinite(ade[1:]).any():
                a["agent_minADE"].append(np.nanmean(ade[1:]))
                a["agent_minFDE"].append(np.nanmean(fde[1:]))
            a["collision"].append(_collisions(poses, feats, gm, scene).mean())
            a["offroad"].append(_offroad(poses[:, 0], scene).mean())
            for key in ("collision", "offroad"):
                by_family[strat][family][key].append(a[key][-1])
            for rec in _mode_shares(scene, feats, poses, frame, true, vote):
                modes[strat][family].append({"seed": int(sd), **rec})
    report = _summarise(acc, modes, log_offroad, samples, seed, by_family)
    report["logged_future_collision"] = float(np.mean(log_collision)) if log_collision else float("nan")
    report["unscored_decisions"] = {f: dict(v) for f, v in sorted(unscored.items())}
    return report


def _summarise(acc, modes, log_offroad, samples, seed, by_family=None) -> dict:
    """The report from the per-scene lists: ``acc[strategy][metric]`` (one value per scene), ``modes[strategy]
    [family]`` (one record per scored decision) and, if given, ``by_family[strategy][family][metric]`` for
    the collision and off-road rates per family (``per_family``: where the sample collisions come from)."""
    rng = np.random.default_rng(seed)
    report = {"samples_per_scene": samples, "strategies": {}, "reference": {}}
    for strat, a in acc.items():
        row = {k: float(np.mean(v)) for k, v in a.items()}
        fams = {}
        for fam, recs in sorted(modes[strat].items()):
            p = np.array([r["p_true"] for r in recs])
            s = np.array([r["share"] for r in recs])
            fams[fam] = {
                "scenes": len(recs),
                "mae": float(np.abs(s - p).mean()),
                "corr": _pearson(s, p),
                "corr_logged": _corr_logged(recs, "share"),
            }
        row["mode_coverage"] = fams
        if by_family is not None:
            row["per_family"] = {
                fam: {"scenes": len(r["collision"]), **{k: float(np.mean(v)) for k, v in r.items()}}
                for fam, r in sorted(by_family[strat].items())
            }
        # one row per scored decision, to see where a family's error comes from (bias, scatter, a few scenes)
        row["mode_coverage_scenes"] = {
            fam: [{k: r[k] for k in ("seed", "p_true", "share", "classified", "logged_first") if k in r} for r in recs]
            for fam, recs in sorted(modes[strat].items())
        }
        report["strategies"][strat] = row
    # references on the regular strategy's labelled scenes
    ref_blind, ref_floor, ref_prob = {}, {}, {}
    for fam, recs in sorted(modes[next(iter(acc))].items()):
        p = np.array([r["p_true"] for r in recs])
        n = np.array([r["classified"] for r in recs])
        ref_blind[fam] = {"scenes": len(recs), "mae": float(np.abs(0.5 - p).mean()), "corr": float("nan")}
        ref_prob[fam] = {"scenes": len(recs), "corr_logged": _corr_logged(recs, "p_true")}
        maes, cors = [], []
        for _ in range(200):
            sim = rng.binomial(n, p) / n
            maes.append(np.abs(sim - p).mean())
            cors.append(_pearson(sim, p))
        cors = [c for c in cors if np.isfinite(c)]
        ref_floor[fam] = {
            "scenes": len(recs),
            "mae": float(np.mean(maes)),
            "corr": float(np.mean(cors)) if cors else float("nan"),
        }
    report["reference"] = {"blind_50_50": ref_blind, "sampling_floor": ref_floor, "true_probability": ref_prob}
    report["logged_future_offroad"] = float(np.mean(log_offroad)) if log_offroad else float("nan")
    return report


def _corr_logged(recs: list[dict], key: str) -> float:
    """Pearson r of recs' ``key`` with the logged outcome (1 = first), over recs whose log is classified."""
    pairs = [(r[key], r["logged_first"]) for r in recs if r.get("logged_first") is not None]
    if len(pairs) < 3:
        return float("nan")
    a, b = np.array(pairs, float).T
    return _pearson(a, b)


def markdown(report: dict) -> str:
    lines = []
    if report.get("families"):
        lines.append(f"families: {', '.join(report['families'])}\n")
    if report.get("sampler", "dpmpp_2m") != "dpmpp_2m":
        lines.append(f"sampler: {report['sampler']}, {report.get('steps')} steps\n")
    if report.get("guidance"):
        g = report["guidance"]
        lines.append("sampled with collision guidance: " + ", ".join(f"{k} {v:g}" for k, v in g.items()) + "\n")
    lines += [
        "| strategy | ego minADE | ego minFDE | agent minADE | agent minFDE | collision | off-road |",
        "|---|---|---|---|---|---|---|",
    ]
    for s, r in report["strategies"].items():
        lines.append(
            f"| {s} | {r.get('ego_minADE', float('nan')):.2f} | {r.get('ego_minFDE', float('nan')):.2f} | "
            f"{r.get('agent_minADE', float('nan')):.2f} | {r.get('agent_minFDE', float('nan')):.2f} | "
            f"{100 * r['collision']:.1f} % | {100 * r['offroad']:.1f} % |"
        )
    lines.append(
        f"\nlogged future (reference): collision {100 * report.get('logged_future_collision', float('nan')):.1f} %, "
        f"off-road {100 * report['logged_future_offroad']:.1f} %\n"
    )
    rows = {f"model {s}": r["mode_coverage"] for s, r in report["strategies"].items()}
    rows["blind 50/50"] = report["reference"]["blind_50_50"]
    rows["perfect model, sampling floor"] = report["reference"]["sampling_floor"]
    fams = sorted({f for r in rows.values() for f in r})
    rule = {"peak": "at the frame where the outcomes are furthest apart", "median": "by the median over frames"}
    lines.append(
        "mode coverage (MAE / Pearson r of the sampled outcome share vs the true probability; a sample's outcome "
        f"read {rule[report.get('outcome_vote', 'median')]})\n"  # reports without the key predate the peak rule
    )
    lines.append("| row | " + " | ".join(fams) + " |")
    lines.append("|---|" + "---|" * len(fams))
    for name, r in rows.items():
        cells = [f"{r[f]['mae']:.3f} / {r[f]['corr']:.2f} (n={r[f]['scenes']})" if f in r else "-" for f in fams]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    unscored = {
        f: u for f, u in report.get("unscored_decisions", {}).items() if u["beyond_radius"] + u["not_generated"]
    }
    if unscored:
        lines.append(
            f"\ndecisions not scored (their agent is not generated at the {report.get('frame', 'start')} frame): "
            + "; ".join(
                f"{f} {u['beyond_radius'] + u['not_generated']} of {u['decisions']} "
                f"({u['beyond_radius']} beyond the feature radius)"
                for f, u in unscored.items()
            )
        )
    lines += _per_family_rate_lines(report)
    lines += _calibration_lines(report)
    leak = {f"model {s}": r["mode_coverage"] for s, r in report["strategies"].items()}
    leak["true probability"] = report["reference"].get("true_probability", {})
    lines.append(
        "\nleak check (Pearson r with the outcome the log took; the model should not beat the true probability)\n"
    )
    lines.append("| row | " + " | ".join(fams) + " |")
    lines.append("|---|" + "---|" * len(fams))
    for name, r in leak.items():
        cells = [f"{r[f].get('corr_logged', float('nan')):.2f}" if f in r else "-" for f in fams]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _per_family_rate_lines(report: dict) -> list[str]:
    """Markdown: each strategy's sample collision and off-road rates per family (every evaluated scene of
    the family, scored decision or not). Empty for reports written before these rates were kept."""
    rows = {s: r["per_family"] for s, r in report["strategies"].items() if r.get("per_family")}
    if not rows:
        return []
    fams = sorted({f for r in rows.values() for f in r})
    lines = ["\nsample collision / off-road per family (share of samples; n scenes)\n"]
    lines.append("| strategy | " + " | ".join(fams) + " |")
    lines.append("|---|" + "---|" * len(fams))
    for s, r in rows.items():
        cells = [
            f"{100 * r[f]['collision']:.1f} / {100 * r[f]['offroad']:.1f} % (n={r[f]['scenes']})" if f in r else "-"
            for f in fams
        ]
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    return lines


CALIBRATION_BINS = (0.0, 0.3, 0.7, 1.0)  # true-probability bins of the calibration table


def _calibration_lines(report: dict) -> list[str]:
    """Markdown: per family, the mean of (sampled share - true probability) within bins of the true
    probability, for the first strategy's scored decisions: a model that shrinks its shares towards
    the middle shows + in the low bin and - in the high one. Empty for reports without per-scene rows."""
    strat, row = next(iter(report["strategies"].items()))
    per_scene = row.get("mode_coverage_scenes")
    if not per_scene:
        return []
    edges = CALIBRATION_BINS
    names = [f"p in [{lo:.1f}, {hi:.1f}{']' if hi == edges[-1] else ')'}" for lo, hi in zip(edges, edges[1:])]
    lines = [
        f"\ncalibration, model {strat} (mean sampled share - true probability by bin of the true probability; n)\n",
        "| family | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for fam, recs in per_scene.items():
        p = np.array([r["p_true"] for r in recs])
        d = np.array([r["share"] for r in recs]) - p
        cells = []
        for i, (lo, hi) in enumerate(zip(edges, edges[1:])):
            m = (p >= lo) & ((p <= hi) if i == len(edges) - 2 else (p < hi))
            if not m.any():
                cells.append("-")
                continue
            mean = round(float(d[m].mean()), 3) + 0.0  # + 0.0 turns -0.0 into 0.0 (no "-0.000")
            cells.append(f"{mean:+.3f} (n={int(m.sum())})")
        lines.append(f"| {fam} | " + " | ".join(cells) + " |")
    return lines


def parse_families(text: str | None) -> tuple[str, ...] | None:
    """``--families a,b`` -> ("a", "b"), or None for every family; an unknown name is a ConfigError."""
    if text is None:
        return None
    names = tuple(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))
    bad = [n for n in names if n not in FAMILIES]
    if bad or not names:
        raise ConfigError(
            f"--families: {', '.join(map(repr, bad)) if bad else 'empty'} is not a family "
            f"(allowed: {', '.join(FAMILIES)})"
        )
    return names


def evaluation_items(split: str, scenes: int, families: tuple[str, ...] | None = None) -> list[tuple[str, int]]:
    """The first ``scenes`` (family, seed) pairs of the split, families interleaved; with ``families``, the
    first ``scenes`` of those families' pairs (the same seeds, in the same order, as without the filter)."""
    if scenes < 1:
        raise ConfigError(f"--scenes: {scenes} (at least 1)")
    if families is None:
        return split_items(split, scenes)
    per = -(-scenes // len(families))
    return [it for it in split_items(split, per * len(FAMILIES)) if it[0] in families][:scenes]
