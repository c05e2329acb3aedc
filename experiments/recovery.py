"""Figure: does the generator bring an ego that has been off its lane's centre back to it? (open loop)

    .venv/bin/python experiments/recovery.py [--checkpoints shipped,runs/ft-perturb2/export] [--offset 1.0]
        [--samples 16] [--after 2]

For a few val scenes (two ``cut_in``, one ``lead_brake``, one ``merge``), ``--after`` seconds past the
start frame, the ego is moved ``--offset`` metres left and right of its logged path for its whole
2 s history (``core.augment.perturb_ego`` with e_start = e0 and psi0 = 0: a parallel offset) and the
scene is re-expressed around it. G_full then samples ``--samples`` regular futures, and this prints
the median lateral offset of the generated ego from the nearest heading-compatible lane centre at 2,
4 and 8 s. An expert returns to the centre (the perturbation's own target does within the recovery
distance); a model that has only seen centred egos keeps the offset, and in closed loop the
offset then grows (``experiments/lateral_drift.py``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.augment import perturb_ego
from core.families import generate_scene
from core.features import FeatureConfig, Features, build_training_clip, collate, to_ego_frame
from core.generator import Generator

SCENES = (("cut_in", 1000003), ("cut_in", 1000007), ("lead_brake", 1000001), ("merge", 1000002))
AT = (19, 39, 79)  # future frames: 2, 4, 8 s


def lane_offset(poses: np.ndarray, feats: Features, cfg: FeatureConfig = FeatureConfig()) -> np.ndarray:
    """Signed offset (left +) of poses (M, 3) from the nearest heading-compatible lane point of feats."""
    lanes = feats.lanes[0][feats.lanes_mask[0]].double().numpy()
    pts = lanes[..., :2].reshape(-1, 2) * cfg.pos_scale
    c, s = lanes[..., 2].reshape(-1), lanes[..., 3].reshape(-1)
    out = []
    for x, y, h in poses:
        d = np.hypot(pts[:, 0] - x, pts[:, 1] - y)
        d[c * np.cos(h) + s * np.sin(h) <= 0.5] = np.inf
        i = int(np.argmin(d))
        out.append(-s[i] * (x - pts[i, 0]) + c[i] * (y - pts[i, 1]))
    return np.array(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoints", default="shipped")
    ap.add_argument("--offset", type=float, default=1.0, help="[m] the ego's parallel offset, left and right")
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--after", type=float, default=2.0, help="[s] past the start frame")
    args = ap.parse_args(argv)
    for ck in args.checkpoints.split(","):
        if ck != "shipped" and not (Path(ck) / "G_full.safetensors").is_file():
            ap.error(f"--checkpoints: {ck} has no G_full.safetensors (give checkpoint folders, or 'shipped')")
    torch.set_num_threads(1)
    for ck in args.checkpoints.split(","):
        gen = Generator.load(None if ck == "shipped" else ck)
        print(f"# {ck}: median lane offset [m] of {args.samples} ego samples at 2 / 4 / 8 s, ego held off the centre")
        means = []
        for family, seed in SCENES:
            scene = generate_scene(family, seed)
            clip = build_training_clip(scene, scene.start_frame + int(round(args.after * 10)))
            feats, target, valid = collate([clip.features]), clip.target[None], clip.valid[None]
            for e0 in (-args.offset, args.offset):
                moved, _, _, applied = perturb_ego(
                    feats, target, valid, None, None, torch.Generator(), e0=[e0], psi0=[0.0], recover_m=[30.0],
                    e_start=[e0],
                )  # fmt: skip
                if not applied.all():
                    print(f"  {family}:{seed} e0 {e0:+.1f}: not applied (slow or short history)")
                    continue
                x = gen.sample_full(gen.encode(moved), None, args.samples, 40, 10, "regular",
                                    torch.Generator().manual_seed(0))[0]  # fmt: skip
                many = Features(**{**moved.tensors(), "gen_current": moved.gen_current.expand(args.samples, -1, -1)})
                ego = to_ego_frame(torch.as_tensor(x[:, :1]).double(), many)[:, 0].numpy()  # (M, T, 3)
                off = np.median(np.stack([lane_offset(e[list(AT)], moved) for e in ego]), 0)
                means.append(off / e0)
                print(f"  {family}:{seed} e0 {e0:+.1f}: {off[0]:+.2f} / {off[1]:+.2f} / {off[2]:+.2f}")
        kept = np.mean(means, 0)
        print(f"  share of the offset kept (mean over rows): {kept[0]:.2f} / {kept[1]:.2f} / {kept[2]:.2f}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
