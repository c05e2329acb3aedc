"""The shipped generator's weights in models with the bottleneck cue input, its new weights zero (same outputs).

    .venv/bin/python experiments/pad_bottleneck_init.py OUT   # then: train --init OUT --bottleneck-features ...

The new input columns of each encoder's agent_in are zero, so the context tokens equal the shipped ones
(checked on one family frame and printed). Used for the fine-tune in docs/model.md, "A deeper G_full, and
where p is lost".
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.families import generate_scene
from core.features import build_features
from core.generator import CHECKPOINT_DIR, MODEL_NAMES, Generator, load_model
from core.model import TrajectoryDiT
from core.observation import observation_from_log
from core.train import export_checkpoint


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--checkpoint", type=Path, default=CHECKPOINT_DIR)
    a = ap.parse_args()
    models = {}
    for name in MODEL_NAMES:
        old = load_model(a.checkpoint / f"{name}.safetensors", name)
        if old.cfg.bottleneck_features:
            sys.exit(f"{a.checkpoint / f'{name}.safetensors'}: already has the bottleneck cues")
        new = TrajectoryDiT(dataclasses.replace(old.cfg, bottleneck_features=True))
        state = old.state_dict()
        key = "encoder.agent_in.fc1.weight"
        w, wide = state[key], new.state_dict()[key]
        state[key] = torch.cat([w, torch.zeros(w.shape[0], wide.shape[1] - w.shape[1])], 1)
        new.load_state_dict(state)
        models[name] = new.eval()
    meta = json.loads((a.checkpoint / "config.json").read_text())
    meta = {k: v for k, v in meta.items() if k not in ("models", "schedule")}
    meta["padded_from"] = str(a.checkpoint)
    export_checkpoint(a.out, models, meta)
    before, after = Generator.load(a.checkpoint), Generator.load(a.out)
    scene = generate_scene("narrow_passing", 1000003)
    feats = build_features(observation_from_log(scene, scene.start_frame))
    x, y = before.encode(feats), after.encode(feats)
    diff = max(
        float((x.shared.tokens - y.shared.tokens).abs().max()), float((x.full.tokens - y.full.tokens).abs().max())
    )
    print(f"wrote {a.out}; max |context token difference| to {a.checkpoint}: {diff:g}")


if __name__ == "__main__":
    main()
