"""Figure: how well the decision's outcome probability can be read off a trained encoder, and off what labels.

    .venv/bin/python experiments/probe_outcome.py [--checkpoint core/checkpoints] [--model G_full] [--scenes 16000]

A probe (4 learned queries per family attending over the frozen encoder's context tokens, then an MLP) is
trained on the start frames of "both"-outcome training clips (``train --outcomes both`` builds the same
cache) to predict the probability of the decision's first outcome, with binary cross-entropy against

* ``soft``: the probability the family gave the outcome (what a perfect model's sampled share is), or
* ``drawn``: one outcome drawn per scene with that probability (what training on logged futures sees), or
* ``redrawn``: an outcome drawn afresh at every visit (what ``train --outcomes both`` sees);

and scored on the last 1/8 of the scenes, which it never saw, as mean |predicted - true probability| and
Pearson r per family (the model report's mode-coverage figures, here for a direct prediction): on every
held-out scene, and on those whose deciding agent is generated (what the model report scores; in
``unprotected_left`` and ``narrow_passing`` it is mostly beyond the feature radius). ``--labels soft``
fits the soft labels only (~1 min). The
encoder stays frozen; the probe's two runs share every other choice. 2 threads: ~2 min per label kind
on 16,000 scenes, after the clips are cached.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.families import FAMILIES
from core.generator import CHECKPOINT_DIR, MODEL_NAMES, load_model
from core.train import DataSpec, batch_from_arrays, load_or_generate, start_clips


class Probe(torch.nn.Module):
    """Per family: Q learned queries attend over the context tokens; an MLP maps them to one logit."""

    def __init__(self, d: int, families: int, queries: int = 4):
        super().__init__()
        self.q = torch.nn.Parameter(torch.randn(families, queries, d) * 0.1)
        self.k, self.v = torch.nn.Linear(d, d), torch.nn.Linear(d, d)
        self.mlp = torch.nn.Sequential(torch.nn.Linear(queries * d, 128), torch.nn.GELU(), torch.nn.Linear(128, 1))

    def forward(self, tokens, mask, family):  # (B, N, C), (B, N), (B,) -> (B,) logits
        att = torch.einsum("bqc,bnc->bqn", self.q[family], self.k(tokens)) / tokens.shape[-1] ** 0.5
        att = att.masked_fill(~mask[:, None], float("-inf")).softmax(-1)  # (B, Q, N)
        return self.mlp(torch.einsum("bqn,bnc->bqc", att, self.v(tokens)).flatten(1))[:, 0]


def encode_start_frames(model, data, spec: DataSpec, batch: int = 500):
    """Context tokens (S, N, C) and mask (S, N) of every scene's start frame (its first clip, first outcome)."""
    idx = start_clips(data, spec)
    toks, masks = [], []
    with torch.inference_mode():
        for s in range(0, len(idx), batch):
            feats, _, _ = batch_from_arrays(data, idx[s : s + batch])
            x, m = model.encoder(feats)  # (b, n, C), (b, n): n varies by batch (trailing padding is cut)
            toks.append(x)
            masks.append(m)
    n = max(t.shape[1] for t in toks)
    tokens = torch.cat([torch.nn.functional.pad(t, (0, 0, 0, n - t.shape[1])) for t in toks])
    mask = torch.cat([torch.nn.functional.pad(m, (0, n - m.shape[1])) for m in masks])
    return tokens, mask, data["outcome_p"][idx].astype(np.float64)


def deciding_agent_generated(data, idx: np.ndarray, threshold: float = 0.1) -> np.ndarray:
    """(S,) bool per start clip of "both"-outcome data: does a generated agent other than the ego (slot >= 1)
    move differently under the two outcomes (rms over the coordinates above ``threshold`` model units at
    some frame valid in both)? That is the deciding agent within the model's view; where it is beyond
    the feature radius, p cannot be known from the observation (the model report leaves those out)."""
    a, b = data["target"][idx][:, 1:], data["target"][idx ^ 1][:, 1:]  # (S, A-1, T, D)
    both = data["valid"][idx][:, 1:] & data["valid"][idx ^ 1][:, 1:]  # (S, A-1, T)
    differs = (np.square(a - b).mean(-1) > threshold**2) & both
    return differs.reshape(len(idx), -1).any(1)


def _scores(q, p, family, rows):
    out = {}
    for k, name in enumerate(FAMILIES):
        s = rows & (family == k)
        if s.sum() < 3:
            out[name] = (float("nan"), float("nan"), int(s.sum()))
            continue
        r = float(np.corrcoef(q[s], p[s])[0, 1]) if q[s].std() > 0 and p[s].std() > 0 else float("nan")
        out[name] = (float(np.abs(q[s] - p[s]).mean()), r, int(s.sum()))
    return out


