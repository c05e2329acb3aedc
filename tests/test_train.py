"""Training: a tiny model overfits one scene, checkpoints round-trip, bad checkpoints fail clearly."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from core.diffusion import VPSchedule
from core.features import build_training_clip
from core.generator import CheckpointError, Generator
from core.model import MODEL_CONFIGS, ModelConfig, TrajectoryDiT
from core.observation import ego_states_from_log
from core.train import FEATURE_KEYS, TrainConfig, export_checkpoint, full_loss, shared_loss, train
from tests.test_features import tiny_scene


def _arrays(n_scenes=2, frames=(25, 40)):
    clips = []
    for s in range(n_scenes):
        scene = tiny_scene(s)
        es = ego_states_from_log(scene)
        clips += [build_training_clip(scene, f, ego_states=es) for f in frames]
    data = {k: np.stack([getattr(c.features, k)[0].numpy() for c in clips]) for k in FEATURE_KEYS}
    data["target"] = np.stack([c.target.numpy() for c in clips])
    data["valid"] = np.stack([c.valid.numpy() for c in clips])
    return data


@pytest.fixture
def one_thread():
    """Tiny ops: one thread avoids oversubscription on the shared 2-core machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_tiny_model_overfits_a_single_scene(one_thread):
    torch.manual_seed(0)
    cfg = ModelConfig(horizon=80, conditional=True, d_model=32, heads=2, dit_blocks=1)
    model = TrajectoryDiT(cfg)
    sched = VPSchedule()
    clip = build_training_clip(tiny_scene(2), 50)  # agent a1 brakes inside the horizon
    from core.features import collate

    feats = collate([clip.features] * 8)
    tgt = clip.target[None].repeat(8, 1, 1, 1)
    val = clip.valid[None].repeat(8, 1, 1)
    gen = torch.Generator().manual_seed(0)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    tc = TrainConfig()
    losses = []
    for _ in range(300):
        loss = full_loss(model, sched, feats, tgt, val, gen, tc)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    start, end = np.mean(losses[:10]), np.mean(losses[-20:])
    assert end < start / 10, (start, end)


def test_shared_loss_uses_six_seconds():
    model = TrajectoryDiT(MODEL_CONFIGS["G_shared"])
    data = _arrays(1, (30,))
    from core.train import batch_from_arrays

    feats, tgt, val = batch_from_arrays(data, np.array([0]))
    loss = shared_loss(model, VPSchedule(), feats, tgt, val, torch.Generator().manual_seed(0))
    assert torch.isfinite(loss) and tgt.shape[2] == 80 and model.cfg.horizon == 60


def test_train_resumes_and_exports_loadable_checkpoint(tmp_path, one_thread):
    data = _arrays()
    cfg = TrainConfig(steps=3, batch=4, warmup=1, log_every=1)
    run, out = tmp_path / "run", tmp_path / "ckpt"
    s1 = train(data, None, cfg, run, out, {"seed": 0}, progress=False)
    assert s1["steps"] == 3 and (run / "train_state.safetensors").exists()
    s2 = train(data, None, TrainConfig(steps=5, batch=4, warmup=1, log_every=1), run, out, {"seed": 0}, progress=False)
    assert s2["steps"] == 5  # resumed at 3, two more steps
    gen = Generator.load(out)
    assert gen.info["steps"] == 5 and gen.info["seed"] == 0
    from safetensors.torch import load_file

    ema = load_file(str(out / "G_full.safetensors"))
    for k, v in gen.full.state_dict().items():
        assert torch.equal(v, ema[k])


def test_corrupt_or_mismatched_checkpoint_names_the_file(tmp_path):
    models = {n: TrajectoryDiT(MODEL_CONFIGS[n]) for n in ("G_shared", "G_full")}
    export_checkpoint(tmp_path, models, {})
    Generator.load(tmp_path)  # sanity
    bad = tmp_path / "G_full.safetensors"
    good = bad.read_bytes()
    bad.write_bytes(b"definitely not safetensors")
    with pytest.raises(CheckpointError, match="G_full.safetensors"):
        Generator.load(tmp_path)
    bad.write_bytes(good[: len(good) // 2])  # truncated
    with pytest.raises(CheckpointError, match="G_full.safetensors"):
        Generator.load(tmp_path)
    from safetensors.torch import save_file

    sd = {k: v.contiguous() for k, v in models["G_shared"].state_dict().items()}  # G_shared weights, G_full config
    save_file(sd, str(bad))
    with pytest.raises(CheckpointError, match="G_full.safetensors.*does not match"):
        Generator.load(tmp_path)
    bad.unlink()
    with pytest.raises(CheckpointError, match="G_full.safetensors.*not found"):
        Generator.load(tmp_path)


def test_clip_frame_schemes():
    """ "start" (the shipped model's data): the start frame is always the first clip, the others mostly
    before the decision; "uniform": every clip uniform over [start - 10, F - 41], the start frame no
    more frequent than any other frame. The two schemes cache under different keys."""
    from core.families import generate_scene
    from core.train import DataSpec, clip_frames

    scene = generate_scene("merge", 3)
    lo, top = scene.start_frame - 10, scene.num_frames - 41
    start = DataSpec()
    rng = np.random.default_rng(0)
    firsts = [clip_frames(scene, 3, start, rng) for _ in range(200)]
    assert all(f[0] == scene.start_frame and lo <= min(f) and max(f) <= top for f in firsts)
    uni = DataSpec(frames="uniform")
    draws = np.concatenate([clip_frames(scene, 3, uni, rng) for _ in range(2000)])
    assert draws.min() == lo and draws.max() == top  # 6000 draws over 121 frames reach both ends
    counts = np.bincount(draws - lo, minlength=top - lo + 1)
    assert counts[scene.start_frame - lo] < 2.0 * counts.mean()  # about 50 expected; "start" gives >2000
    assert start.key() != uni.key() and start.key() == DataSpec(frames="start").key()
    with pytest.raises(ValueError, match="clip frames 'late'"):
        DataSpec(frames="late")