def fit_and_score(tokens, mask, family, label, p, train, steps: int, seed: int = 0, redraw: bool = False,
                  visible: np.ndarray | None = None):  # fmt: skip
    """Per family (MAE, r, n) of the probe's probability against p on the held-out scenes, and (with
    ``visible``, (S,) bool) on the held-out scenes whose deciding agent is generated. label (S,) in [0, 1];
    redraw: the label is a probability, and every visit draws a 0 / 1 outcome from it."""
    torch.manual_seed(seed)
    probe = Probe(tokens.shape[-1], len(FAMILIES))
    opt = torch.optim.AdamW(probe.parameters(), 2e-3, weight_decay=1e-3)
    rng = np.random.default_rng(seed)
    rows, fam_t, y = np.flatnonzero(train), torch.from_numpy(family), torch.from_numpy(label).float()
    for _ in range(steps):
        b = torch.from_numpy(rng.choice(rows, 256))
        yb = (torch.rand(len(b)) < y[b]).float() if redraw else y[b]
        loss = torch.nn.functional.binary_cross_entropy_with_logits(probe(tokens[b], mask[b], fam_t[b]), yb)
        opt.zero_grad()
        loss.backward()
        opt.step()
    test = np.flatnonzero(~train)
    with torch.inference_mode():
        q = torch.sigmoid(probe(tokens[test], mask[test], fam_t[test])).double().numpy()
    pt, ft = p[test], family[test]
    every = _scores(q, pt, ft, np.ones(len(test), bool))
    return every, (None if visible is None else _scores(q, pt, ft, visible[test]))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", type=Path, default=CHECKPOINT_DIR)
    ap.add_argument("--model", choices=MODEL_NAMES, default="G_full")
    ap.add_argument("--scenes", type=int, default=16000, help="training scenes of the 'both' clip cache")
    ap.add_argument("--clips-per-scene", type=int, default=3)
    ap.add_argument("--steps", type=int, default=3000, help="probe optimiser steps (batch 256)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--labels", default="soft,drawn,redrawn", help="label kinds to fit (comma-separated)")
    a = ap.parse_args()
    kinds = [k.strip() for k in a.labels.split(",") if k.strip()]
    if not kinds or any(k not in ("soft", "drawn", "redrawn") for k in kinds):
        sys.exit(f"--labels: {a.labels!r}: expected a comma-separated subset of soft, drawn, redrawn")
    torch.set_num_threads(a.threads)
    spec = DataSpec(num_scenes=a.scenes, clips_per_scene=a.clips_per_scene, outcomes="both")
    data = load_or_generate(spec)
    model = load_model(a.checkpoint / f"{a.model}.safetensors", a.model)
    t0 = time.perf_counter()
    try:
        tokens, mask, p = encode_start_frames(model, data, spec)
    except ValueError as err:  # failed scenes: the clips' families are unknown
        sys.exit(f"{err}; use other --scenes")
    family = np.arange(a.scenes) % len(FAMILIES)  # split_items interleaves the families
    visible = deciding_agent_generated(data, start_clips(data, spec))
    train = np.arange(a.scenes) < a.scenes - a.scenes // 8
    drawn = (np.random.default_rng(1).random(a.scenes) < p).astype(np.float64)
    print(f"{a.checkpoint} {a.model}: {a.scenes} start frames encoded in {time.perf_counter() - t0:.1f} s; "
          f"probe trained on {int(train.sum())}, scored on {int((~train).sum())}")  # fmt: skip
    means = np.array([p[train][family[train] == k].mean() for k in range(len(FAMILIES))])
    const = means[family[~train]]
    rows = {"constant (the family's mean)": _scores(const, p[~train], family[~train], np.ones((~train).sum(), bool))}
    seen = {"constant (the family's mean)": _scores(const, p[~train], family[~train], visible[~train])}
    labels = {"soft": (p, False), "drawn": (drawn, False), "redrawn": (p, True)}
    for kind in kinds:
        t0 = time.perf_counter()
        label, redraw = labels[kind]
        name = f"probe, {kind} labels"
        rows[name], seen[name] = fit_and_score(tokens, mask, family, label, p, train, a.steps, redraw=redraw,
                                               visible=visible)  # fmt: skip
        print(f"  {kind}: {time.perf_counter() - t0:.0f} s")
    for title, table in (("every held-out scene", rows), ("held-out scenes whose deciding agent is generated", seen)):
        print(f"\n{title} (MAE / r, n)\n\n| row | " + " | ".join(FAMILIES) + " |\n|---|" + "---|" * len(FAMILIES))
        for row, vals in table.items():
            cells = [
                "-" if np.isnan(m) else f"{m:.3f}" + ("" if np.isnan(r) else f" / {r:.2f}") + f" (n={n})"
                for m, r, n in (vals[f] for f in FAMILIES)
            ]
            print(f"| {row} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
